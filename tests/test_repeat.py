"""Teach and repeat end to end (app/repeat.py, app/tasks.py, app/failures.py): trial ropes, the
success criterion, real repeats of the shipped z_shape task, failure injection and recovery."""

from __future__ import annotations

import json
import shutil
from pathlib import Path
from typing import Any

import numpy as np
import pytest

import ropecpd
from app import failures, repeat, tasks
from app.cli import main as cli_main
from app.scenes import SHIFT_MAX, TURN_MAX, training_rope, trial_rope
from server.library import read_task
from server.session import read_session

SHIPPED = Path(__file__).resolve().parent.parent / "recordings"


@pytest.fixture()
def shipped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """A recordings folder holding a copy of the shipped task files (runs write sessions there)."""
    root = tmp_path / "recordings"
    root.mkdir()
    for name in ("z_shape", "loop"):
        shutil.copy(SHIPPED / f"{name}.mcap", root / f"{name}.mcap")
    monkeypatch.setenv("ROPECPD_RECORDINGS", str(root))
    return root


def _rigid(a: np.ndarray, b: np.ndarray) -> tuple[float, np.ndarray]:
    """Turn (radians) and shift (2,) of the best rigid fit of a onto b, both (N, 2)."""
    A, B = a - a.mean(0), b - b.mean(0)
    h = (A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0]).sum()
    c = (A * B).sum()
    return float(np.arctan2(h, c)), b.mean(0) - a.mean(0)


def test_trial_ropes_are_bent_turned_and_shifted_within_the_limits() -> None:
    base = training_rope()
    seg = np.linalg.norm(np.diff(base, axis=0), axis=1)
    turns, shifts, bends = [], [], []
    for seed in range(200):
        t = trial_rope(base, np.random.default_rng(seed))
        np.testing.assert_allclose(np.linalg.norm(np.diff(t, axis=0), axis=1), seg, rtol=1e-9)
        turn, shift = _rigid(base, t)
        turns.append(abs(turn))
        shifts.append(np.linalg.norm(shift))
        bends.append(tasks.shape_distance(np.c_[base, np.zeros(50)], np.c_[t, np.zeros(50)]))
    assert max(shifts) <= SHIFT_MAX + 1e-9 and max(shifts) > 0.8 * SHIFT_MAX
    # the bend turns the rope's best-fit direction a little as well
    assert max(turns) <= TURN_MAX + np.deg2rad(8) and max(turns) > 0.8 * TURN_MAX
    assert min(bends) > 0.0 and np.median(bends) > 0.02  # every trial rope is bent
    again = trial_rope(base, np.random.default_rng(7))
    np.testing.assert_array_equal(again, trial_rope(base, np.random.default_rng(7)))


def test_shape_distance_ignores_placement_and_node_order_but_not_shape() -> None:
    goal = read_task(SHIPPED / "z_shape.mcap").goal
    a = np.deg2rad(35.0)
    R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    moved = goal @ R.T + [0.2, -0.1, 0.0]
    assert tasks.shape_distance(goal, moved[::-1]) < 1e-9
    straight = np.c_[training_rope(), np.full(50, 0.008)]
    assert tasks.shape_distance(goal, straight) > 0.5
    mirrored = goal * [1, -1, 1]  # an 'S' is not a 'Z'
    assert tasks.shape_distance(goal, mirrored) > 0.3


def test_closed_loop_needs_a_crossing_with_one_strand_on_the_other() -> None:
    # the nodal cubic y^2 = x^2 (x + 1): a loop whose strands cross at t = -1 and t = 1
    t = np.linspace(-1.6, 1.6, 50)
    xy = 0.2 * np.c_[t**2 - 1.0, t * (t**2 - 1.0)]
    flat = np.c_[xy, np.full(50, 0.008)]
    assert tasks.crossings(flat)
    assert not tasks.closed_loop(flat)  # strands through each other, both on the table
    raised = flat.copy()
    c = tasks.crossings(flat)[0]
    raised[c.j - 1 : c.j + 3, 2] = 0.024  # the later strand lies on the earlier one
    assert tasks.closed_loop(raised)
    straight = np.c_[training_rope(), np.full(50, 0.008)]
    assert not tasks.crossings(straight) and not tasks.closed_loop(straight)


