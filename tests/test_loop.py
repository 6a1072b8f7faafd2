"""The one task loop (app.loop.Repeater): what the console's buttons and ``ropecpd repeat`` run."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from app import repeat, tasks
from app.cell import Waypoint
from app.loop import Repeater, clear_view, finished, goal_check, settle
from app.teaching import tool_down
from ropecpd.planner import CROSSING_HEIGHT, sure_crossings

SHIPPED = Path(__file__).resolve().parent.parent / "recordings"


@pytest.fixture(scope="module")
def trial(tmp_path_factory: pytest.TempPathFactory) -> repeat.Trial:
    t = repeat.new_trial("z_shape", SHIPPED, tmp_path_factory.mktemp("sessions"))
    yield t
    t.cell.close()


def _planned(trial: repeat.Trial, seed: int):
    """The loop on this seed's trial rope, tracked afresh, and its first decision."""
    repeat.lay_trial_rope(trial.cell, seed)
    trial.station.restart_tracking()
    repeater = Repeater(trial.station, trial.library)
    return repeater, repeater.plan("z_shape")


def test_clearing_the_view_leaves_an_arm_that_holds_the_rope_where_it_is(trial: repeat.Trial) -> None:
    cell, station = trial.cell, trial.station
    repeat.lay_trial_rope(cell, 3)
    station.restart_tracking()
    station.observe()
    node = cell.ground_truth()[5]
    R = tool_down("right")
    grasp = [
        Waypoint("right", node + [0, 0, 0.08], R),
        Waypoint("right", node + [0, 0, 0.004], R, "closed"),
        Waypoint("right", node + [0, 0, 0.05], R, "closed"),
    ]
    assert cell.execute({"right": grasp}).ok and cell.holding("right")
    assert cell.follow("left", [0.1, 0.1, 0.25], tool_down("left"))
    cell.step(2.0)
    held = cell.pose("right").position.copy()
    clear_view(station)
    assert cell.parked("left") and not cell.parked("right")
    assert abs(cell.pose("left").position[1]) > cell.table.half[1]  # beyond the table's edge
    assert cell.holding("right")
    assert np.linalg.norm(cell.pose("right").position - held) < 0.01  # still holding the rope up
    cell.open_gripper("right")


def test_the_consoles_whole_task_repeat_is_the_loop_ropecpd_repeat_measures(trial: repeat.Trial) -> None:
    """'Repeat whole task' after 'Reset rope' (``Repeater.run_task`` on the station, as the
    console calls it) ends the task on a trial rope as ``ropecpd repeat``'s trial does: the arms
    clear the camera's view between steps in both, so the second step is planned on the whole
    rope, not on one half hidden under the arm that made the first fold."""
    cell, station = trial.cell, trial.station
    seed = 1
    repeat.lay_trial_rope(cell, seed)
    station.restart_tracking()
    frames: list = []
    progress: list = []
    reports = Repeater(station, trial.library, on_frame=frames.append, on_progress=progress.append).run_task(
        "z_shape"
    )
    assert [r.status for r in reports] == ["done", "done"], [r.detail for r in reports]
    assert [r.step for r in reports] == [s.name for s in trial.task.steps]
    console_final = cell.ground_truth()
    result = repeat.run_trial(trial, 0, seed)
    assert result.success, result.reason
    assert [s.status for s in result.steps] == ["done", "done"]
    goal = trial.task.goal
    tol = tasks.tolerance(goal, [s.state for s in trial.task.steps])
    assert tasks.judge(trial.spec, goal, console_final, tol).success
    assert frames  # the console draws every tracked frame
    said = [p.text() for p in progress]
    assert said[0] == "planning decision 1" and "step 1 of 2 (fold-left): part 1 of" in said[1]
    assert any(t.startswith("step 2 of 2 (fold-right): part") for t in said)
    assert said[-1] == "step 2 of 2 (fold-right): arms clearing the view"


