"""The Teach panel: start a step (or a recovery), add, drag, reorder and delete its waypoints, set
their grippers, make one arm wait for the other, undo and redo, save it. The state is
``app.teaching.TeachSession``'s; this is its GUI and the gizmos of its waypoints."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np

from app.cell import ARMS
from app.console.arms import from_wxyz, to_wxyz
from app.console.panel import Desk, Panel
from app.console.scene import WaypointMarker
from app.teaching import TeachSession


class TeachPanel(Panel):
    """The Teach tab's controls over ``session``; on_saved(task) is called after a step or
    recovery of ``task`` is saved."""

    def __init__(self, desk: Desk, session: TeachSession, on_saved: Callable[[str], None]):
        super().__init__(desk)
        self.session = session
        self.on_saved = on_saved
        gui, actions = desk.gui, desk.actions
        control = actions.control  # each disabled while an action runs, its clicks refused then
        self.step_name = control(gui.add_text("Step name", initial_value=self.next_step_name()))
        control(gui.add_button("Start step"), lambda _: self.ask_start_step())
        with gui.add_folder("Waypoints"):
            control(gui.add_button("Add left waypoint"), lambda _: self.add_waypoint("left"))
            control(gui.add_button("Add right waypoint"), lambda _: self.add_waypoint("right"))
            self.waypoint_pick = control(gui.add_dropdown("Waypoint", options=["-"], initial_value="-"))
            self.offset = gui.add_vector3("Offset (m)", initial_value=(0.0, 0.0, -0.05), step=0.01)
            control(gui.add_button("Move by offset"), lambda _: self.nudge_waypoint())
            grippers = gui.add_button_group("Gripper", options=["open", "closed"])
            control(grippers, lambda e: self.set_gripper(e.target.value))
            order = gui.add_button_group("Order", options=["up", "down", "go to", "delete"])
            control(order, lambda e: self.edit_waypoint(e.target.value))
            # wait: the picked waypoint waits for the other arm (two arms in time)
            edits = gui.add_button_group("Edit", options=["undo", "redo", "wait", "no wait"])
            control(edits, lambda e: self.edit(e.target.value))
        self.waypoint_list = gui.add_markdown("No step being taught.")
        control(gui.add_button("Save step", color="green"), lambda _: actions.start("Saving", self.save))
        control(gui.add_button("Discard draft"), lambda _: self.ask_discard())
        self.refresh()

    def notify(self, title: str, body: str, seconds: float = 5.0) -> None:
        self.actions.notices.notify(title, body, seconds=seconds)

    def next_step_name(self) -> str:
        """``step-<k>`` for the task's k-th step."""
        task = self.library.tasks.get(self.task())
        return f"step-{1 + (0 if task is None else len(task.steps))}"

    # ---- starting and ending a draft

    def unsaved(self) -> str:
        """What an unsaved draft would lose ("" when there is none, or it has no waypoints)."""
        d = self.session.draft
        if d is None or not d.waypoints:
            return ""
        return f"the draft {d.kind} `{d.name}` with {len(d.waypoints)} waypoint(s) is not saved"

    def unless_lost(self, title: str, lead: str, yes: str, then: Callable[[], None]) -> None:
        """Run ``then``, asking first (``title``, ``lead`` and what would be lost, a ``yes``
        button) when it would drop an unsaved draft."""
        lost = self.unsaved()
        if not lost:
            then()
            return
        self.actions.confirm(title, f"{lead}: {lost}.", yes, then)

    def ask_start_step(self) -> None:
        """Start step, asking first when it would replace an unsaved draft."""
        self.unless_lost(
            "Replace the draft?", "Starting a new step drops it", "Drop it and start", self.start_step
        )

    def ask_discard(self) -> None:
        """Discard draft, asking first when it has waypoints."""
        self.unless_lost("Discard the draft?", "Discarding drops it", "Discard it", self.discard)

    def start_step(self) -> None:
        name, task = self.step_name.value.strip(), self.task()
        self.session.start_step(task, name)
        self.notify("Teaching", f"step {name!r} of {task!r}: rope state recorded. Add waypoints.")
        self.draw_draft()

    def start_recovery(self, failure_id: str) -> None:
        """Begin teaching the next recovery move for a failure of the task."""
        task = self.task()
        draft = self.session.start_recovery(task, failure_id)
        self.draw_draft()
        moves = len(self.library.failure(task, failure_id).recoveries)
        where = "from the failure's rope" if not moves else f"move {moves + 1}, from the rope as it lies now"
        self.notify(
            "Teaching a recovery",
            f"{draft.name} for {failure_id} ({where}): add waypoints, then Save step. Teach one "
            "grasp-and-place per recovery move; the next move is taught from where it leaves the rope.",
        )

    def save(self) -> str:
        """Write the draft to the library (a recovery only when it helps: the arms clear the
        camera's view and the rope is tracked first, ``TeachSession.save``); run by Save as an
        action."""
        draft = self.session.draft
        scenario = self.session.save()
        kind = "recovery" if scenario.kind == "recovery" else "step"
        task = draft.task if draft is not None else self.task()
        self.step_name.value = self.next_step_name()
        self.draw_draft()
        self.on_saved(task)
        return f"{kind} {scenario.name!r} of {task!r} is in the library and planning with it."

    def discard(self) -> None:
        self.session.cancel()
        self.draw_draft()
        self.scene.show_failure(None)  # a recovery's failure is not shown once its draft is gone

    # ---- waypoints

    def add_waypoint(self, arm: str) -> None:
        r = self.session.add_waypoint(arm)
        self.draw_draft()
        if r.index is not None:
            self.waypoint_pick.value = str(r.index)
        self.notify("Waypoint added", r.detail, seconds=3.0)

    def picked(self) -> int:
        """The waypoint the panel acts on (the last one when none is picked)."""
        d = self.session.draft
        if d is None or not d.waypoints:
            raise ValueError("no waypoint to act on: start a step and add one")
        v = self.waypoint_pick.value
        return int(v) if v.isdigit() else len(d.waypoints) - 1

    def drag_waypoint(self, i: int, position: np.ndarray, wxyz: np.ndarray, phase: str = "end") -> bool:
        """The path of a gizmo drag (phase 'start', 'update', 'end'): the arm follows; an
        unreachable pose is refused visibly and the gizmo snaps back to the last reachable pose.
        Returns whether the pose was accepted. The gizmos are not rebuilt here (a rebuilt gizmo
        would end the operator's drag): the path line and the list follow."""
        d = self.session.draft
        if d is None or i >= len(d.waypoints):
            return False
        if phase == "start":  # grabbed: nothing has moved yet
            return True
        if self.actions.running:  # the arms are the action's: back where the waypoint is
            w = d.waypoints[i]
            self.scene.move_gizmo(i, w.position, w.rotation)
            if phase == "end":
                self.actions.notices.error("Busy", "an action drives the arms: the waypoint stays put")
            return False
        r = self.session.move_waypoint(i, position, from_wxyz(wxyz))
        w = d.waypoints[i]
        self.scene.move_gizmo(i, w.position, w.rotation)  # where the arm goes (back, when refused)
        if phase == "end":  # the next move of this waypoint is another edit to undo
            self.session.end_edit()
        if not r.ok:
            if phase != "update":
                self.actions.notices.error("Refused", r.detail)
            self.waypoint_list.content = self.waypoint_text(refused=r.detail)
            return False
        self.scene.draw_path(self.paths())
        if phase != "update":
            self.refresh()
        return True

    def _on_drag(self, i: int) -> Callable[[Any], None]:
        def on_drag(event: Any) -> None:
            # callbacks run in a thread pool, perhaps out of order: each reads the gizmo's pose
            # as it is now (the latest the browser sent), so the last to run applies the last pose
            pose = event.target
            self.drag_waypoint(i, np.asarray(pose.position), np.asarray(pose.wxyz), event.phase)

        return self.actions.guard(on_drag)

    def nudge_waypoint(self) -> None:
        """Move the picked waypoint by the panel's offset."""
        i = self.picked()
        w = self.session.draft.waypoints[i]  # type: ignore[union-attr]
        self.drag_waypoint(i, w.position + np.asarray(self.offset.value), to_wxyz(w.rotation))

    def set_gripper(self, gripper: str) -> None:
        r = self.session.set_gripper(self.picked(), gripper)
        self.draw_draft()
        self.notify("Gripper", r.detail, seconds=3.0)

    def edit(self, what: str) -> None:
        """'undo', 'redo', 'wait' (the picked waypoint waits for the other arm) or 'no wait'."""
        if what in ("undo", "redo"):
            self.undo(redo=what == "redo")
        else:
            self.set_wait(what == "wait")

    def set_wait(self, wait: bool) -> None:
        """The picked waypoint waits (or no longer waits) for the other arm's latest waypoint
        before it, when the step is repeated (a ``ropecpd.Sync``)."""
        r = self.session.set_wait(self.picked(), wait)
        if not r.ok:
            raise ValueError(r.detail)
        self.refresh()
        self.notify("Other arm", r.detail, seconds=3.0)

    def undo(self, redo: bool = False) -> None:
        """Take back (or do again) the last edit of the draft's waypoints; the arm follows."""
        r = self.session.redo() if redo else self.session.undo()
        self.draw_draft()
        if r.index is not None:
            self.waypoint_pick.value = str(r.index)
        self.notify("Redo" if redo else "Undo", r.detail, seconds=3.0)

    def edit_waypoint(self, what: str) -> None:
        """'up', 'down', 'go to' or 'delete' the picked waypoint."""
        i = self.picked()
        n = len(self.session.draft.waypoints)  # type: ignore[union-attr]
        if what == "delete":
            self.session.delete_waypoint(i)
        elif what == "up" and i > 0:
            self.session.reorder(i, i - 1)
            self.waypoint_pick.value = str(i - 1)
        elif what == "down" and i < n - 1:
            self.session.reorder(i, i + 1)
            self.waypoint_pick.value = str(i + 1)
        elif what == "go to":
            r = self.session.go_to(i)
            if not r.ok:
                self.actions.notices.error("Out of reach", r.detail)
        self.draw_draft()

    # ---- drawing

    def paths(self) -> list[np.ndarray]:
        """The draft's taught path: its waypoints' positions (K, 3) per arm."""
        d = self.session.draft
        if d is None:
            return []
        return [np.array([w.position for w in d.waypoints if w.arm == arm]).reshape(-1, 3) for arm in ARMS]

    def draw_draft(self) -> None:
        """Gizmos and the taught path for the draft's waypoints, and the list (the gizmos are
        rebuilt: call when the list changes, not while one is dragged)."""
        d = self.session.draft
        markers = (
            []
            if d is None
            else [
                WaypointMarker(w.position, w.rotation, f"{i} {w.arm} {w.gripper}")
                for i, w in enumerate(d.waypoints)
            ]
        )
        self.scene.show_waypoints(markers, self._on_drag)
        self.scene.draw_path(self.paths())
        self.refresh()

    def waypoint_text(self, refused: str = "") -> str:
        d = self.session.draft
        if d is None:
            return "No step being taught."
        head = f"**Teaching {d.kind} `{d.name}`** of `{d.task}` · {len(d.waypoints)} waypoint(s)"
        rows = []
        for i, w in enumerate(d.waypoints):
            j = d.awaited(i) if d.waits[i] else None
            waits = "" if j is None else f" · waits for {j}"
            x, y, z = w.position
            rows.append(f"{i}. {w.arm} · ({x:+.2f}, {y:+.2f}, {z:+.2f}) · {w.gripper}{waits}")
        warn = f"\n\n**Refused:** {refused}" if refused else ""
        return head + ("\n\n" + "\n".join(rows) if rows else "") + warn

    def refresh(self) -> None:
        """The waypoint picker and the list, from the draft."""
        d = self.session.draft
        n = 0 if d is None else len(d.waypoints)
        options = [str(i) for i in range(n)] or ["-"]
        current = self.waypoint_pick.value
        self.waypoint_pick.options = options
        self.waypoint_pick.value = current if current in options else options[-1]
        self.waypoint_list.content = self.waypoint_text()
