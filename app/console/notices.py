"""Notifications in every connected browser (viser's are per client), and errors as red ones."""

from __future__ import annotations

import logging
from typing import Any

import viser

log = logging.getLogger("ropecpd.console")


class Note:
    """The same notification in several browsers; ``update`` changes them all."""

    def __init__(self, handles: list[viser.NotificationHandle]):
        self.handles = handles

    def update(self, **props: Any) -> None:
        """Set the notifications' properties (title, body, loading, color, ...)."""
        for h in self.handles:
            for k, v in props.items():
                try:
                    setattr(h, k, v)
                except Exception:  # noqa: BLE001 - a client that left
                    pass

    def close(self) -> None:
        """Close the notifications (in every browser that still has them)."""
        for h in self.handles:
            try:
                h.remove()
            except Exception:  # noqa: BLE001 - a client that left, or closed already
                pass


class Notices:
    """Notifications for everyone looking at the console."""

    def __init__(self, server: viser.ViserServer):
        self.server = server
        self.last_error = ""
        """The text of the last error shown (for scripts and tests)."""

    def notify(
        self,
        title: str,
        body: str,
        *,
        color: str | None = None,
        seconds: float | None = 5.0,
        loading: bool = False,
    ) -> Note:
        """A notification in every connected browser, closing after ``seconds`` (None: stays)."""
        handles = []
        for client in list(self.server.get_clients().values()):
            try:
                handles.append(
                    client.add_notification(
                        title,
                        body,
                        color=color,
                        auto_close_seconds=seconds,
                        loading=loading,
                        with_close_button=not loading,
                    )
                )
            except Exception:  # noqa: BLE001 - a client that just left
                pass
        return Note(handles)

    def error(self, title: str, exc: BaseException | str) -> None:
        """Log an error and show it in red."""
        text = exc if isinstance(exc, str) else (str(exc) or type(exc).__name__)
        self.last_error = text
        log.warning("%s: %s", title, text)
        try:
            self.notify(title, text, color="red", seconds=8.0)
        except Exception:  # noqa: BLE001 - no client, or the server is closing
            pass