def test_a_preview_records_no_failure_until_the_operator_keeps_it(trial: repeat.Trial) -> None:
    cell, station, library = trial.cell, trial.station, trial.library
    cell.reset(2, "random")  # a rope no step of z_shape starts from
    station.restart_tracking()
    repeater = Repeater(station, library)
    before = set(trial.task.failures)
    rp = repeater.plan("z_shape", record=False)
    assert rp.plan.needs_recovery and rp.plan.failure is None
    assert set(trial.task.failures) == before
    fid = repeater.record_failure(rp)
    kept = library.failure("z_shape", fid)
    assert kept.kind == "planning" and np.array_equal(kept.state, rp.observation.nodes)
    library.delete_failure("z_shape", fid)


def test_a_step_whose_execution_fails_is_kept_as_an_execution_failure(trial: repeat.Trial) -> None:
    library = trial.library
    repeater, rp = _planned(trial, 5)
    assert not rp.plan.needs_recovery
    report = repeater.execute(rp, timeout=0.5)  # the arm cannot get there in time
    assert report.status == "failed" and report.failure is not None
    kept = library.failure("z_shape", report.failure)
    assert kept.kind == "execution" and rp.plan.step in kept.detail
    assert report.failure_id == report.failure


def test_the_loop_refuses_a_step_that_would_break_a_limit_before_anything_moves(trial: repeat.Trial) -> None:
    from dataclasses import replace

    cell, library = trial.cell, trial.library
    repeater, rp = _planned(trial, 6)
    arm = next(iter(rp.trajectories))
    sunk = [replace(w, position=w.position - [0, 0, 0.05]) for w in rp.trajectories[arm]]  # into the table
    q = cell.joints(arm).positions.copy()
    report = repeater.execute(replace(rp, trajectories={arm: sunk}))
    assert report.status == "refused" and report.refusal is not None and report.refusal.limit == "table"
    assert np.allclose(cell.joints(arm).positions, q)  # nothing moved
    kept = library.failure("z_shape", report.failure)
    assert kept.kind == "execution" and "refused" in kept.detail


def test_stop_halts_the_arms_within_a_control_step_mid_motion(trial: repeat.Trial) -> None:
    import threading
    import time

    cell = trial.cell
    repeater, rp = _planned(trial, 8)
    start = cell.time
    done: list = []
    worker = threading.Thread(target=lambda: done.append(repeater.execute(rp)))
    worker.start()
    while cell.time < start + 1.0:  # well into the motion
        time.sleep(0.001)
    asked = cell.time
    repeater.stop()
    worker.join(30)
    (report,) = done
    assert report.status == "stopped", report.detail
    assert report.outcome.duration - (asked - start) < 0.1  # simulated seconds after the stop
    arm = next(iter(rp.trajectories))
    q = cell.joints(arm).positions.copy()
    cell.step(0.5)
    assert np.abs(cell.joints(arm).positions - q).max() < 0.01  # and they stay where they stopped


def test_a_fresh_chain_that_goes_the_other_way_round_a_loop_reorders_the_rope():
    from app.loop import reorders

    # a rope laid in a loop: in along x, round a circle, out along x
    t = np.linspace(0.0, 2.0 * np.pi, 24)
    loop = np.column_stack([0.06 * np.sin(t), 0.06 * (1.0 - np.cos(t)), np.zeros(24)])
    tails = np.column_stack([np.linspace(-0.3, -0.02, 13), np.zeros(13), np.zeros(13)])
    old = np.vstack([tails, loop, tails[::-1] * [-1.0, 1.0, 1.0]])
    assert not reorders(old, old) and not reorders(old, old[::-1])  # either end may come first
    slid = np.vstack([old[2:], old[-1] + (old[-1] - old[-3])])  # slid two nodes along the rope
    assert not reorders(old, slid)
    # the same nodes, but the loop walked the other way round (in by the way out at the crossing)
    other = old.copy()
    other[13:37] = loop[::-1]
    assert reorders(old, other)


def test_a_run_of_the_whole_task_chooses_first_from_its_first_step(trial: repeat.Trial) -> None:
    repeater = Repeater(trial.station, trial.library)
    assert repeater.following("z_shape") is None  # a decision alone: every scenario
    repeater.starting = True  # the first decision of run_task
    assert repeater.following("z_shape") == [trial.task.steps[0].name]
    repeater.after = trial.task.steps[0].name  # a recovery under way is followed instead
    assert repeater.following("z_shape") is None