def test_shipped_tasks_hold_their_taught_steps_and_goals() -> None:
    z = read_task(SHIPPED / "z_shape.mcap")
    loop = read_task(SHIPPED / "loop.mcap")
    assert [s.name for s in z.steps] == [m.name for m in tasks.spec("z_shape").moves]
    assert len(loop.steps) >= 4
    assert tasks.closed_loop(loop.goal) and not tasks.crossings(z.goal)
    for t in (z, loop):
        assert t.goal is not None and t.goal.shape == (50, 3)
        for step in t.steps:
            assert step.trajectories
            assert "closed" in [g for tr in step.trajectories.values() for g in tr.grippers]  # each grasps
    # every step changes the rope enough that the planner tells its result from its start
    for t in (z, loop):
        states = [s.state for s in t.steps] + [t.goal]
        for a, b in zip(states[:-1], states[1:], strict=True):
            assert ropecpd.similarity(a, b) < 0.8


def test_repeat_cli_runs_real_trials_and_records_them(shipped: Path, capsys: pytest.CaptureFixture) -> None:
    code = cli_main(["repeat", "--task", "z_shape", "--trials", "2", "--seed", "11", "--json", "--jobs", "2"])
    assert code == 0
    out = capsys.readouterr()
    report = json.loads(out.out)  # one JSON object on stdout; the progress bar went to stderr
    assert report["trials"] == 2 and report["jobs"] == 2 and 0.0 <= report["success_rate"] <= 1.0
    # a trial's result is its seed's, whichever process ran it and whatever ran before it
    alone = repeat.repeat("z_shape", 1, 12, progress=False, source=shipped, jobs=1)["per_trial"][0]
    assert [t["seed"] for t in report["per_trial"]] == [11, 12]
    twin = report["per_trial"][1]
    assert alone["success"] == twin["success"] and alone["shape_distance"] == twin["shape_distance"]
    assert [s["eta"] for s in alone["steps"]] == [s["eta"] for s in twin["steps"]]
    assert "repeat z_shape" in out.err
    assert report["successes"] >= 1
    # the same judge on the tracked rope, beside the simulator's, trial by trial and counted
    seen = report["tracked_verdict"]
    assert sum(seen.values()) == 2 and seen["both"] + seen["simulator_only"] == report["successes"]
    for t in report["per_trial"]:
        assert isinstance(t["tracked_verdict"]["success"], bool) and t["tracked_verdict"]["detail"]
        names = [s["step"] for s in t["steps"]]
        assert names[0] == "fold-left"
        assert all(0.0 <= s["eta"] <= 1.0 for s in t["steps"])
        if t["success"]:
            assert names == ["fold-left", "fold-right"]
            assert t["shape_distance"] < 0.3
        log = read_session(t["recording"])
        decisions = [e for e in log.events if e.kind == "PlannerDecision"]
        assert [d.data["step"] for d in decisions] == names
        tracked = [f for f in log.frames if f.tracker == repeat.FRAME_TRACKER]
        truth = [f for f in log.frames if f.tracker == repeat.TRUTH_TRACKER]
        assert len(tracked) > 10 and len(truth) == 1
        # the planner saw the tracker's estimate, never the simulator's rope
        assert not np.allclose(tracked[-1].nodes, truth[0].nodes, atol=1e-4)
    assert (shipped / "z_shape.mcap").read_bytes() == (SHIPPED / "z_shape.mcap").read_bytes()


def test_injected_failures_are_flagged_and_a_taught_recovery_is_picked_next_time(shipped: Path) -> None:
    s = failures.repeat_with_failures("z_shape", 3, seed=21, progress=False)
    first, knock, second = (t["injected"] for t in s["per_trial"])
    assert first["kind"] == "slip" and knock["kind"] == "knock" and second["kind"] == "slip"
    assert first["step"] == first["decision"] == 0 and knock["decision"] == 1  # fold-left slips
    for x in (first, knock, second):
        assert x["flagged"], x  # below 80 % against every taught step
    assert first["taught"] == "recover-slip" and not first["had_recovery"]
    assert second["had_recovery"] and second["chosen"] == "recover-slip"  # recognised, no new teaching
    c = s["injected"]
    assert c["injected"] == 3 and c["missed"] == 0 and c["recoveries_taught"] == 2
    assert c["repeats_after_recovery"] == 1
    # the recoveries went into the run's working library, linked to their failures
    assert not read_task(shipped / "z_shape.mcap").recoveries


