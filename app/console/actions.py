"""What the operator's clicks do: checked, their errors shown, long actions one at a time.

Every GUI callback goes through :meth:`Actions.guard` (the browser must be let in, see
:mod:`app.console.auth`; an exception becomes a red notification). A long action (plan, repeat,
reset, replay) goes through :meth:`Actions.start`: it runs on one worker thread with a progress
notification, and only while it holds the action lock, taken without waiting, so a second click
while one runs (from any browser, on any of viser's callback threads) is told "Busy" and nothing
else starts. Meanwhile every control registered with :meth:`Actions.control` is disabled in the
browser (Stop is not registered), and a click on one that still arrives (a browser that had not
heard yet) is refused the same way (:meth:`Actions.idle`). :meth:`Actions.confirm` asks before
an action that loses work (a modal with the two choices).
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

FAILED_SECONDS = 20.0
"""A failed action's red notification closes after this many seconds (or at the next action)."""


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
        self.on_start: list[Callable[[], None]] = []
        """Called (on the clicking thread) when an action starts."""
        self._controls: list[tuple[Any, Any]] = []  # (GUI handle, its stand-in) off while an action runs
        self._note: Note | None = None  # the last action's notification
        self.gui: viser.GuiApi | None = None
        """Where :meth:`confirm` opens its modal (set by the console)."""
        self.asked: viser.GuiModalHandle | None = None
        """The confirmation modal open now (None: none)."""
        self._then: Callable[[], None] | None = None  # what a yes to it does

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

    def idle(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """:meth:`guard`, and refused ("Busy") while an action runs: a control that must not act
        while the arms move (its button is disabled then too, see :meth:`control`)."""

        def when_idle(event: Any) -> None:
            if self.running:
                self._busy()
                return
            fn(event)

        return self.guard(when_idle)

    def control(self, handle: Any, fn: Callable[[Any], None] | None = None, *, click: bool = True) -> Any:
        """Register a GUI control (button, button group, dropdown, text) to be disabled while an
        action runs; with ``fn``, also its callback (:meth:`idle`): ``on_click`` (click False:
        ``on_update``). Returns the handle. viser cannot disable a button group: it is swapped
        meanwhile for a disabled field of the same label in its place (call this right after
        making the group, in its folder)."""
        stand_in = None
        if isinstance(handle, viser.GuiButtonGroupHandle) and self.gui is not None:
            stand_in = self.gui.add_text(
                handle.label, "wait, or press Stop", disabled=True, visible=False, order=handle.order + 1e-3
            )
        self._controls.append((handle, stand_in))
        if fn is not None:
            (handle.on_click if click else handle.on_update)(self.idle(fn))
        if self.running:
            self._set(handle, stand_in, False)
        return handle

    @staticmethod
    def _set(handle: Any, stand_in: Any, on: bool) -> None:
        try:
            if stand_in is None:
                handle.disabled = not on
            else:
                handle.visible, stand_in.visible = on, not on
        except Exception:  # noqa: BLE001 - a control that was removed
            pass

    def usable(self, handle: Any) -> bool:
        """Whether a registered control can be clicked now (enabled, or its group shown)."""
        for h, stand_in in self._controls:
            if h is handle:
                return bool(h.visible) if stand_in is not None else not h.disabled
        raise ValueError("not a registered control")

    @property
    def controls(self) -> list[Any]:
        """The registered controls, in order."""
        return [h for h, _ in self._controls]

    def _enable(self, on: bool) -> None:
        for h, stand_in in self._controls:
            self._set(h, stand_in, on)

    def _busy(self) -> None:
        self.notices.notify("Busy", "Another action is running: wait, or press Stop.", color="yellow")

    def confirm(self, title: str, question: str, yes: str, then: Callable[[], None]) -> None:
        """Ask before doing something that loses work: a modal with ``question``, a red ``yes``
        button that runs ``then`` (refused while an action runs) and Cancel (:meth:`answer` gives
        the answer from a script). With no GUI to ask in, ``then`` runs at once."""
        if self.gui is None:
            then()
            return
        gui = self.gui
        self.answer(False)  # one question at a time: a new one drops the last
        with gui.add_modal(title) as modal:
            gui.add_markdown(question)
            ok = gui.add_button(yes, color="red")
            cancel = gui.add_button("Cancel")
        self.asked, self._then = modal, then
        ok.on_click(self.idle(lambda _: self.answer(True)))
        cancel.on_click(self.guard(lambda _: self.answer(False)))

    def answer(self, yes: bool) -> None:
        """Answer the open question of :meth:`confirm` (none open: nothing happens)."""
        modal, then = self.asked, self._then
        self.asked = self._then = None
        if modal is None:
            return
        modal.close()
        if yes and then is not None:
            then()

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
            self._busy()
            return None
        try:
            self.stopping.clear()
            if drives_cell:
                self.driving.set()
            self._enable(False)
            for hook in self.on_start:
                hook()
            if self._note is not None:  # the last action's word is old news now
                self._note.close()
            note = self._note = self.notices.notify(title, "working…", loading=True, seconds=None)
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
                auto_close_seconds=FAILED_SECONDS,
            )
            log.warning("%s failed: %s", title, exc)
        finally:
            self._end()
            self.finished.append(title)

    def _end(self) -> None:
        if self.progress is not None:
            self.progress.visible = False
        self.driving.clear()
        self._enable(True)  # before the lock goes: a next action's disabling is not undone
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
