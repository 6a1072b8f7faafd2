"""The Repeat panel: plan on the rope as the camera sees it (a preview: the warped trajectory, a
slider that poses both arms as ghosts along it, where the grippers close and open), repeat one
step or the whole task (where the loop is, step k of n and part x of y; at the end of a task the
verdict of its judge), stop, send the arms home, reset the rope; the similarity of each taught step
as bars; the modal that asks for a recovery demonstration when the planner needs one, and the one
that offers a way on after an execution failure. The loop itself is ``app.teaching.Repeater``'s."""

from __future__ import annotations

import html
import logging
from collections.abc import Callable
from typing import Any

import numpy as np
import viser

import ropecpd
from app.cell import ARMS, Cell, Motion, RestingCell
from app.console.arms import FINGER_OPEN
from app.console.panel import Desk, Panel
from app.loop import Progress, clear_view, finished
from app.sim.cell import SimCell
from app.sim.shapes import SHAPES
from app.teaching import Repeater, RepeatPlan, StepReport
from server.library import Task

log = logging.getLogger("ropecpd.console")

THRESHOLD = 0.8
"""The similarity line drawn before the first decision (the planner's own threshold after it)."""
TRIAL = "trial"
"""The Reset shape a task's first step can match: the training rope bent, turned and shifted as
``ropecpd repeat`` lays it (``app.repeat.lay_trial_rope``), from the seed."""
SHAPE_CHOICES = (TRIAL, *SHAPES)


def lay_rope(cell: Cell, seed: int, shape: str) -> None:
    """Start the cell over with a rope of ``shape`` (``TRIAL`` or one of ``app.sim.shapes.SHAPES``)
    from ``seed``, the arms at home."""
    if shape != TRIAL:
        cell.reset(seed=seed, shape=shape)
        return
    from app.console.camera import CameraCell
    from app.repeat import lay_trial_rope

    sim = cell.cell if isinstance(cell, CameraCell) else cell
    if not isinstance(sim, SimCell):
        raise ValueError(f"this cell cannot lay a {TRIAL!r} rope: choose one of {SHAPES}")
    lay_trial_rope(sim, seed)


def verdict(task: Task, cell: Cell, tracked: np.ndarray) -> tuple[bool | None, str]:
    """How a whole-task repeat ended, by the task's own judge (``app.tasks.Judge``, the one
    ``ropecpd repeat`` uses) on the cell's rope where it has ground truth; on a cell without, the
    tracked rope (N, 3) by its similarity to the goal. Returns (success, or None where nothing
    judges; a sentence)."""
    from app.tasks import Judge

    if task.goal is None:
        return None, "the task has no goal shape to judge against"
    truth = cell.ground_truth()
    if truth is None:
        eta = ropecpd.similarity(task.goal, tracked)
        return None, f"the tracked rope is {eta:.0%} like the goal (no ground truth to judge)"
    v = Judge.of_task(task).verdict(truth)
    return v.success, ("goal reached: " if v.success else "goal not reached: ") + v.detail


def preview_joints(motion: Motion, k: int) -> dict[str, np.ndarray]:
    """{arm: (8,) URDF configuration} of a planned motion at control step ``k`` (clipped)."""
    out = {}
    for arm, a in motion.arms.items():
        if not len(a.joints):
            continue
        i = int(np.clip(k, 0, len(a.joints) - 1))
        out[arm] = np.concatenate([a.joints[i], [min(FINGER_OPEN, 0.5 * float(a.fingers[i]))]])
    return out


def similarity_html(similarities: dict[str, float], threshold: float, chosen: str | None = None) -> str:
    """Similarities as horizontal bars with a line at the threshold (green above, red below)."""
    if not similarities:
        return "<p style='font-size:0.8em'>No decision yet.</p>"
    rows = []
    t = 100 * threshold
    for name, eta in similarities.items():
        pct = max(0.0, min(100.0, 100 * eta))
        colour = "#2e9e55" if eta >= threshold else "#d9534f"
        bold = "font-weight:bold;" if name == chosen else ""
        rows.append(
            f"<div style='font-size:0.75em;{bold}'>{html.escape(name)} {pct:.0f} %</div>"
            "<div style='position:relative;height:10px;background:#ddd;border-radius:2px;margin:0 0 4px 0'>"
            f"<div style='width:{pct:.1f}%;height:100%;background:{colour};border-radius:2px'></div>"
            f"<div style='position:absolute;left:{t:.0f}%;top:-2px;width:2px;height:14px;"
            "background:#222'></div>"
            "</div>"
        )
    return (
        f"<div class='ropecpd-similarities' style='padding:0 12px'>{''.join(rows)}"
        f"<div style='font-size:0.7em'>line: {t:.0f} % threshold</div></div>"
    )