def test_a_slip_strikes_the_longest_carry_a_later_step_can_see() -> None:
    """z_shape and loop slip in their first step (a fold across the table, 53 cm); the knot in
    its fifth (the end carried 21 cm round the loop), not its first (7 cm: half of it leaves the
    rope as the step found it); never in the last step, which no decision follows."""
    steps = {name: read_task(SHIPPED / f"{name}.mcap").steps for name in ("z_shape", "loop", "knot")}
    picked = {name: s[failures.slip_step(s)].name for name, s in steps.items()}
    assert picked == {"z_shape": "fold-left", "loop": "fold-left", "knot": "tail-round"}
    one = steps["z_shape"][:1]
    assert failures.slip_step(one) == 0  # a task of one step: nothing follows it, nothing to pick


def test_a_recovery_first_makes_the_failed_move_again_where_it_was_to_lay_the_rope() -> None:
    """With ``redo`` (the failed move as planned: the node it held, where it was to lay it), the
    scripted operator's move grasps that node where it lies now and lays it at that place, not
    the node farthest from the target; the operator only redoes it when the node lies over a
    spacing from there."""
    target = np.c_[training_rope(), np.full(50, 0.008)]
    failure = target.copy()
    failure[35:45, 1] += 0.10  # farthest from the target: what the operator moves otherwise
    failure[18:23, 1] += 0.05  # where the failed move left its node 20
    aim = failures.Aim("right", 20, target[20] + [0.0, 0.01, 0.0])
    arm, wps = failures.recovery_move(failure, target, "right", aim)
    assert arm == "right"
    np.testing.assert_allclose(wps[1][0][:2], failure[20, :2])  # closes on node 20 where it lies
    np.testing.assert_allclose(wps[4][0][:2], aim.place[:2])  # opens where the move was to
    _, other = failures.recovery_move(failure, target, "right")
    assert np.linalg.norm(other[1][0][:2] - failure[20, :2]) > 0.05  # the farthest node instead
    assert failures._off_place(failure, aim) and not failures._off_place(target, aim)


def test_a_miss_strikes_the_last_step_that_lays_the_rope_across_itself() -> None:
    """The knot misses ``over-tail`` (the loop's far side laid over the tail: one crossing in its
    taught start, three in the next step's); tasks whose steps never cross the rope over itself
    miss where they slip."""
    steps = {name: read_task(SHIPPED / f"{name}.mcap").steps for name in ("z_shape", "loop", "knot")}
    picked = {name: s[failures.miss_step(s)].name for name, s in steps.items()}
    assert picked == {"z_shape": "fold-left", "loop": "fold-left", "knot": "over-tail"}


def test_a_missed_step_lays_the_rope_down_to_the_side_away_from_the_rest_of_it() -> None:
    """``failures.miss`` bends the held path: where the gripper closes nothing moves, where it
    opens (and in the rise after) the path lies MISS_DISTANCE sideways to the carry, on the side
    away from the rope's other nodes; a plan that carries nothing is left as it is."""
    from types import SimpleNamespace

    down = ropecpd.Waypoint("left", [0.0, 0.0, 0.1], np.eye(3)).rotation
    path = [((0.0, 0.0, 0.1), "open"), ((0.0, 0.0, 0.02), "closed"), ((0.1, 0.0, 0.06), "closed")]
    path += [((0.2, 0.0, 0.02), "open"), ((0.2, 0.0, 0.1), "open")]
    wps = [ropecpd.Waypoint("left", p, down, g) for p, g in path]
    rope = np.c_[np.zeros((50, 1)), np.linspace(0.1, 0.5, 50), np.full(50, 0.008)]  # all at y > 0
    rp = SimpleNamespace(trajectories={"left": list(wps)})
    assert failures.miss(rp, rope)  # type: ignore[arg-type]
    moved = np.array([w.position for w in rp.trajectories["left"]]) - np.array([w.position for w in wps])
    d = failures.MISS_DISTANCE
    np.testing.assert_allclose(moved[:2], 0.0, atol=1e-12)  # down and closing: where it was planned
    np.testing.assert_allclose(moved[2], [0.0, -0.5 * d, 0.0], atol=1e-12)  # half way: half of it
    np.testing.assert_allclose(moved[3:], [[0.0, -d, 0.0]] * 2, atol=1e-12)  # away from the rope
    assert [w.gripper for w in rp.trajectories["left"]] == [g for _, g in path]
    idle = SimpleNamespace(trajectories={"left": [wps[0], wps[4]]})
    assert not failures.miss(idle, rope)  # type: ignore[arg-type]