def test_after_a_step_that_ran_on_course_the_next_step_is_tried_first(trial: repeat.Trial) -> None:
    repeater = Repeater(trial.station, trial.library)
    first, second = (s.name for s in trial.task.steps)
    repeater.on_course = first
    assert repeater.following("z_shape") == [second]
    repeater.on_course = second  # the last step: the goal check decides what comes after it
    assert repeater.following("z_shape") is None
    repeater.on_course = first
    repeater.FOLLOW_ON_COURSE = False
    assert repeater.following("z_shape") is None


def test_once_a_recovery_is_done_the_run_takes_up_the_step_it_was_due_to_run(trial: repeat.Trial) -> None:
    """After a recovery was taught and demonstrated (``taught``), the next decision tries first
    the step the run was due to run (``resume``) and the one after it; with no step due, or no
    recovery just done, every scenario as usual."""
    repeater = Repeater(trial.station, trial.library)
    first, second = (s.name for s in trial.task.steps)
    repeater.taught, repeater.resume = True, first
    assert repeater.following("z_shape") == [first, second]
    repeater.resume = second
    assert repeater.following("z_shape") == [second]
    repeater.resume = None
    assert repeater.following("z_shape") is None
    repeater.taught, repeater.resume = False, first
    assert repeater.following("z_shape") is None
    assert repeater._due("z_shape", first, strayed=False) == second
    assert repeater._due("z_shape", first, strayed=True) == first
    assert repeater._due("z_shape", second, strayed=False) is None


def test_the_goal_check_tells_a_finished_rope_from_one_a_step_short_of_it(trial: repeat.Trial) -> None:
    """``goal_check``: the goal itself, moved on the table, is reached; the last step's start is
    not (it is more like that start than the goal); a rope crossing itself the other way round
    from a goal that crosses itself is said to, though its plan view is the goal's."""
    t = trial.library.task("z_shape")
    c, s = np.cos(0.3), np.sin(0.3)
    moved = t.goal @ np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]]).T + [0.03, -0.02, 0]
    end = goal_check(trial.library, "z_shape", moved)
    assert end.reached and end.reason == "" and end.similarity > 0.95
    short = goal_check(trial.library, "z_shape", t.steps[-1].state)
    assert not short.reached and short.step == t.steps[-1].name and t.steps[-1].name in short.reason
    assert short.undone  # the last step's work looks undone: the loop runs it again...
    stuck = replace(short, runnable=False)  # ...unless no step would run on the rope now
    assert not stuck.undone and not stuck.reached and "no step would run" in stuck.reason

    loop, _ = repeat.open_library("loop", SHIPPED)
    goal = loop.task("loop").goal
    assert goal_check(loop, "loop", goal).reached
    over = sure_crossings(goal, CROSSING_HEIGHT)
    assert over  # the loop's goal has a strand lying on the other
    i, j, top = over[0]
    low = j if top == i else i
    flipped = goal.copy()  # the strand below lifted over the one on top: the same plan view
    off = np.abs(np.arange(len(goal)) - low)
    near = off <= 3
    flipped[near, 2] += 2.5 * (goal[top, 2] - goal[low, 2]) * (1 - off[near] / 4)
    assert sure_crossings(flipped, CROSSING_HEIGHT)[0][2] != top
    wrong = goal_check(loop, "loop", flipped)
    assert wrong.crosses_otherwise and not goal_check(loop, "loop", goal).crosses_otherwise


