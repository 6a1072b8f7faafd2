"""What the console does for an operator, without a browser: controls disabled while the arms run
(Stop never), questions before work is lost, Plan a preview with its slider and ghost arms, a way
on after an execution failure, the verdict of a task's judge, Stop, and a readable scene."""

from __future__ import annotations

import re
import shutil
import threading
import time
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

import ropecpd.topology
from app.cell import ARMS, Outcome
from app.console.arms import to_wxyz
from tests.test_console_browser import _free_port, _until

ROOT = Path(__file__).resolve().parent.parent


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory):
    from app.console import Console

    lib = tmp_path_factory.mktemp("lib")
    shutil.copy(ROOT / "recordings" / "z_shape.mcap", lib)  # a shipped task, taught on the training rope
    c = Console.start(port=_free_port(), service_port=_free_port(), recordings=lib, task="z_shape", seed=0)
    yield c
    c.close()


@pytest.fixture
def on_trial_rope(console):
    """z_shape, a trial rope laid (seed 0) and the arms home: the first step matches it."""
    console.choose_task("z_shape")
    console.teach.cancel()
    console.repeat_panel.reset(0, "trial")
    return console


def _action(console, title: str, fn) -> None:
    fut = console.actions.start(title, fn)
    assert fut is not None
    fut.result(timeout=300)


def test_every_control_is_disabled_while_an_action_runs_and_stop_is_not(console) -> None:
    actions = console.actions
    release = threading.Event()
    fut = actions.start("long", lambda: release.wait(10) and "done")
    assert fut is not None
    try:
        controls = actions.controls
        assert len(controls) >= 20 and not any(actions.usable(h) for h in controls)
        assert (
            console.repeat_panel.stop_button not in controls and not console.repeat_panel.stop_button.disabled
        )
        # a click that still arrives (a browser that had not heard yet) starts nothing
        console.teach.cancel()
        actions.idle(lambda _: console.teach_panel.start_step())(SimpleNamespace(client=None))
        assert console.teach.draft is None
    finally:
        release.set()
        fut.result(timeout=10)
    assert all(actions.usable(h) for h in actions.controls)


def test_starting_a_step_or_discarding_over_an_unsaved_draft_asks_first(console) -> None:
    panel, actions = console.teach_panel, console.actions
    console.choose_task("scratch")
    panel.step_name.value = "first"
    panel.ask_start_step()  # nothing to lose: starts at once
    assert actions.asked is None and console.teach.draft.name == "first"
    panel.add_waypoint("left")
    panel.step_name.value = "second"
    panel.ask_start_step()
    assert actions.asked is not None and console.teach.draft.name == "first"
    actions.answer(False)
    assert console.teach.draft.name == "first" and len(console.teach.draft.waypoints) == 1
    panel.ask_discard()
    assert actions.asked is not None and console.teach.draft is not None
    actions.answer(True)
    assert console.teach.draft is None


def test_a_new_task_is_created_only_when_its_name_is_confirmed(console) -> None:
    before = tuple(console.task_dropdown.options)
    console.new_task.value = "kn"  # typing: no task
    assert console.task_dropdown.options == before
    console._on_new_task()  # Enter, or Create task
    assert console.task == "kn" and "kn" in console.task_dropdown.options and console.new_task.value == ""
    console.new_task.value = "../x"
    with pytest.raises(ValueError):
        console._on_new_task()
    assert console.task == "kn"


def test_plan_previews_the_motion_with_ghost_arms_and_records_nothing(on_trial_rope) -> None:
    console = on_trial_rope
    panel, cell = console.repeat_panel, console.station.cell
    failures = len(console.library.failures("z_shape"))
    q0 = {arm: cell.joints(arm).positions.copy() for arm in ARMS}
    _action(console, "Planning", panel.plan)
    assert not panel.last_plan.plan.needs_recovery
    m = panel.motion
    assert m is not None and m.refusal is None and m.duration > 1.0
    assert panel.preview.visible and console.scene.marks.visible
    assert any(e.gripper == "closed" for e in m.events)
    # the slider poses both ghost arms where the motion has them then
    t = 0.5 * m.duration
    panel.scrub.value = t
    panel.show_time(t)
    k = round(t / m.dt)
    for arm in ARMS:
        ghost = console.scene.ghosts[arm]
        assert ghost.visible
        np.testing.assert_allclose(ghost.q[:7], m.arms[arm].joints[min(k, len(m.arms[arm].joints) - 1)])
    # nothing moved, nothing recorded
    for arm in ARMS:
        np.testing.assert_allclose(cell.joints(arm).positions, q0[arm], atol=1e-4)
    assert len(console.library.failures("z_shape")) == failures
    panel.clear()
    assert not panel.preview.visible and not any(g.visible for g in console.scene.ghosts.values())