def test_a_miss_lays_the_end_sideways_to_the_carrys_last_leg() -> None:
    """A carry bent round a via point (out along x, then back along y) is missed sideways to its
    last leg, the way the rope will lie there, not sideways to the whole carry."""
    from types import SimpleNamespace

    down = ropecpd.Waypoint("left", [0.0, 0.0, 0.1], np.eye(3)).rotation
    legs = [(0.02 * k, 0.0) for k in range(11)] + [(0.2, 0.02 * k) for k in range(1, 11)]
    path = [((0.0, 0.0, 0.1), "open")] + [((x, y, 0.05), "closed") for x, y in legs]
    path += [((0.2, 0.2, 0.02), "open"), ((0.2, 0.2, 0.1), "open")]
    wps = [ropecpd.Waypoint("left", p, down, g) for p, g in path]
    rope = np.c_[np.linspace(-0.5, -0.1, 50), np.zeros((50, 1)), np.full(50, 0.008)]  # all at x < 0
    rp = SimpleNamespace(trajectories={"left": list(wps)})
    assert failures.miss(rp, rope)  # type: ignore[arg-type]
    moved = np.array([w.position for w in rp.trajectories["left"]]) - np.array([w.position for w in wps])
    # the last leg runs along +y: the end goes along x, away from the rope (+x), by MISS_DISTANCE
    np.testing.assert_allclose(moved[-2:], [[failures.MISS_DISTANCE, 0.0, 0.0]] * 2, atol=1e-12)


def _bumped(offsets: list[float]) -> tuple[np.ndarray, list[np.ndarray]]:
    """The straight training rope and that rope with its middle pushed sideways by each offset (m)."""
    target = np.c_[training_rope(), np.full(50, 0.008)]
    bump = np.exp(-0.5 * ((np.arange(50) - 25) / 5.0) ** 2)
    ropes = []
    for off in offsets:
        X = target.copy()
        X[:, 1] += off * bump
        ropes.append(X)
    return target, ropes


class _Seen:
    """The rope as the camera sees it: ``ropes[made]``, changing only when a move is made (a
    station whose cell has no kinematics and no rest poses: every move is tried, the arms stay
    put)."""

    def __init__(self, ropes: list[np.ndarray]) -> None:
        import threading
        from types import SimpleNamespace

        self.ropes, self.made = ropes, 0
        self.cell = SimpleNamespace()
        self.lock = threading.RLock()
        self.latest = None

    def observe(self) -> Any:
        from app.cell import Cloud
        from app.teaching import Observation

        rope = self.ropes[self.made]
        self.latest = Observation(cloud=Cloud(points=rope), nodes=rope, time=0.0)
        return self.latest

    def state(self) -> np.ndarray:
        return self.observe().nodes

    def step(self, seconds: float) -> None:
        pass