def test_the_goal_is_checked_after_the_last_step_and_an_undone_step_runs_again(trial: repeat.Trial) -> None:
    """After the last taught step the loop checks the rope against the goal (``goal_check``):
    reached, the run ends there. Put the rope back as it was before the last step once that has
    run: the rope is more like the last step's start than the goal (its work undone), so the run
    does not end as if it had worked: it runs the last step again and ends at the goal. Swap the
    goal for a rope nothing leads to: the run ends, the check saying the goal is not confirmed."""
    cell, station, library = trial.cell, trial.station, trial.library
    repeat.lay_trial_rope(cell, 4)
    station.restart_tracking()
    repeater = Repeater(station, library)
    reports = repeater.run_task("z_shape")
    assert [r.status for r in reports] == ["done", "done"]
    assert len(repeater.checks) == 1 and repeater.end.reached
    assert finished(reports, "fold-right", repeater.end)

    goal = library.task("z_shape").goal
    kept: dict[str, np.ndarray] = {}

    def put_back(report) -> None:  # the first fold-right's work undone: its rope laid again
        if report.step == "fold-right" and "undone" not in kept:
            kept["undone"] = kept["before"]
            cell.reset(4, nodes=kept["before"][:, :2])
            station.restart_tracking()
            settle(station)

    def before(k: int) -> None:  # the rope as fold-right found it
        if k == 1:
            kept.setdefault("before", cell.ground_truth())

    repeat.lay_trial_rope(cell, 4)
    station.restart_tracking()
    undoing = Repeater(station, library, after_step=put_back, before_plan=before)
    reports = undoing.run_task("z_shape")
    assert [r.step for r in reports] == ["fold-left", "fold-right", "fold-right"], [r.detail for r in reports]
    assert [c.undone for c in undoing.checks] == [True, False] and undoing.end.reached
    assert "fold-right's start" in undoing.checks[0].reason
    assert finished(reports, "fold-right", undoing.end)

    s = np.linspace(0.0, 1.0, len(goal))
    other = np.c_[0.25 * np.cos(3 * s), 0.25 * np.sin(3 * s), np.full_like(s, goal[0, 2])]  # a wide arc
    library.set_goal("z_shape", other)
    try:
        result = repeat.run_trial(trial, 0, 4)
        assert [s.step for s in result.steps] == ["fold-left", "fold-right"]
        assert result.goal_checks == 1 and result.tracked["goal_reached"] is False
        assert repeat.missed_goal(result)
    finally:
        library.set_goal("z_shape", goal)


def test_a_decision_refused_for_its_crossings_says_so() -> None:
    """``Plan.crossed``: the knot's ``tuck`` start with one of its crossings turned over (the
    strand below lifted over the other: the same plan view) needs a recovery because of its
    crossings, which the loop then looks at again before asking (``Repeater.plan``); the start
    as taught does not, and a rope like nothing taught needs one for its similarity alone."""
    library, _ = repeat.open_library("knot", SHIPPED)
    tuck = library.task("knot").find("tuck").state
    assert not library.plan("knot", tuck, record_failure=False).crossed
    i, j, top = sure_crossings(tuck, CROSSING_HEIGHT)[-1]
    low = j if top == i else i
    off = np.abs(np.arange(len(tuck)) - low)
    near = off <= 3
    flipped = tuck.copy()
    flipped[near, 2] += 2.5 * (tuck[top, 2] - tuck[low, 2]) * (1 - off[near] / 4)
    plan = library.plan("knot", flipped, record_failure=False)
    assert plan.needs_recovery and plan.crossed and "crosses otherwise" in plan.reason
    s = np.linspace(0.0, 1.0, len(tuck))
    far = np.c_[0.6 * s, 0.15 * np.sin(2 * np.pi * s), np.full_like(s, tuck[0, 2])]  # an S: like no step
    plan = library.plan("knot", far, record_failure=False)
    assert plan.needs_recovery and not plan.crossed


def test_a_step_counts_as_astray_only_where_a_stretch_of_rope_is_off_course() -> None:
    """``astray``: three nodes beyond 2.5 node spacings of where the step should have left the
    rope; one node off (a tracker's glitch) or the whole rope a little off is on course."""
    from app.loop import astray

    s = np.linspace(0.0, 1.0, 50)
    rope = np.c_[s, np.zeros_like(s), np.zeros_like(s)]  # spacing 1/49 m: limit 5.1 cm
    off = np.full(50, 0.03)
    assert astray("fold", off, rope) is None
    off[7] = 0.2
    assert astray("fold", off, rope) is None
    off[:3] = 0.06
    a = astray("fold", off, rope)
    assert a is not None and a.step == "fold" and a.node == 7
    assert a.distance == pytest.approx(0.06) and a.limit == pytest.approx(2.5 / 49)
    assert "fold left the rope 6.0 cm from where it should lie" in a.text