def plan_text(rp: RepeatPlan) -> str:
    """One line on a decision: the chosen scenario, its similarity, whether it can run."""
    p = rp.plan
    ready = "needs a recovery" if p.needs_recovery else "ready"
    took = f"planned in {p.seconds * 1000:.0f} ms"
    return f"Chose **{p.step}** ({p.kind}) at {p.similarity:.0%} · {ready} · {took}"


class RepeatPanel(Panel):
    """The Repeat tab's controls over ``repeater``: start_recovery(failure_id) begins teaching a
    recovery (the modals' button); on_failure() is called when a failure was recorded; redraw()
    puts the station's latest frame in the scene (after a reset). Give :meth:`show_plan` to the
    repeater as its ``on_plan`` and :meth:`show_progress` as its ``on_progress``."""

    def __init__(
        self,
        desk: Desk,
        repeater: Repeater,
        start_recovery: Callable[[str], None],
        on_failure: Callable[[], None],
        redraw: Callable[[], None],
    ):
        super().__init__(desk)
        self.repeater = repeater
        self.start_recovery = start_recovery
        self.on_failure = on_failure
        self.redraw = redraw
        self.last_plan: RepeatPlan | None = None
        """The decision drawn last (None: none since the last reset)."""
        self.motion: Motion | None = None
        """The previewed motion of the last Plan (None: none shown)."""
        self.last_verdict: tuple[bool | None, str] | None = None
        """How the last whole-task repeat ended by the task's judge (None: none yet)."""
        self.recovery_modal: viser.GuiModalHandle | None = None
        gui, actions = desk.gui, desk.actions
        start, control = actions.start, actions.control
        control(gui.add_button("Plan (show warped trajectory)"), lambda _: start("Planning", self.plan))
        control(
            gui.add_button("Repeat one step", color="blue"),
            lambda _: start("Repeating one step", self.repeat_one),
        )
        control(gui.add_button("Repeat whole task"), lambda _: start("Repeating the task", self.repeat_all))
        # Stop is the one control never disabled: it is for while an action runs
        self.stop_button = gui.add_button("Stop", color="red")
        self.stop_button.on_click(actions.guard(lambda _: self.stop()))
        control(gui.add_button("Send arms home"), lambda _: start("Sending the arms home", self.send_home))
        self.progress = gui.add_markdown("")
        """Where a run is: step k of n, part x of y (empty when none runs)."""
        gui.add_markdown("**Similarity to each step**")
        self.similarities = gui.add_html(similarity_html({}, THRESHOLD))
        self.text = gui.add_markdown("")
        with gui.add_folder("Preview", visible=False) as self.preview:
            self.scrub = gui.add_slider("Time (s)", min=0.0, max=1.0, step=0.05, initial_value=0.0)
            self.scrub.on_update(actions.guard(lambda _: self.show_time(float(self.scrub.value))))
            self.events = gui.add_markdown("")
        with gui.add_folder("Rope", expand_by_default=False):
            self.shape = control(gui.add_dropdown("Shape", options=list(SHAPE_CHOICES), initial_value=TRIAL))
            self.seed = control(gui.add_number("Seed", initial_value=1, step=1))
            control(
                gui.add_button("Reset rope and arms"),
                lambda _: start("Resetting", lambda: self.reset(int(self.seed.value), self.shape.value)),
            )
            control(
                gui.add_button("Reset, random rope"),
                lambda _: start("Resetting", lambda: self.reset(int(self.seed.value), "random")),
            )

    # ---- actions (each run by Actions.start, on its worker thread)

    def plan(self) -> str:
        """Decide on the rope as it lies now and draw the decision and its motion; nothing moves
        and nothing is recorded (a preview: the modal keeps the failure when the operator
        chooses to teach a recovery from here)."""
        rp = self.repeater.plan(self.task(), record=False)
        if rp.plan.needs_recovery:
            self.open_recovery(rp)
            return f"{rp.plan.step} at {rp.plan.similarity:.0%}: needs a recovery"
        motion = self.repeater.motion(rp)
        self.show_preview(rp, motion)
        said = f"{rp.plan.step} at {rp.plan.similarity:.0%}"
        if motion is not None and motion.refusal is not None:
            return f"{said}; it would be refused: {motion.refusal.detail}"
        return said

    def repeat_one(self) -> str:
        """Plan, draw the decision, and run it."""
        self.hide_preview()
        try:
            return self.after(self.repeater.run_step(self.task()))
        finally:
            self.progress.content = ""  # the loop's progress line: only while it runs

    def repeat_all(self) -> str:
        """Step after step until the task's last step (``Repeater.run_task``), then the verdict
        of the task's judge."""
        self.hide_preview()
        task = self.task()
        try:
            reports = self.repeater.run_task(task)
        finally:
            self.progress.content = ""
        if not reports:
            return "nothing ran"
        for r in reports[:-1]:
            log.info("repeat: %s %s", r.plan.plan.step, r.status)
        t = self.library.task(task)
        end = self.repeater.end
        seen = ""
        if end is not None:
            seen = f" The camera sees the rope {end.similarity:.0%} like the goal" + (
                "." if end.reached else f": the goal is not confirmed ({end.reason})."
            )
        if t.steps and finished(reports, t.steps[-1].name, end):
            with self.station.lock:
                self.last_verdict = verdict(t, self.station.cell, self.station.state())
            ok, why = self.last_verdict
            head = {True: "Task done: success", False: "Task done: failure", None: "Task done"}[ok]
            self.text.content = plan_text(reports[-1].plan) + f"\n\n**{head}**. {why}.{seen}"
            return f"{len(reports)} decision(s); task done: {why}"
        if end is not None and end.undone and reports[-1].status == "done":
            why = f"the last step ran but the goal was not reached: {end.reason}"
            self.text.content = plan_text(reports[-1].plan) + f"\n\n**Goal not reached**: {end.reason}"
            raise RuntimeError(why)
        return self.after(reports[-1], count=len(reports))

    def after(self, report: StepReport, count: int = 1) -> str:
        """Say how the last decision went; open the recovery modal when it needs one, and the
        failure modal when its execution failed or was refused."""
        self.text.content = plan_text(report.plan) + f"\n\n**{report.status}**: {report.detail}"
        if report.status == "needs_recovery":
            self.open_recovery(report.plan)
            self.on_failure()
        elif report.status in ("failed", "refused"):
            self.on_failure()
            self.open_failed(report)
            raise RuntimeError(report.detail)
        elif report.status == "capped":
            raise RuntimeError(report.detail)
        return f"{count} decision(s); last: {report.plan.plan.step} {report.status}"

    def reset(self, seed: int, shape: str) -> str:
        """A new rope of ``shape`` from ``seed`` (``lay_rope``), the arms at home, tracking from
        scratch."""
        with self.station.lock:
            lay_rope(self.station.cell, seed, shape)
            self.station.restart_tracking()
            self.station.observe()
        self.redraw()
        self.clear()
        return f"{shape} rope, seed {seed}"

    def send_home(self) -> str:
        """Open both grippers and put the arms out of the camera's view (after a failure, or
        whenever): the way on from wherever an execution left them."""
        cell = self.station.cell
        with self.station.lock:
            for arm in ARMS:
                cell.open_gripper(arm)
        clear_view(self.station, on_frame=self.repeater.on_frame)
        self.redraw()
        if isinstance(cell, RestingCell):
            return "grippers open, arms parked out of the camera's view"
        return "grippers open (this cell cannot park its arms)"

    def stop(self) -> None:
        self.repeater.stop()
        self.actions.stop()
        self.actions.notices.notify("Stopping", "the arms stop where they are", color="yellow")

    # ---- drawing

    def clear(self) -> None:
        """No decision shown (after a reset, or for another task): bars, text, drawings, preview."""
        self.last_plan = None
        self.hide_preview()
        with self.scene.server.atomic():
            self.scene.hide_plan()
            self.similarities.content = similarity_html({}, THRESHOLD)
            self.text.content = self.progress.content = ""

    def show_plan(self, rp: RepeatPlan) -> None:
        """Draw a decision before anything moves: taught and warped trajectories, warped grid,
        the similarity bars and the line on it, all replaced together (the repeater's
        ``on_plan``)."""
        self.last_plan = rp
        p = rp.plan
        with self.scene.server.atomic():
            self.scene.draw_plan(list(rp.taught.values()), list(rp.warped.values()), list(p.grid or []))
            self.similarities.content = similarity_html(p.similarities, p.threshold, p.step)
            self.text.content = plan_text(rp)

    def show_progress(self, progress: Progress) -> None:
        """Where the loop is (the repeater's ``on_progress``): a line over the decision, and the
        progress bar through the parts of a motion."""
        self.progress.content = f"**{progress.text()}**"
        if progress.parts:
            self.actions.show_progress(100.0 * progress.part / progress.parts)

    def show_preview(self, rp: RepeatPlan, motion: Motion | None) -> None:
        """The slider over the planned motion, the ghost arms at its start, where the grippers
        close (on the tracked rope) and open."""
        self.motion = motion
        if motion is None or not motion.arms:
            self.hide_preview()
            return
        nodes = rp.observation.nodes
        grasps, releases, lines = [], [], []
        for e in motion.events:
            at = np.asarray(e.position, float)
            if e.gripper == "closed":
                at = nodes[int(np.argmin(np.linalg.norm(nodes - at, axis=1)))]  # the node it takes
                grasps.append(at)
            else:
                releases.append(at)
            lines.append(f"{e.time:.1f} s: {e.arm} {'closes' if e.gripper == 'closed' else 'opens'}")
        refused = "" if motion.refusal is None else f"\n\n**Would be refused:** {motion.refusal.detail}"
        self.scene.draw_marks(np.array(grasps).reshape(-1, 3), np.array(releases).reshape(-1, 3))
        first = motion.events[0].time if motion.events else 0.0  # where the first gripper acts
        self.scrub.max = round(max(motion.duration, 0.05), 2)
        self.scrub.value = round(first, 2)
        self.events.content = (
            f"{motion.duration:.1f} s of motion: drag the slider to see both arms (translucent) "
            "along it. " + ("; ".join(lines) or "no gripper acts") + refused
        )
        self.preview.visible = True
        self.show_time(first)

    def show_time(self, t: float) -> None:
        """The ghost arms where the previewed motion has them ``t`` seconds in."""
        m = self.motion
        if m is None:
            return
        self.scene.show_ghosts(preview_joints(m, round(t / m.dt)))

    def hide_preview(self) -> None:
        self.motion = None
        self.preview.visible = False
        self.scene.show_ghosts(None)
        self.scene.marks.visible = False

    def open_recovery(self, rp: RepeatPlan) -> None:
        """The modal that asks for a recovery demonstration for the plan's failure (a preview's
        failure is recorded only when the operator chooses to teach one)."""
        p = rp.plan
        if self.recovery_modal is not None:
            self.recovery_modal.close()
        gui = self.gui
        kept = (
            f"The failure `{p.failure}` is in Review."
            if p.failure
            else "Nothing is recorded yet (a preview): *Teach recovery now* keeps this rope as a failure."
        )
        with gui.add_modal("Recovery needed") as modal:
            why = (
                f"The rope matches no step well enough: best **{p.step}** at **{p.similarity:.0%}**, "
                f"below the {p.threshold:.0%} threshold."
                if p.similarity < p.threshold
                else f"The rope crosses itself otherwise than every step ({p.reason})."
            )
            gui.add_markdown(f"{why} {kept}")
            gui.add_html(similarity_html(p.similarities, p.threshold, p.step))
            gui.add_markdown(
                "Teach a recovery: add waypoints in **Teach** that bring the rope back to a taught shape, "
                "then **Save step**. It is planned with at once. A recovery of several moves is taught "
                "a move at a time (Review, *teach recovery* again): each starts from the rope as the "
                "previous one left it, and repeating re-plans after every move. Or *Later*, and "
                "**Reset** the rope to one the task's first step matches."
            )
            teach = gui.add_button("Teach recovery now", color="green")
            later = gui.add_button("Later")

            def teach_now(_: Any) -> None:
                modal.close()
                self.teach_from(rp)

            teach.on_click(self.actions.idle(teach_now))
            later.on_click(lambda _: modal.close())
        self.recovery_modal = modal

    def teach_from(self, rp: RepeatPlan) -> str:
        """Teach a recovery for a decision that needs one (the modal's *Teach recovery now*): its
        failure, recorded now if the decision was a preview; returns the failure's id."""
        fid = rp.plan.failure
        if fid is None:
            fid = self.repeater.record_failure(rp)
            self.on_failure()
        self.start_recovery(fid)
        return fid

    def open_failed(self, report: StepReport) -> None:
        """After an execution failed or was refused: what happened, the failure kept in Review,
        and the ways on (arms home, a recovery taught from here)."""
        if self.recovery_modal is not None:
            self.recovery_modal.close()
        gui, fid = self.gui, report.failure_id
        with gui.add_modal("Execution failed" if report.status == "failed" else "Motion refused") as modal:
            gui.add_markdown(
                f"**{report.step}**: {report.detail}\n\n"
                + (f"The failure `{fid}` is in Review. " if fid else "")
                + "Send the arms home (grippers open, out of the camera's view), then teach a "
                "recovery from the rope as it lies, or reset the rope."
            )
            home = gui.add_button("Send arms home", color="blue")
            teach = gui.add_button("Teach recovery from here", color="green")
            later = gui.add_button("Later")

            def go_home(_: Any) -> None:
                modal.close()
                self.actions.start("Sending the arms home", self.send_home)

            def teach_now(_: Any) -> None:
                modal.close()
                if fid is None:
                    raise ValueError("this execution recorded no failure")
                self.start_recovery(fid)

            home.on_click(self.actions.idle(go_home))
            teach.on_click(self.actions.idle(teach_now))
            later.on_click(lambda _: modal.close())
        self.recovery_modal = modal
