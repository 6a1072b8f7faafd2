"""The live trackers of a service: each a ``ropecpd.Tracker`` behind its own lock.

No tracking happens here; this module creates, finds and deletes trackers, times their updates
and turns their fit quality into plain values.
"""

from __future__ import annotations

import dataclasses
import math
import secrets
import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

import ropecpd


class TrackerLimit(RuntimeError):
    """Too many trackers alive at once."""


class UnknownTracker(KeyError):
    def __str__(self) -> str:
        return f"no tracker {self.args[0]!r}"


class NotStarted(RuntimeError):
    """A frame came before the tracker had any estimate."""


def fit_of(quality: Any) -> dict[str, Any]:
    """A tracker's fit quality as JSON-safe values (NaN becomes None)."""
    if quality is None:
        return {}
    values = dataclasses.asdict(quality) if dataclasses.is_dataclass(quality) else dict(vars(quality))
    out: dict[str, Any] = {}
    for key, value in values.items():
        if isinstance(value, np.generic):
            value = value.item()
        if isinstance(value, float) and not math.isfinite(value):
            value = None
        out[key] = value
    return out


@dataclass
class Update:
    frame: int
    nodes: np.ndarray  # (n_nodes, 3) metres
    fit: dict[str, Any]
    update_ms: float


class LiveTracker:
    """One tracker with its lock, frame counter and the session it records into (if any)."""

    def __init__(self, id: str, n_nodes: int, params: dict[str, Any], session: str | None):
        self.id = id
        self.n_nodes = n_nodes
        self.params = params
        self.session = session
        self.tracker = ropecpd.Tracker(n_nodes=n_nodes, **params)
        self.lock = threading.Lock()
        self.frames = 0
        self.started = False

    def reset(self, nodes: np.ndarray) -> None:
        with self.lock:
            self.tracker.reset(nodes)
            self.started = True

    def initialize(self, cloud: np.ndarray) -> None:
        with self.lock:
            self.tracker.initialize(cloud)
            self.started = True

    def update(self, cloud: np.ndarray) -> Update:
        """Track one (M, 3) cloud. The first cloud of a tracker without nodes initializes it."""
        with self.lock:
            t0 = time.perf_counter()
            if not self.started:
                self.tracker.initialize(cloud)
                self.started = True
            nodes = self.tracker.update(cloud)
            dt = (time.perf_counter() - t0) * 1e3
            frame = self.frames
            self.frames += 1
            return Update(frame, nodes, fit_of(self.tracker.quality), dt)

    def snapshot(self) -> tuple[np.ndarray | None, dict[str, Any], int]:
        with self.lock:
            nodes = self.tracker.nodes if self.started else None
            return nodes, fit_of(self.tracker.quality), self.frames

    def seen(self) -> tuple[float | None, np.ndarray | None]:
        """The rope's radius and the camera, as told or as read off the clouds so far."""
        with self.lock:
            return self.tracker.radius, self.tracker.camera


class TrackerRegistry:
    """Trackers by id, at most ``limit`` alive."""

    def __init__(self, limit: int):
        self.limit = limit
        self._trackers: dict[str, LiveTracker] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._trackers)

    def create(self, n_nodes: int, params: dict[str, Any], session: str | None = None) -> LiveTracker:
        """A new tracker; ``ValueError`` from ``ropecpd.Tracker`` for bad parameters."""
        live = LiveTracker(secrets.token_hex(6), n_nodes, params, session)
        with self._lock:
            if len(self._trackers) >= self.limit:
                raise TrackerLimit(f"{self.limit} trackers are alive already: delete one first")
            self._trackers[live.id] = live
        return live

    def get(self, id: str) -> LiveTracker:
        try:
            return self._trackers[id]
        except KeyError:
            raise UnknownTracker(id) from None

    def delete(self, id: str) -> None:
        with self._lock:
            if self._trackers.pop(id, None) is None:
                raise UnknownTracker(id)

    def all(self) -> list[LiveTracker]:
        return list(self._trackers.values())