def test_a_move_that_left_no_rope_where_its_gripper_let_go_is_astray() -> None:
    """``released`` finds where each held gripper opens; ``misplaced``: the stretch of rope the
    gripper held (the nodes near the one nearest where it closed, on the rope it was planned
    on), tracked after the move, farther than 2 node spacings from such a point (in plan) counts
    as astray, even when another strand passes a few centimetres from there, unless rope lies
    within ``near`` of it; a gripper that never held anything is not checked."""
    from app.loop import misplaced, place_off, released
    from ropecpd import Trajectory

    down = tool_down("right")
    path = [((0.3, 0.1, 0.1), "open"), ((0.3, 0.2, 0.01), "closed"), ((0.2, 0.2, 0.05), "closed")]
    path += [((0.1, 0.2, 0.012), "open"), ((0.1, 0.2, 0.1), "open")]
    move = Trajectory([Waypoint("right", p, down, g) for p, g in path])
    idle = Trajectory([Waypoint("left", (0.0, -0.3, 0.1), tool_down("left"), "open")])
    moves = {"right": move, "left": idle}
    places = released(moves)
    assert list(places) == ["right"]
    np.testing.assert_allclose(places["right"], [[0.1, 0.2, 0.012]])
    s = np.linspace(0.0, 1.0, 50)
    planned = np.c_[s - 0.2, np.full_like(s, 0.2), np.full_like(s, 0.008)]  # node 25 under the grasp
    rope = planned + [-0.2, 0.0, 0.0]  # carried 20 cm: node 25 lies at the place
    off = place_off(moves, planned, rope)
    assert list(off) == ["right"]
    assert off["right"][0] == pytest.approx(0.0, abs=1e-9) and misplaced("lay", off, rope) is None
    beside = rope + [0.0, 0.05, 0.0]  # laid 5 cm to the side: beyond 2 spacings (4.1 cm)
    a = misplaced("lay", place_off(moves, planned, beside), beside)
    assert a is not None and a.arm == "right" and a.distance == pytest.approx(0.05)
    assert a.limit == pytest.approx(2.0 / 49)
    assert "lay left no rope where the right gripper laid it down: the rope lies 5.0 cm" in a.text
    near = rope + [0.0, 0.03, 0.0]  # 3 cm: the gripper's width and the tracker's error
    assert misplaced("lay", place_off(moves, planned, near), near) is None
    # another strand passes 3 cm from the place (nodes 40-49 bent back), the held one 5 cm beside
    spacing = 1.0 / 49
    across = beside.copy()
    across[40:, :2] = np.c_[np.full(10, 0.13), np.linspace(0.15, 0.25, 10)]
    a = misplaced("lay", place_off(moves, planned, across, spacing), across)
    assert a is not None and a.distance == pytest.approx(0.05)
    assert misplaced("lay", place_off(moves, planned, across), across) is not None
    # rope lying right at the place (within a spacing) is taken for the rope the gripper laid
    across[40:, 0] = 0.11
    off = place_off(moves, planned, across, spacing)
    assert off["right"][0] == pytest.approx(0.01) and misplaced("lay", off, across) is None
    # a gripper that closed on an end: any of the rope at the place will do (the tracked end can lag)
    end = planned.copy()
    end[:, 0] += 0.3 - end[1, 0]  # node 1 under the grasp
    lagging = rope + [0.0, 0.01, 0.0]
    lagging[:5] += [0.0, -0.2, 0.0]
    off = place_off(moves, end, lagging)
    assert off["right"][0] == pytest.approx(0.01) and misplaced("lay", off, lagging) is None


def test_a_step_the_rope_slips_out_of_is_astray_and_never_followed_by_the_next(trial: repeat.Trial) -> None:
    """The rope slips from the gripper half way through z_shape's first fold: the loop finds
    the step astray (``Repeater.astray``: the rope not where its warp was to leave it), and the
    decision after it chooses only between that fold and the recoveries: the fold runs again, or
    a recovery is asked for, saying why; never the second fold as if the first had worked. A fold
    that ran as taught is on course."""
    cell, station, library = trial.cell, trial.station, trial.library
    repeat.lay_trial_rope(cell, 4)
    station.restart_tracking()
    reports = Repeater(station, library).run_task("z_shape")
    assert [r.status for r in reports] == ["done", "done"]
    assert all(r.astray is None and r.off_course is not None for r in reports)

    grasped: dict[str, np.ndarray] = {}

    def slip(obs) -> None:  # the rope slips once the gripper has carried it 8 cm in the first fold
        held = [arm for arm in cell.arms if cell.holding(arm)]
        if grasped.get("done") is not None or not held:
            return
        at = cell.pose(held[0]).position[:2]
        start = grasped.setdefault("at", at.copy())
        if np.linalg.norm(at - start) >= 0.08:
            for arm in held:
                cell.open_gripper(arm)
            grasped["done"] = at

    repeat.lay_trial_rope(cell, 4)
    station.restart_tracking()
    repeater = Repeater(station, library, on_frame=slip)
    reports = repeater.run_task("z_shape", max_steps=2)
    assert "done" in grasped
    first = reports[0]
    assert first.step == "fold-left" and first.astray is not None, first.off_course
    assert "fold-left left the rope" in first.detail
    second = reports[1]
    assert second.step == "fold-left" or (
        second.status == "needs_recovery" and "from where it should lie" in second.detail
    ), (second.step, second.status, second.detail)


