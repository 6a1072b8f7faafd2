"""What one running service holds: its settings, trackers, task library and open sessions."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from fastapi import Request, WebSocket

from .library import Library
from .session import SessionRegistry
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

    @classmethod
    def start(cls, settings: Settings) -> Service:
        root = Path(settings.recordings_dir)
        root.mkdir(parents=True, exist_ok=True)
        return cls(
            settings=settings,
            trackers=TrackerRegistry(settings.max_trackers),
            library=Library(root, max_points=settings.max_points).load(),
            sessions=SessionRegistry(root / SESSIONS_DIR, settings.max_sessions),
        )

    @property
    def root(self) -> Path:
        return Path(self.settings.recordings_dir)

    def close(self) -> None:
        self.sessions.close_all()


def get_service(request: Request) -> Service:
    return request.app.state.service


def ws_service(websocket: WebSocket) -> Service:
    return websocket.app.state.service