def test_a_preview_that_needs_a_recovery_is_recorded_only_to_teach_one(console) -> None:
    console.choose_task("z_shape")
    console.teach.cancel()
    panel = console.repeat_panel
    panel.reset(3, "s")
    before = len(console.library.failures("z_shape"))
    _action(console, "Planning", panel.plan)
    rp = panel.last_plan
    assert rp.plan.needs_recovery and rp.plan.failure is None
    assert len(console.library.failures("z_shape")) == before
    fid = panel.teach_from(rp)
    assert len(console.library.failures("z_shape")) == before + 1
    assert console.teach.draft.kind == "recovery" and console.teach.draft.failure == fid
    assert fid in console.review_panel.failure_pick.options
    console.teach.cancel()


def test_an_execution_failure_is_in_review_and_the_arms_can_go_home(on_trial_rope, monkeypatch) -> None:
    console = on_trial_rope
    cell, panel = console.station.cell, console.repeat_panel
    before = len(console.library.failures("z_shape"))
    real = cell.execute

    def stuck(trajectories, *args, **kw):  # the arm runs, then is stuck short of its last waypoint
        real({arm: list(w)[: max(1, len(w) // 2)] for arm, w in trajectories.items()}, *args, **kw)
        return Outcome("timed_out", "right arm is 0.7/2.0 cm from its last waypoint after 60 s", "right")

    monkeypatch.setattr(cell, "execute", stuck)
    with pytest.raises(RuntimeError, match="0.7/2.0 cm"):
        panel.repeat_one()
    monkeypatch.undo()
    failures = console.library.failures("z_shape")
    assert len(failures) == before + 1 and failures[-1].kind == "execution"
    fid = failures[-1].id
    assert fid in console.review_panel.failure_pick.options
    assert panel.recovery_modal is not None  # the failure modal: home, teach, later
    assert any(cell.holding(arm) for arm in ARMS)  # stopped with the rope in hand
    _action(console, "Sending the arms home", panel.send_home)
    assert not any(cell.holding(arm) for arm in ARMS) and all(cell.parked(arm) for arm in ARMS)
    console.start_recovery(fid)  # and a recovery is taught from there
    assert console.teach.draft.kind == "recovery" and console.teach.draft.failure == fid
    console.teach.cancel()


def test_the_verdict_is_the_task_judges(console) -> None:
    from app.console.repeat import verdict
    from app.tasks import Judge

    task = console.library.task("z_shape")
    goal = task.goal
    with_truth = SimpleNamespace(ground_truth=lambda: goal)
    ok, why = verdict(task, with_truth, goal)
    assert ok is True and "goal reached" in why
    far = task.steps[0].state
    ok, why = verdict(task, SimpleNamespace(ground_truth=lambda: far), goal)
    assert ok is Judge.of_task(task).verdict(far).success is False and "not reached" in why
    ok, why = verdict(task, SimpleNamespace(ground_truth=lambda: None), goal)  # no ground truth
    assert ok is None and "100% like the goal" in why


def test_stop_halts_the_arms_within_half_a_second(on_trial_rope) -> None:
    console = on_trial_rope
    panel, cell, repeater = console.repeat_panel, console.station.cell, console.repeater
    ended: list[tuple[float, float, str]] = []  # when the step's report came: wall, cell, status
    repeater.after_step = lambda r: ended.append((time.monotonic(), cell.time, r.status))
    try:
        fut = console.actions.start("Repeating one step", panel.repeat_one)
        assert fut is not None

        def moving() -> bool:  # a few parts of the motion have run
            part = re.search(r"part (\d+) of", panel.progress.content)
            return part is not None and int(part.group(1)) >= 5

        _until("the arms to move", moving, timeout=120)
        # the rope is tracked meanwhile in frames of the camera's pipeline (the live view's rate)
        streamed = cell.camera.streamed
        _until("a frame from the pipeline", lambda: cell.camera.streamed > streamed, timeout=30)
        stopped_at, cell_at = time.monotonic(), cell.time
        panel.stop()
        fut.result(timeout=30)
    finally:
        repeater.after_step = console._after_step
    wall, cell_time, status = ended[-1]
    assert status == "stopped"
    # the arms hold where they were at the next control step: the cell's clock, which runs the
    # arms, went on by a control step or a tracked frame's worth, far from half a second
    assert cell_time - cell_at < 0.5
    print(
        f"stop -> step over: {wall - stopped_at:.3f} s wall, {cell_time - cell_at:.3f} s of the cell's clock"
    )


def test_waypoint_labels_close_together_are_stacked() -> None:
    from app.console.scene import LABEL_STEP, label_heights

    h = label_heights([np.zeros(3), np.array([0.01, 0, 0]), np.array([0.5, 0, 0]), np.array([0, 0.01, 0])])
    assert h == pytest.approx([LABEL_STEP, 2 * LABEL_STEP, LABEL_STEP, 3 * LABEL_STEP])


def test_a_trial_reset_lays_the_rope_ropecpd_repeat_lays(console) -> None:
    from app.repeat import lay_trial_rope
    from app.sim.cell import SimCell

    console.repeat_panel.reset(4, "trial")
    here = console.station.cell.ground_truth()
    other = SimCell(seed=0, shape="straight")
    try:
        lay_trial_rope(other, 4)
        np.testing.assert_allclose(here[:, :2], other.ground_truth()[:, :2], atol=0.01)
    finally:
        other.close()


def test_a_failures_rope_is_drawn_in_review_and_in_the_scene_only_while_replayed(console) -> None:
    from app.console.review import top_view

    console.choose_task("z_shape")
    f = console.library.failures("z_shape")[-1]
    review = console.review_panel
    blank = top_view(console.scene.table, [])
    review.failure_pick.value = f.id
    review.draw_picture()  # what picking it in the dropdown does
    picture = review.picture.image
    assert picture.shape == blank.shape and (picture != blank).any(axis=2).sum() > 200
    assert f.id in review.caption.content and f.best_step in review.caption.content
    assert not console.scene.failure_rope.visible  # picked: in the panel, not over the live rope
    review.show_failure(f.id)  # a recovery being taught for it shows it in the scene
    assert console.scene.failure_rope.visible
    _action(console, "Planning", console.repeat_panel.plan)  # any action: hidden again
    assert not console.scene.failure_rope.visible
    review.show_failure(f.id)
    console.choose_task("kn")
    assert not console.scene.failure_rope.visible
    assert (review.picture.image == blank).all()  # a task without failures: the bare table


def test_the_scene_layers_can_be_hidden(console) -> None:
    scene = console.scene
    for layer in console.view.layers:
        scene.show(layer, False)
        assert not scene.shown[layer]
        scene.show(layer, True)
    scene.show("cloud", False)
    assert not scene.cloud.visible
    scene.show("cloud", True)
    assert scene.cloud.visible
    with pytest.raises(ValueError):
        scene.show("arms", False)


def test_a_waypoint_into_the_table_is_refused_over_its_sweep_and_stays_put(console) -> None:
    from app.cell import Waypoint

    console.choose_task("scratch2")
    teach, cell = console.teach, console.station.cell
    teach.start_step("scratch2", "low")
    console.teach_panel.add_waypoint("left")  # its gizmo drawn
    teach.wait_arms()
    w = teach.draft.waypoints[0]
    low = w.position.copy()
    low[2] = cell.table.top - 0.03  # 3 cm into the table top
    # down into the table and back up where it was: the motion ends in a legal pose, and is
    # refused for what it does on the way (the whole sweep is checked, not where it ends)
    down_up = [Waypoint("left", low, w.rotation), Waypoint("left", w.position, w.rotation)]
    m = cell.plan_motion({"left": down_up}, check=True)
    assert m.refusal is not None and m.refusal.limit == "table" and m.refusal.by > 0.02
    assert m.refusal.time < m.duration - 0.5 and m.refusal.waypoint == 0
    console.teach_panel.drag_waypoint(0, low, to_wxyz(w.rotation))
    assert "table top" in console.notices.last_error and "mm past" in console.notices.last_error
    np.testing.assert_allclose(teach.draft.waypoints[0].position, w.position)  # stays put
    np.testing.assert_allclose(console.scene.gizmos[0].position, w.position, atol=1e-6)  # snapped back
    teach.cancel()


def test_a_waypoint_added_to_a_parked_arm_is_at_its_rest_pose(console) -> None:
    cell = console.station.cell
    _action(console, "Sending the arms home", console.repeat_panel.send_home)
    assert cell.parked("left")
    console.choose_task("scratch3")
    console.teach.start_step("scratch3", "from-park")
    r = console.teach.add_waypoint("left")
    np.testing.assert_allclose(
        console.teach.draft.waypoints[r.index].position, cell.rest_pose("left").position
    )
    console.teach.cancel()


def test_the_tracked_rope_is_drawn_paler_where_it_passes_under_itself(console) -> None:
    from app.console.scene import polyline, under_segments
    from app.teaching import Observation

    t = np.linspace(0.0, 2.0 * np.pi, 50)
    bend = np.c_[0.2 * np.cos(t / 2), 0.2 * np.sin(t / 2), np.zeros(50)]
    assert under_segments(bend) == []  # a bend that does not cross
    # a rope curled once over itself (a trochoid), its later part the higher
    curl = np.c_[0.3 * t / (2 * np.pi) + 0.08 * np.sin(t), 0.08 * (1 - np.cos(t)), 0.01 * t / (2 * np.pi)]
    under = under_segments(curl)
    c = ropecpd.topology.crossings(curl)
    assert len(c) == 1 and under == [c[0].under] and c[0].under < c[0].over
    scene = console.scene
    cloud = console.station.latest.cloud
    with console.live.hold():
        scene.draw(Observation(cloud, curl, cloud.time, None), console._joints())
        assert scene.rope_under.visible
        assert np.allclose(scene.rope_under.points, polyline(curl)[under])  # drawn pale, not red
        assert np.allclose(scene.rope.points, np.delete(polyline(curl), under, axis=0))
        scene.draw(Observation(cloud, bend, cloud.time, None), console._joints())
        assert not scene.rope_under.visible and len(scene.rope.points) == len(bend) - 1
