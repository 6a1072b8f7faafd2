"""The Repeat panel: plan on the rope as the camera sees it, repeat one step or the whole task,
stop, reset the rope; the similarity of each taught step as bars; and the modal that asks for a
recovery demonstration when the planner needs one. The loop itself is ``app.teaching.Repeater``'s."""

from __future__ import annotations

import html
import logging
from collections.abc import Callable
from typing import Any

import viser

from app.console.panel import Desk, Panel
from app.loop import Progress
from app.sim.shapes import SHAPES
from app.teaching import Repeater, RepeatPlan, StepReport

log = logging.getLogger("ropecpd.console")

THRESHOLD = 0.8
"""The similarity line drawn before the first decision (the planner's own threshold after it)."""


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
    verdict = "needs a recovery" if p.needs_recovery else "ready"
    took = f"planned in {p.seconds * 1000:.0f} ms"
    return f"Chose **{p.step}** ({p.kind}) at {p.similarity:.0%} · {verdict} · {took}"


class RepeatPanel(Panel):
    """The Repeat tab's controls over ``repeater``: start_recovery(failure_id) begins teaching a
    recovery (the modal's button); on_failure() is called when a decision recorded a failure;
    redraw() puts the station's latest frame in the scene (after a reset). Give
    :meth:`show_plan` to the repeater as its ``on_plan`` and :meth:`show_progress` as its
    ``on_progress``."""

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
        self.recovery_modal: viser.GuiModalHandle | None = None
        gui, guard, start = desk.gui, desk.actions.guard, desk.actions.start
        gui.add_button("Plan (show warped trajectory)").on_click(
            guard(lambda _: start("Planning", self.plan))
        )
        gui.add_button("Repeat one step", color="blue").on_click(
            guard(lambda _: start("Repeating one step", self.repeat_one))
        )
        gui.add_button("Repeat whole task").on_click(
            guard(lambda _: start("Repeating the task", self.repeat_all))
        )
        gui.add_button("Stop", color="red").on_click(guard(lambda _: self.stop()))
        gui.add_markdown("**Similarity to each step**")
        self.similarities = gui.add_html(similarity_html({}, THRESHOLD))
        self.text = gui.add_markdown("")
        self.progress = gui.add_markdown("")
        with gui.add_folder("Rope", expand_by_default=False):
            self.shape = gui.add_dropdown("Shape", options=list(SHAPES), initial_value="random")
            self.seed = gui.add_number("Seed", initial_value=1, step=1)
            gui.add_button("Reset rope and arms").on_click(
                guard(
                    lambda _: start("Resetting", lambda: self.reset(int(self.seed.value), self.shape.value))
                )
            )
            self.show_grid = gui.add_checkbox("Show warped grid", initial_value=True)
            self.show_grid.on_update(guard(lambda _: self._toggle_grid()))

    # ---- actions (each run by Actions.start, on its worker thread)

    def plan(self) -> str:
        """Decide on the rope as it lies now and draw the decision; nothing moves."""
        rp = self.repeater.plan(self.task())
        if rp.plan.needs_recovery:
            self.open_recovery(rp)
            self.on_failure()
        return f"{rp.plan.step} at {rp.plan.similarity:.0%}"

    def repeat_one(self) -> str:
        """Plan, draw the decision, and run it."""
        try:
            return self.after(self.repeater.run_step(self.task()))
        finally:
            self.progress.content = ""  # the loop's progress line: only while it runs

    def repeat_all(self) -> str:
        """Step after step until the task's last step (``Repeater.run_task``)."""
        try:
            reports = self.repeater.run_task(self.task())
        finally:
            self.progress.content = ""
        if not reports:
            return "nothing ran"
        for r in reports[:-1]:
            log.info("repeat: %s %s", r.plan.plan.step, r.status)
        return self.after(reports[-1], count=len(reports))

    def after(self, report: StepReport, count: int = 1) -> str:
        """Say how the last decision went; open the recovery modal when it needs one."""
        self.text.content = plan_text(report.plan) + f"\n\n**{report.status}**: {report.detail}"
        if report.status == "needs_recovery":
            self.open_recovery(report.plan)
            self.on_failure()
        elif report.status in ("failed", "capped"):
            raise RuntimeError(report.detail)
        return f"{count} decision(s); last: {report.plan.plan.step} {report.status}"

    def reset(self, seed: int, shape: str) -> str:
        """A new rope of ``shape`` from ``seed``, the arms at home, tracking from scratch."""
        with self.station.lock:
            self.station.cell.reset(seed=seed, shape=shape)
            self.station.restart_tracking()
            self.station.observe()
        self.redraw()
        self.last_plan = None
        self.scene.hide_plan()
        self.similarities.content = similarity_html({}, THRESHOLD)
        self.text.content = self.progress.content = ""
        return f"{shape} rope, seed {seed}"

    def stop(self) -> None:
        self.repeater.stop()
        self.actions.stop()
        self.actions.notices.notify(
            "Stopping", "the arms stop after the current part of the trajectory", color="yellow"
        )

    # ---- drawing

    def show_plan(self, rp: RepeatPlan) -> None:
        """Draw a decision before anything moves: taught and warped trajectories, warped grid,
        the similarity bars and the line on it (the repeater's ``on_plan``)."""
        self.last_plan = rp
        p = rp.plan
        self.scene.draw_plan(
            list(rp.taught.values()), list(rp.warped.values()), list(p.grid or []), bool(self.show_grid.value)
        )
        self.similarities.content = similarity_html(p.similarities, p.threshold, p.step)
        self.text.content = plan_text(rp)

    def show_progress(self, progress: Progress) -> None:
        """Where the loop is (the repeater's ``on_progress``): a line under the decision, and the
        progress bar through the parts of a motion."""
        self.progress.content = progress.text()
        if progress.parts:
            self.actions.show_progress(100.0 * progress.part / progress.parts)

    def _toggle_grid(self) -> None:
        self.scene.grid.visible = bool(self.show_grid.value and self.last_plan is not None)

    def open_recovery(self, rp: RepeatPlan) -> None:
        """The modal that asks for a recovery demonstration for the plan's failure."""
        p = rp.plan
        if self.recovery_modal is not None:
            self.recovery_modal.close()
        gui = self.gui
        with gui.add_modal("Recovery needed") as modal:
            gui.add_markdown(
                f"The rope matches no step well enough: best **{p.step}** at **{p.similarity:.0%}**, "
                f"below the {p.threshold:.0%} threshold. The failure `{p.failure}` is in Review."
            )
            gui.add_html(similarity_html(p.similarities, p.threshold, p.step))
            gui.add_markdown(
                "Teach a recovery: add waypoints in **Teach** that bring the rope back to a taught shape, "
                "then **Save step**. It is planned with at once. A recovery of several moves is taught "
                "a move at a time (Review, *teach recovery* again): each starts from the rope as the "
                "previous one left it, and repeating re-plans after every move."
            )
            teach = gui.add_button("Teach recovery now", color="green")
            later = gui.add_button("Later")

            def teach_now(_: Any) -> None:
                modal.close()
                if p.failure is None:
                    raise ValueError("this decision recorded no failure")
                self.start_recovery(p.failure)

            teach.on_click(self.actions.guard(teach_now))
            later.on_click(lambda _: modal.close())
        self.recovery_modal = modal