@pytest.mark.parametrize(
    ("offsets", "made", "kept"),
    [
        # 20 cm off at the failure, then 6, 10, 8, 15 cm after moves 1-4: moves 1 and 3 helped
        ([0.2, 0.06, 0.1, 0.08, 0.15], 4, [0, 2]),
        # the first move brings the rope within RECOVERED: the operator stops there
        ([0.2, 0.005, 0.1], 1, [0]),
        # the first move makes it worse: no recovery at all
        ([0.2, 0.3, 0.01], 1, []),
    ],
)
def test_scripted_recovery_teaches_each_move_that_helps_from_the_rope_before_it(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, offsets: list[float], made: int, kept: list[int]
) -> None:
    """Each move the scripted operator keeps is a recovery scenario of its own in the library,
    its X_s the rope as it lay just before that move; a move that made the rope less like the
    target is taken back, and the next one starts from where it left the rope."""

    import ropecpd
    from app.teaching import TeachSession
    from server.library import Library

    target, ropes = _bumped(offsets)
    library = Library(tmp_path)
    wps = {"left": ropecpd.Trajectory.from_poses("left", np.zeros((1, 3)), np.eye(3)[None], ["open"])}
    library.teach_step("t", "s", target, wps, None)
    plan = library.plan("t", ropes[0])
    assert plan.needs_recovery and plan.failure is not None

    station = _Seen(ropes)
    starts: list[np.ndarray] = []

    def demonstrate(teach: TeachSession, arm: str, moves: list) -> bool:
        starts.append(teach.draft.state.copy())
        for p, R, g in moves:
            teach.draft.insert(len(teach.draft.waypoints), ropecpd.Waypoint(arm, p, R, g))
        station.made += 1
        return True

    monkeypatch.setattr(failures, "_demonstrate_or_undo", demonstrate)
    names = failures.teach_recovery(station, library, "t", plan.failure, target, "recover")  # type: ignore[arg-type]
    assert len(starts) == made
    # each move was demonstrated from the rope as it lay before it (the failure's for the first)
    for k, X in enumerate(starts):
        np.testing.assert_allclose(X, ropes[k])
    assert names == ["recover", *[f"recover-{i}" for i in range(2, len(kept) + 1)]][: len(kept)]
    for name, k in zip(names, kept, strict=True):
        np.testing.assert_allclose(library.recovery("t", name).state, ropes[k])
    assert library.failure("t", plan.failure).recoveries == names
    # saved: the moves come back from the file in order, linked to their failure
    again = Library(tmp_path).load()
    assert again.failure("t", plan.failure).recoveries == names
    assert [r.failure for r in again.task("t").recoveries] == [plan.failure] * len(names)


@pytest.mark.parametrize(("crosses", "made", "kept"), [(True, 1, [0]), (False, 4, [0, 1])])
def test_the_failed_move_made_again_ends_the_recovery_where_the_target_crosses_itself(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, crosses: bool, made: int, kept: list[int]
) -> None:
    """The failed move made again (``redo``) brings the rope to 91 % like the target: where the
    target lies across itself (a strand laid over another, as the knot's ``over-tail`` lays it),
    the operator stops there, as the planner would go on (80 %), rather than grasping strands of
    a knot one by one towards 97 %; where it does not, the finer moves follow as before (the
    second helps, 96 %; the third and fourth do not and are taken back)."""

    import ropecpd
    from app.teaching import TeachSession
    from server.library import Library

    target, ropes = _bumped([0.2, 0.06, 0.04, 0.1, 0.15])
    library = Library(tmp_path)
    wps = {"left": ropecpd.Trajectory.from_poses("left", np.zeros((1, 3)), np.eye(3)[None], ["open"])}
    library.teach_step("t", "s", target, wps, None)
    plan = library.plan("t", ropes[0])
    assert plan.failure is not None

    station = _Seen(ropes)
    moves: list[list] = []

    def demonstrate(teach: TeachSession, arm: str, wps: list) -> bool:
        moves.append(wps)
        for p, R, g in wps:
            teach.draft.insert(len(teach.draft.waypoints), ropecpd.Waypoint(arm, p, R, g))
        station.made += 1
        return True

    monkeypatch.setattr(failures, "_demonstrate_or_undo", demonstrate)
    monkeypatch.setattr(failures, "_crosses", lambda state: crosses)
    aim = failures.Aim("right", 25, target[25].copy())  # node 25 lies 20 cm from there
    names = failures.teach_recovery(station, library, "t", plan.failure, target, "recover", redo=aim)  # type: ignore[arg-type]
    assert len(moves) == made and len(names) == len(kept)
    for name, k in zip(names, kept, strict=True):
        np.testing.assert_allclose(library.recovery("t", name).state, ropes[k])
    # the first move is the failed one made again: node 25 laid where it was to lie, lifted REDO_LIFT
    np.testing.assert_allclose(moves[0][1][0][:2], ropes[0][25, :2])
    np.testing.assert_allclose(moves[0][4][0][:2], aim.place[:2])
    assert moves[0][2][0][2] - moves[0][1][0][2] == pytest.approx(failures.REDO_LIFT)


