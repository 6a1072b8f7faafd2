"""What one running service holds: its settings, trackers, task library, open sessions and,
when it streams to Foxglove, its live stream."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Annotated

from fastapi import Depends, Request, WebSocket

from .library import Library
from .session import SessionRegistry, SessionStream
from .settings import Settings
from .trackers import TrackerRegistry

SESSIONS_DIR = "sessions"
UPLOADS_DIR = "uploads"


@dataclass
class Service:
    settings: Settings
    trackers: TrackerRegistry
    library: Library
    sessions: SessionRegistry
    live: SessionStream | None = None
    """Every tracker's frames, every plan and event, streamed live (``server.live.LiveStream``,
    ``ropecpd serve --foxglove``), whatever session they are recorded in, if any."""

    @classmethod
    def start(cls, settings: Settings, live: SessionStream | None = None) -> Service:
        root = Path(settings.recordings_dir)
        root.mkdir(parents=True, exist_ok=True)
        return cls(
            settings=settings,
            trackers=TrackerRegistry(settings.max_trackers),
            library=Library(root, max_points=settings.max_points).load(),
            sessions=SessionRegistry(root / SESSIONS_DIR, settings.max_sessions),
            live=live,
        )

    @property
    def root(self) -> Path:
        return Path(self.settings.recordings_dir)

    def streams(self, session: str | None) -> list[SessionStream]:
        """Where a frame, plan or event goes: the live stream (when on) and the session
        ``session`` (when given; ``KeyError`` when it is not open)."""
        out = [] if self.live is None else [self.live]
        if session is not None:
            out.append(self.sessions.get(session))
        return out

    def close(self) -> None:
        self.sessions.close_all()
        if self.live is not None:
            self.live.close()


def get_service(request: Request) -> Service:
    return request.app.state.service


ServiceDep = Annotated[Service, Depends(get_service)]
"""A route's parameter that receives the app's one ``Service``."""


def ws_service(websocket: WebSocket) -> Service:
    return websocket.app.state.service
