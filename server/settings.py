"""What a service instance is configured with: where it listens, its token, its limits, its files."""

from __future__ import annotations

import ipaddress
import os
from dataclasses import dataclass, field
from pathlib import Path

LOOPBACK_NAMES = frozenset({"localhost", "127.0.0.1", "::1"})
TOKEN_ENV = "ROPECPD_TOKEN"


def default_recordings_dir() -> Path:
    """``recordings/`` at the repository root (beside ``server/``), or ``$ROPECPD_RECORDINGS``."""
    env = os.environ.get("ROPECPD_RECORDINGS")
    if env:
        return Path(env)
    return Path(__file__).resolve().parent.parent / "recordings"


def is_loopback(host: str) -> bool:
    """True when ``host`` only accepts connections from this machine."""
    if host in LOOPBACK_NAMES:
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


@dataclass(frozen=True)
class Settings:
    """Service configuration. ``token`` empty means no token is checked (loopback only).

    Limits: ``max_points`` per cloud (frames, states, clouds in plans), ``max_body_bytes`` for any
    request body (uploads included), ``max_trackers`` alive at once, ``max_sessions`` recording
    at once, ``max_nodes`` per tracker or rope state.
    """

    host: str = "127.0.0.1"
    port: int = 8000
    token: str = ""
    recordings_dir: Path = field(default_factory=default_recordings_dir)
    max_points: int = 100_000
    max_body_bytes: int = 64 * 1024 * 1024
    max_trackers: int = 64
    max_sessions: int = 16
    max_nodes: int = 1000
    max_waypoints: int = 1000

    def __post_init__(self) -> None:
        object.__setattr__(self, "recordings_dir", Path(self.recordings_dir))
        if not is_loopback(self.host) and not self.token:
            raise ValueError(
                f"host {self.host!r} is reachable from other machines: set {TOKEN_ENV} to a secret token "
                "(it is then checked on every route and WebSocket), or bind 127.0.0.1"
            )

    @classmethod
    def from_env(cls, **overrides: object) -> Settings:
        """Settings with the token from ``$ROPECPD_TOKEN``; keyword overrides win."""
        values: dict[str, object] = {"token": os.environ.get(TOKEN_ENV, "")}
        values.update({k: v for k, v in overrides.items() if v is not None})
        return cls(**values)  # type: ignore[arg-type]