def test_a_trial_stopped_at_the_cap_on_recovery_moves_is_counted_as_not_recovered() -> None:
    from app.repeat import StepRecord, TrialResult

    def trial(capped: bool) -> TrialResult:
        last = StepRecord("recover-knock", "recovery", 0.95, {}, "capped" if capped else "done")
        steps = [
            StepRecord("fold-left", "step", 0.99, {"fold-left": 0.99}, "done"),
            StepRecord("recover-knock", "recovery", 0.97, {"fold-left": 0.1, "fold-right": 0.7}, "done"),
            last,
        ]
        r = TrialResult(0, 0, success=not capped, reason="", steps=steps)
        inj = failures.Injector(failures.Injection("knock", 1), fired=True)
        r.injected = failures.assess(inj, r, {"fold-left", "fold-right"}, {"recover-knock"}, True)
        return r

    c = failures.count([trial(True), trial(False)])
    assert c["capped"] == 1 and c["repeats_after_recovery"] == 2 and c["recovered_automatically"] == 1


def test_a_failure_the_planner_refuses_for_its_crossings_counts_as_flagged() -> None:
    """A knot rope whose most similar step is 95 % alike but crosses otherwise is flagged (the
    planner asked for a recovery), as one below 80 % is; one the planner acted on is not."""
    from app.repeat import StepRecord, TrialResult

    def first(status: str, eta: float) -> dict:
        steps = [
            StepRecord("bend", "step", 0.99, {"bend": 0.99, "tuck": 0.1}, "done"),
            StepRecord("tuck", "step", eta, {"bend": 0.2, "tuck": eta}, status),
        ]
        r = TrialResult(0, 0, success=False, reason="", steps=steps)
        inj = failures.Injector(failures.Injection("knock", 1), fired=True)
        return failures.assess(inj, r, {"bend", "tuck"}, set(), False)

    crossed, low, acted = first("needs_recovery", 0.95), first("needs_recovery", 0.6), first("done", 0.95)
    assert crossed["flagged"] and crossed["flagged_by"] == "crossings" and crossed["detected"]
    assert low["flagged"] and low["flagged_by"] == "similarity"
    assert not acted["flagged"] and acted["flagged_by"] is None and acted["missed"]


def test_a_slipped_step_run_again_at_once_counts_as_retried_not_missed() -> None:
    """A slip the planner answers by running the slipped step again is retried (detected, not
    flagged, not missed); one it answers with the next step is missed."""
    from app.repeat import StepRecord, TrialResult

    def after_slip(then: str, success: bool = True, checks: int = 1, reached: bool = True) -> dict:
        steps = [
            StepRecord("fold-left", "step", 0.99, {"fold-left": 0.99, "fold-right": 0.5}, "done"),
            StepRecord(then, "step", 0.9, {"fold-left": 0.9, "fold-right": 0.85}, "done"),
        ]
        r = TrialResult(0, 0, success=success, reason="", steps=steps, goal_checks=checks)
        r.tracked = {"goal_reached": reached}
        inj = failures.Injector(failures.Injection("slip", 0), fired=True, struck=0)
        return failures.assess(inj, r, {"fold-left", "fold-right"}, set(), False)

    again, on = after_slip("fold-left"), after_slip("fold-right")
    assert again["retried"] and again["detected"] and not again["flagged"] and not again["missed"]
    assert not on["retried"] and on["missed"] and not on["detected"] and on["absorbed"]
    # the goal check after the last step found the rope off the goal: caught there, not missed
    late = after_slip("fold-right", success=False, reached=False)
    assert late["caught_at_goal"] and late["detected"] and not late["missed"] and not late["flagged"]
    through = after_slip("fold-right", success=False)  # let through: missed, and the task failed
    assert through["missed"] and not through["absorbed"] and not through["caught_at_goal"]
    c = failures.count([TrialResult(0, 0, True, "", injected=x) for x in (again, on, late, through)])
    assert c["retried"] == 1 and c["missed"] == 2 and c["flagged"] == 0
    assert c["caught_at_goal"] == 1 and c["absorbed"] == 1 and c["detected"] == 2
    assert c["by_kind"]["slip"]["retried"] == 1 and c["by_kind"]["slip"]["absorbed"] == 1