def test_the_ends_are_compared_with_the_tracked_chains_ends_whatever_its_numbering() -> None:
    """``ends_off`` pairs each end of where the step should have left the rope with the tracked
    chain's end nearer it (either numbering): an end folded back beside the rope reads far off
    though every node of it lies near some part of the tracked rope."""
    from ropecpd.planner import ends_off, off_course

    s = np.linspace(0.0, 1.0, 50)
    expected = np.c_[s, np.zeros_like(s), np.zeros_like(s)]
    assert np.allclose(ends_off(expected, expected[::-1]), 0.0)
    tracked = expected.copy()
    tracked[-4:] = expected[-8:-4][::-1] + [0.0, 0.01, 0.0]  # the end folded back beside the rope
    assert off_course(expected, tracked).max() < 0.1
    e = ends_off(expected, tracked)
    assert e[0] == pytest.approx(0.0) and e[1] > 0.1
    e = ends_off(expected, tracked[::-1])
    assert e[0] == pytest.approx(0.0) and e[1] > 0.1
    with pytest.raises(ValueError):
        ends_off(expected[:1], tracked)


def test_a_rope_that_moved_between_decisions_is_disturbed_and_a_still_one_is_not() -> None:
    """``disturbed``: three nodes of where the last decision left the rope farther than 2.5
    spacings from the rope now; the same rope renumbered from the other end, or tracked again
    with a few millimetres of noise, is where it was left."""
    from app.loop import disturbed

    s = np.linspace(0.0, 1.0, 50)
    left = np.c_[s, 0.1 * np.sin(3 * s), np.zeros_like(s)]
    rng = np.random.default_rng(0)
    assert disturbed("bend", left, left[::-1] + rng.normal(0.0, 0.003, left.shape)) is None
    knocked = left.copy()
    knocked[20:35, 1] += 0.15 * np.cos(np.linspace(-1.2, 1.2, 15)) ** 2
    d = disturbed("bend", left, knocked)
    assert d is not None and 20 <= d.node < 35 and d.distance > d.limit
    assert "since bend left it, with no arm holding it" in d.text


def test_a_rope_knocked_between_two_steps_is_not_taken_on_as_if_nothing_happened(trial: repeat.Trial) -> None:
    """Something sweeps the rope's middle across the table after z_shape's first fold, before
    the second is planned: the loop finds the rope disturbed (``Repeater.disturbed``: not where
    the fold left it) and the decision chooses only among the first fold and the recoveries, or
    asks for a recovery saying why; never the second fold. In a run where nothing touches it, no
    decision is disturbed."""
    from app import failures

    cell, station, library = trial.cell, trial.station, trial.library
    repeat.lay_trial_rope(cell, 5)
    station.restart_tracking()
    reports = Repeater(station, library).run_task("z_shape")
    assert [r.status for r in reports] == ["done", "done"]
    assert all(r.disturbed is None for r in reports)

    def knock(k: int) -> None:
        if k == 1:
            failures.knock(cell)
            settle(station)

    repeat.lay_trial_rope(cell, 5)
    station.restart_tracking()
    reports = Repeater(station, library, before_plan=knock).run_task("z_shape", max_steps=2)
    assert reports[0].disturbed is None
    second = reports[1]
    assert second.disturbed is not None, [r.detail for r in reports]
    assert "with no arm holding it" in second.detail
    assert second.step != "fold-right" or second.status == "needs_recovery", second.detail
