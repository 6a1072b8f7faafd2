"""What the operator's clicks do: checked, their errors shown, long actions one at a time.

Every GUI callback goes through :meth:`Actions.guard` (the browser must be let in, see
:mod:`app.console.auth`; an exception becomes a red notification). A long action (plan, repeat,
reset, replay) goes through :meth:`Actions.start`: it runs on one worker thread with a progress
notification, and only while it holds the action lock, taken without waiting, so a second click
while one runs (from any browser, on any of viser's callback threads) is told "Busy" and nothing
else starts.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Any

import viser

from app.console.auth import Auth
from app.console.notices import Note, Notices

log = logging.getLogger("ropecpd.console")


class Actions:
    """The console's clicks. progress: a progress bar shown while an action runs (None: none)."""

    def __init__(self, auth: Auth, notices: Notices, progress: viser.GuiProgressBarHandle | None = None):
        self.auth = auth
        self.notices = notices
        self.progress = progress
        self._lock = threading.Lock()  # held from a start until its action has ended
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="console-action")
        self.driving = threading.Event()
        """Set while an action drives the cell (the scene loop pauses meanwhile)."""
        self.stopping = threading.Event()
        """Set by :meth:`stop` (Stop, or the console closing) until the next action starts."""
        self.finished: list[str] = []
        """Titles of the actions that have ended, in order."""

    def guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """A GUI callback that obeys only a browser let in and shows what goes wrong."""

        def callback(event: Any) -> None:
            if not self.auth.allowed(getattr(event, "client", None)):
                return
            try:
                fn(event)
            except Exception as exc:  # noqa: BLE001 - shown to the operator
                self.notices.error("Could not do that", exc)

        return callback

    @property
    def running(self) -> bool:
        """Whether an action runs now."""
        return self._lock.locked()

    def start(
        self, title: str, fn: Callable[[], str | None], *, drives_cell: bool = True
    ) -> Future[None] | None:
        """Run ``fn`` on the worker thread with a notification saying how it went (its return
        value, or its error); None, and a "Busy" notification, when another action runs.
        drives_cell: the action steps the cell and draws its own frames, so the scene loop pauses
        meanwhile (False: the loop goes on, e.g. while a recovery is replayed)."""
        if not self._lock.acquire(blocking=False):
            self.notices.notify("Busy", "Another action is running: wait, or press Stop.", color="yellow")
            return None
        try:
            self.stopping.clear()
            if drives_cell:
                self.driving.set()
            note = self.notices.notify(title, "working…", loading=True, seconds=None)
            self.show_progress(100.0)
            return self._worker.submit(self._run, title, fn, note)
        except BaseException:
            self._end()
            raise

    def _run(self, title: str, fn: Callable[[], str | None], note: Note) -> None:
        try:
            result = fn()
            note.update(
                title=title,
                body=result or "done",
                loading=False,
                with_close_button=True,
                auto_close_seconds=5.0,
            )
        except Exception as exc:  # noqa: BLE001 - shown to the operator
            self.notices.last_error = str(exc) or type(exc).__name__
            note.update(
                title=f"{title} failed",
                body=self.notices.last_error,
                loading=False,
                with_close_button=True,
                color="red",
            )
            log.warning("%s failed: %s", title, exc)
        finally:
            self._end()
            self.finished.append(title)

    def _end(self) -> None:
        if self.progress is not None:
            self.progress.visible = False
        self.driving.clear()
        self._lock.release()

    def show_progress(self, percent: float) -> None:
        """Show the running action's progress, 0-100."""
        if self.progress is not None:
            self.progress.value = percent
            self.progress.visible = True

    def stop(self) -> None:
        """Ask the running action to stop (a replay stops at its next frame)."""
        self.stopping.set()

    def close(self) -> None:
        self.stop()
        self._worker.shutdown(wait=False, cancel_futures=True)