def test_runs_started_in_the_same_second_get_folders_of_their_own(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Two repeat runs started together (two shells, two benches) never write their trials into
    one folder: the second run's folder takes a suffix."""
    monkeypatch.setenv("ROPECPD_RECORDINGS", str(tmp_path))
    monkeypatch.setattr(repeat.time, "strftime", lambda fmt: "20261224-000000")
    a, b, c = (repeat._run_folder("knot", None) for _ in range(3))
    assert a.name == "repeat-knot-20261224-000000" and b.name == a.name + "-2" and c.name == a.name + "-3"
    assert all(p.is_dir() for p in (a, b, c))


def test_a_knock_the_loop_found_the_rope_disturbed_by_counts_as_flagged() -> None:
    """A knock whose decision found the rope moved since the step before left it (``disturbed``)
    is flagged by that even where a step still reached 80 %; without it, the same decision is
    not flagged."""
    from app.repeat import StepRecord, TrialResult

    def first(disturbed: str) -> dict:
        steps = [
            StepRecord("bend", "step", 0.99, {"bend": 0.99, "arc": 0.3}, "done"),
            StepRecord("bend", "step", 0.85, {"bend": 0.85, "arc": 0.82}, "done", disturbed=disturbed),
        ]
        r = TrialResult(0, 0, success=True, reason="", steps=steps)
        inj = failures.Injector(failures.Injection("knock", 1), fired=True)
        return failures.assess(inj, r, {"bend", "arc"}, set(), False)

    moved, still = first("the rope moved 10.2 cm (around node 18) since bend left it"), first("")
    assert moved["flagged"] and moved["flagged_by"] == "disturbed" and moved["detected"]
    assert not still["flagged"] and still["flagged_by"] is None
    c = failures.count([TrialResult(0, 0, True, "", injected=x) for x in (moved, still)])
    assert c["flagged"] == 1 and c["flagged_by"]["disturbed"] == 1


def test_a_repeat_recovered_by_running_the_step_again_counts_as_recovered_with_no_help() -> None:
    """After a slip's recovery was taught, a slip answered by running the step again and a knot
    done counts as recovered with no help (``recovered_unaided``), though not by its taught
    recovery (``recovered_automatically``); a repeat that failed counts as neither."""
    from app.repeat import StepRecord, TrialResult

    def repeat_of_slip(success: bool) -> dict:
        steps = [
            StepRecord(
                "fold-left", "step", 0.99, {"fold-left": 0.99, "fold-right": 0.5}, "done", astray="off"
            ),
            StepRecord("fold-left", "step", 0.9, {"fold-left": 0.9, "fold-right": 0.6}, "done"),
        ]
        r = TrialResult(0, 0, success=success, reason="", steps=steps)
        inj = failures.Injector(failures.Injection("slip", 0), fired=True, struck=0)
        return failures.assess(inj, r, {"fold-left", "fold-right"}, {"recover-slip"}, True)

    done, failed = repeat_of_slip(True), repeat_of_slip(False)
    assert done["flagged"] and done["recovered_unaided"] and not done["recovered_automatically"]
    assert not failed["recovered_unaided"]
    c = failures.count([TrialResult(0, 0, s, "", injected=x) for s, x in ((True, done), (False, failed))])
    assert c["recovered_unaided"] == 1 and c["unaided_rate"] == 0.5 and c["recovered_rate"] == 0.0
