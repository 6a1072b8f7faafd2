"""The console's state handling (app/teaching.py) on a real SimCell and a real task library."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import pytest

import ropecpd
from app.sim import SimCell
from app.teaching import MAX_RECOVERY_MOVES, MAX_RUNS_IN_A_ROW, Repeater, Station, TeachSession, tool_down
from server.library import Library, read_task


@pytest.fixture(scope="module")
def cell() -> SimCell:
    c = SimCell(seed=2, shape="bent")
    yield c
    c.close()


@pytest.fixture()
def fresh(cell: SimCell, tmp_path: Path) -> tuple[Station, Library]:
    cell.reset(seed=2, shape="bent")
    station = Station(cell)
    return station, Library(tmp_path).load()


def _teach_drag(teach: TeachSession, end: np.ndarray) -> None:
    """Grasp the rope at ``end`` with the left arm, drag it 10 cm, let go (the tool 4 mm above the
    tracked node: its fingertips then keep off the table)."""
    R = tool_down("left")
    end = end + [0, 0, 0.004]
    assert teach.add_waypoint("left", end + [0, 0, 0.08], R, wait=True).ok
    assert teach.add_waypoint("left", end, R, wait=True).ok
    assert "holding the rope" in teach.set_gripper(1, "closed").detail
    assert teach.add_waypoint("left", end + [0.1, 0.1, 0.05], R, wait=True).ok
    assert teach.add_waypoint("left", end + [0.1, 0.1, 0.0], R, "open", wait=True).ok


def test_start_step_records_the_tracked_rope_not_ground_truth(fresh: tuple[Station, Library]) -> None:
    station, library = fresh
    teach = TeachSession(station, library)
    draft = teach.start_step("demo", "first")
    truth = station.cell.ground_truth()
    # the tracked chain lies along the rope (within 2 cm per node, either end first)...
    err = min(
        np.linalg.norm(draft.state - truth, axis=1).mean(),
        np.linalg.norm(draft.state[::-1] - truth, axis=1).mean(),
    )
    assert err < 0.02
    # ...and is the tracker's estimate, not the simulator's nodes
    assert not np.allclose(draft.state, truth) and not np.allclose(draft.state[::-1], truth)


def test_dragging_a_waypoint_moves_the_arm_and_unreachable_poses_are_refused(
    fresh: tuple[Station, Library],
) -> None:
    station, library = fresh
    teach = TeachSession(station, library)
    teach.start_step("demo", "drag")
    cell = station.cell
    q0 = cell.joints("left").positions.copy()
    r = teach.add_waypoint("left")
    assert r.ok and r.index == 0
    target = cell.pose("left").position + np.array([0.05, -0.1, -0.15])
    assert teach.move_waypoint(0, target).ok
    station.step(1.0)
    assert np.linalg.norm(cell.pose("left").position - target) < 0.01
    assert np.abs(cell.joints("left").positions - q0).max() > 0.05
    before = teach.draft.waypoints[0].position.copy()
    refused = teach.move_waypoint(0, [0.0, 3.0, 0.2])
    assert not refused.ok and "no IK solution" in refused.detail
    assert np.array_equal(teach.draft.waypoints[0].position, before)
    station.step(0.5)
    assert np.linalg.norm(cell.pose("left").position - target) < 0.01


def test_waypoints_delete_reorder_and_grippers(fresh: tuple[Station, Library]) -> None:
    station, library = fresh
    teach = TeachSession(station, library)
    teach.start_step("demo", "edit")
    home = station.cell.pose("right").position
    for dz in (0.0, -0.05, -0.1):
        assert teach.add_waypoint("right", home + [0, 0, dz], tool_down("right")).ok
    teach.reorder(2, 0)
    z = [w.position[2] for w in teach.draft.waypoints]
    assert z == pytest.approx([home[2] - 0.1, home[2], home[2] - 0.05])
    teach.delete_waypoint(1)
    assert len(teach.draft.waypoints) == 2
    r = teach.set_gripper(0, "closed")
    assert teach.draft.waypoints[0].gripper == "closed"
    assert "acts when the arm gets there" in r.detail  # the arm is elsewhere: the gripper waits
    assert not station.cell.holding("right")
    with pytest.raises(ValueError):
        teach.move_waypoint(5, home)


def test_save_writes_the_step_to_the_library_file(fresh: tuple[Station, Library]) -> None:
    station, library = fresh
    teach = TeachSession(station, library)
    with pytest.raises(ValueError, match="no waypoints"):
        teach.start_step("demo", "empty")
        teach.save()
    draft = teach.start_step("demo", "drag-end")
    _teach_drag(teach, draft.state[0])
    scenario = teach.save()
    assert scenario.name == "drag-end" and scenario.kind == "step"
    assert len(scenario.trajectories["left"]) == 4 and "right" not in scenario.trajectories
    assert scenario.trajectories["left"].grippers == ("open", "closed", "closed", "open")
    on_disk = read_task(library.root / "demo.mcap")
    assert [s.name for s in on_disk.steps] == ["drag-end"]
    assert np.allclose(on_disk.steps[0].state, draft.state)
    assert teach.draft is None


def _taught_drag_step(cell: SimCell, tmp_path: Path) -> tuple[Station, Library, TeachSession, Any]:
    """A library with one taught step, 'drag-end' of task 'demo', on the bent rope of seed 2."""
    cell.reset(seed=2, shape="bent")
    station = Station(cell)
    library = Library(tmp_path).load()
    teach = TeachSession(station, library)
    draft = teach.start_step("demo", "drag-end")
    _teach_drag(teach, draft.state[0])
    teach.save()
    return station, library, teach, draft


def test_repeat_recovery_and_review(cell: SimCell, tmp_path: Path) -> None:
    station, library, teach, draft = _taught_drag_step(cell, tmp_path)

    # the same rope again: the planner picks the step with high similarity and it runs
    cell.reset(seed=2, shape="bent")
    station.restart_tracking()
    frames: list[object] = []
    repeat = Repeater(station, library, on_frame=frames.append)
    plan = repeat.plan("demo")
    assert plan.plan.step == "drag-end" and not plan.plan.needs_recovery
    assert plan.plan.similarities["drag-end"] > 0.9
    assert np.linalg.norm(plan.warped["left"] - plan.taught["left"], axis=1).max() < 0.03
    report = repeat.execute(plan)
    assert report.status == "done", report.detail
    assert len(frames) > 1  # tracked while the motion ran
    end = station.observe().nodes
    assert np.linalg.norm(end[0] - draft.state[0]) > 0.05  # the rope was dragged

    # now the rope lies as the demonstration left it: unlike the step, so a recovery is needed
    report = repeat.run_step("demo")
    assert report.status == "needs_recovery"
    failure = report.plan.plan.failure
    assert failure in {f.id for f in library.failures("demo")}
    draft = teach.start_recovery("demo", failure)
    assert draft.kind == "recovery"
    assert np.allclose(draft.state, library.failure("demo", failure).state)
    # a "recovery" that teaches nothing (one waypoint in the air, no grasp) is refused, the draft kept
    assert teach.add_waypoint("right", cell.pose("right").position + [0, 0, -0.05], tool_down("right")).ok
    with pytest.raises(ValueError, match="must raise that by 5%"):
        teach.save()
    assert teach.draft is draft and len(draft.waypoints) == 1
    teach.delete_waypoint(0)
    # one that drags the end back where the step found it is kept
    taught, moved = library.task("demo").steps[0].state, library.failure("demo", failure).state
    k = int(np.argmin(np.linalg.norm(moved[:, :2] - (taught[0, :2] + [0.1, 0.1]), axis=1)))
    grab, home, R = moved[k] + [0, 0, 0.004], taught[0] + [0, 0, 0.004], tool_down("left")
    for p, g in (
        (grab + [0, 0, 0.08], "open"),
        (grab, "closed"),
        (grab + [0, 0, 0.05], "closed"),
        (home + [0, 0, 0.05], "closed"),
        (home, "open"),
        (home + [0, 0, 0.08], "open"),
    ):
        assert teach.add_waypoint("left", p, R, g, wait=True).ok
    recovery = teach.save()
    assert recovery.kind == "recovery" and recovery.failure == failure
    # it joins the planner at once: the failure's state now plans to the recovery
    again = library.plan("demo", moved, record_failure=False)
    assert again.step == recovery.name and not again.needs_recovery
    assert library.failure("demo", failure).recovery == recovery.name

    library.rename_recovery("demo", recovery.name, "lift-right")
    assert read_task(library.root / "demo.mcap").recoveries[0].name == "lift-right"
    assert library.plan("demo", moved, record_failure=False).step == "lift-right"
    library.delete_recovery("demo", "lift-right")
    assert read_task(library.root / "demo.mcap").recoveries == []
    assert library.failure("demo", failure).recovery is None


def test_stop_before_a_step_moves_nothing(cell: SimCell, tmp_path: Path) -> None:
    station, library, teach, draft = _taught_drag_step(cell, tmp_path)
    cell.reset(seed=2, shape="bent")
    station.restart_tracking()
    repeat = Repeater(station, library)
    plan = repeat.plan("demo")
    q = cell.joints("left").positions.copy()
    repeat.stop()
    report = repeat.execute(plan)
    assert report.status == "stopped"
    assert np.allclose(cell.joints("left").positions, q)


def test_a_run_that_keeps_choosing_recoveries_stops_at_the_cap_as_a_failure(
    fresh: tuple[Station, Library],
) -> None:
    """A recovery move that leaves the rope where it was (the arm moves above it) would be chosen
    again and again: the run stops after MAX_RECOVERY_MOVES of them, refusing the next before it
    moves, and says why."""
    station, library = fresh
    rope = station.state()
    far = rope.copy()
    far[:, :2] = far[::-1, :2] * [1.0, -1.0] + [0.0, 0.3]  # a shape unlike the rope on the table
    far[25:, 1] += np.linspace(0.0, 0.3, 25)
    library.teach_step("demo", "elsewhere", far, {}, None)
    plan = library.plan("demo", rope)
    assert plan.needs_recovery and plan.failure is not None
    here = station.cell.pose("left").position
    wps = {
        "left": ropecpd.Trajectory.from_poses(
            "left", [here + [0.02, 0.0, 0.0]], tool_down("left")[None], ["open"]
        )
    }
    library.teach_recovery("demo", plan.failure, wps, name="hover")
    reports = Repeater(station, library).run_task("demo")
    assert [r.plan.plan.step for r in reports] == ["hover"] * (MAX_RECOVERY_MOVES + 1)
    assert [r.status for r in reports] == ["done"] * MAX_RECOVERY_MOVES + ["capped"]
    assert reports[-1].outcome is None  # refused before anything moved
    assert f"after {MAX_RECOVERY_MOVES} recovery moves" in reports[-1].detail


def test_a_step_that_leaves_the_rope_as_it_was_runs_at_most_max_runs_in_a_row(
    fresh: tuple[Station, Library],
) -> None:
    """A taught step whose move does not change the rope (here the arm moves above it) is chosen
    again after each run: the task's run stops once it ran MAX_RUNS_IN_A_ROW times in a row,
    refusing the next run before it moves, says why, and keeps the rope as a failure to teach a
    recovery from."""
    station, library = fresh
    rope = station.state()
    here = station.cell.pose("left").position
    wps = {
        "left": ropecpd.Trajectory.from_poses(
            "left", [here + [0.02, 0.0, 0.0]], tool_down("left")[None], ["open"]
        )
    }
    library.teach_step("demo", "hover", rope, wps, None)
    far = rope.copy()
    far[:, :2] = far[::-1, :2] * [1.0, -1.0] + [0.0, 0.3]
    far[25:, 1] += np.linspace(0.0, 0.3, 25)
    library.teach_step("demo", "last", far, {}, None)
    reports = Repeater(station, library).run_task("demo")
    assert [r.plan.plan.step for r in reports] == ["hover"] * (MAX_RUNS_IN_A_ROW + 1)
    assert [r.status for r in reports] == ["done"] * MAX_RUNS_IN_A_ROW + ["capped"]
    assert reports[-1].outcome is None
    assert f"ran {MAX_RUNS_IN_A_ROW} times in a row" in reports[-1].detail
    failure = library.task("demo").failures[reports[-1].failure]
    assert failure.kind == "execution" and failure.best_step == "hover"


def test_a_recovery_of_several_moves_is_followed_in_its_order(fresh: tuple[Station, Library]) -> None:
    """After move k of a recovery has run, the repeat chooses between move k + 1 and the taught
    steps, even where the rope looks more like move k's own start; with no move left and no step
    at the threshold, it chooses among every scenario again."""
    station, library = fresh
    rope = station.state()
    far = rope.copy()
    far[:, :2] = far[::-1, :2] * [1.0, -1.0] + [0.0, 0.3]
    far[25:, 1] += np.linspace(0.0, 0.3, 25)
    library.teach_step("demo", "elsewhere", far, {}, None)
    fid = library.plan("demo", rope).failure
    assert fid is not None
    bent = rope.copy()
    bent[:, 1] += 0.03 * np.exp(-0.5 * ((np.arange(len(rope)) - 25) / 5.0) ** 2)
    wps = {
        "left": ropecpd.Trajectory.from_poses("left", [[0.3, 0.2, 0.2]], tool_down("left")[None], ["open"])
    }
    library.teach_recovery("demo", fid, wps, name="first")
    library.teach_recovery("demo", fid, wps, name="second", state=bent)
    repeat = Repeater(station, library)
    assert repeat.following("demo") is None
    assert repeat.plan("demo").plan.step == "first"  # the rope is the first move's start
    repeat.after = "first"
    assert repeat.following("demo") == ["elsewhere", "second"]
    plan = repeat.plan("demo").plan
    assert plan.step == "second" and not plan.needs_recovery
    assert plan.similarities["first"] > plan.similarities["second"]
    repeat.after = "second"  # the last move: only the step is next, and it does not fit
    assert repeat.following("demo") == ["elsewhere"]
    assert repeat.plan("demo").plan.step == "first"


def test_fit_reach_tilts_the_tool_where_the_arm_cannot_reach_straight_down(cell: SimCell) -> None:
    from app.cell import Waypoint
    from app.reach import fit_reach

    cell.reset(seed=2, shape="bent")
    R = tool_down("right")
    base = cell.kinematics("right").base[:3, 3]

    def grasp(x: float, y: float) -> list[Waypoint]:
        p = np.array([x, y, 0.013])
        up, lift = p + [0, 0, 0.08], p + [0, 0, 0.05]
        return [
            Waypoint("right", up, R),
            Waypoint("right", p, R, "closed"),
            Waypoint("right", lift, R, "closed"),
        ]

    easy = grasp(0.0, -0.05)  # half a metre from the right arm's base: straight down is fine
    assert cell.check("right", easy)[0] is None
    same, tilt = fit_reach(cell, "right", easy)
    assert same is easy and tilt == 0.0
    near = grasp(-0.02, -0.27)  # 23 cm from the base: the elbow cannot fold that far
    assert cell.check("right", near)[0] is not None
    fitted, tilt = fit_reach(cell, "right", near)
    assert tilt > 0.0 and cell.check("right", fitted)[0] is None
    for a, b in zip(near, fitted, strict=True):
        np.testing.assert_array_equal(a.position, b.position)  # the tool tip goes where it was sent
        assert a.gripper == b.gripper
        down = b.rotation[:, 2]  # the tool's approach direction (its z axis)
        assert down[2] < -0.5 and np.dot(down[:2], base[:2] - b.position[:2]) > 0.0  # tipped back
    assert cell.execute({"right": fitted}).ok


def test_undo_and_redo_take_back_waypoint_edits_a_drag_at_a_time(fresh: tuple[Station, Library]) -> None:
    station, library = fresh
    teach = TeachSession(station, library)
    teach.start_step("demo", "undo")
    R = tool_down("left")
    start = station.cell.pose("left").position
    assert teach.add_waypoint("left", start + [0.0, 0.0, -0.05], R, wait=True).ok
    placed = teach.draft.waypoints[0].position.copy()
    for k in range(1, 4):  # one drag: three moves
        assert teach.move_waypoint(0, placed + [0.01 * k, 0.0, 0.0]).ok
    teach.end_edit()
    assert teach.set_gripper(0, "closed").ok
    assert teach.undo().ok  # the gripper
    assert teach.draft.waypoints[0].gripper == "open"
    r = teach.undo()  # the whole drag
    assert r.ok and r.index == 0
    np.testing.assert_allclose(teach.draft.waypoints[0].position, placed)
    teach.wait_arms()
    assert np.linalg.norm(station.cell.pose("left").position - placed) < 0.01  # the arm followed back
    assert teach.redo().ok
    np.testing.assert_allclose(teach.draft.waypoints[0].position, placed + [0.03, 0.0, 0.0])
    assert teach.undo().ok and teach.undo().ok  # the drag, then the waypoint itself
    assert teach.draft.waypoints == [] and not teach.undo().ok
    assert teach.redo().ok and len(teach.draft.waypoints) == 1
    assert teach.add_waypoint("left").ok and not teach.redo().ok  # a new edit forgets the undone
