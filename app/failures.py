"""Failures injected into repeats, the planner's answer to them, and scripted recoveries.

Three kinds of failure (the third, miss, only in a task that ties a knot), each made the same
way every time it happens (the same part of the rope, the same moment), on whatever trial rope
the trial started from:

* **slip**: while the step with the longest carry runs (the farthest its taught gripper takes
  the rope from where it closed, of the steps a later step follows, so that a decision sees what
  the slip left: ``slip_step``), the rope slips out of the gripper once the gripper has carried
  it ``SLIP_DISTANCE`` across the table, or half the way from where it closes to where the step
  lays the rope down where that is shorter (the gripper opens; the arm carries on without the
  rope), leaving the move half made;
* **miss** (tasks that tie a knot, ``TaskSpec.knot``: "the end misses the loop"): the last step
  that lays the rope across itself (``miss_step``: the knot's ``over-tail``, which lays the loop's
  far side over the tail) lays the rope down ``MISS_DISTANCE`` to the side of where it was
  planned to, on the side away from the rest of the rope (the gripper's path is bent there
  gradually from where it closes; ``miss``), so the strand lies beside the one it was to cover
  and the end is not held in the loop;
* **knock**: just before the second step is planned, something knocks the middle of the rope
  sideways: the ``KNOCK_NODES`` nodes around the rope's node ``KNOCK_CENTRE`` are swept
  ``KNOCK_DISTANCE`` across the table, perpendicular to the rope, in ``KNOCK_TIME``.

The planner must flag each instead of acting: best similarity to every taught step below 80 %,
or a most similar step whose crossings are ordered otherwise than the rope's (the planner asks for
a recovery then too), or, for a failure that strikes while a step runs, the loop finding that
step astray (``app.loop.astray``: the rope not where the step's warp was to leave it, or
``app.loop.misplaced``: no rope where a gripper let go of it; the next decision then runs that
step again or a recovery, or asks for one), or, for
one that strikes between decisions, the loop finding the rope disturbed (``app.loop.disturbed``:
moved since the last step left it, with no arm holding it; the decision then chooses only among
the steps already run and the recoveries, or asks for one); ``flagged_by`` says which.
The first time a kind is flagged, a scripted operator teaches a recovery through the console's
teaching path: up to ``RECOVERY_MOVES`` grasp-and-place moves towards the state the failed step
should have reached (slip, miss) or the start of the step about to run (knock); each grasps the node
farthest from where that state, placed rigidly on the rope, has it, and lays it there, until the
rope is ``RECOVERED`` similar to that state (acting again as soon as the planner would, at 80 %,
leaves the fold-right of a slipped rope 0.35-0.41 from the goal; the finer moves matter). For a
failure that struck while a move ran (slip, miss), the first move makes that move again
(``redo``), lifting the rope ``REDO_LIFT``; where the state it restores lies across itself (a
knot's) and that move brought the rope to the planner's threshold, the operator stops there: the
finer moves grasp one strand of a knot after another and undo the crossing the redo made. Each
move is taught as a recovery scenario of its own (``TeachSession.start_recovery``: X_s is the
failure's tracked state for the first move, the rope as tracked just before it for each later
one) and joins the planner at once; a move that left the rope less like that state than it found
it is not kept. Repeating, the planner re-plans on the tracked rope after every move: the first
move is the scenario most like the failure, and after move k it picks move k + 1 or a taught
step, whichever fits the rope better (``app.teaching.Repeater``), so each move is warped from the
rope in front of it rather than from the failure the demonstration began at (at most
``app.teaching.MAX_RECOVERY_MOVES`` recovery moves a trial). Later failures of the same kind
must be recognised (a recovery move is the most similar scenario) and recovered with no help; no
second recovery is ever taught for a kind.

``repeat_with_failures`` (``ropecpd repeat --inject-failures``) runs trials with one failure each,
alternating kinds, and reports failures injected, flagged, detected, recovered automatically and
missed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

import ropecpd
from app import tasks
from app.cell import KinematicCell
from app.loop import clear_view, settle
from app.repeat import Trial, TrialHooks, TrialRecorder, TrialResult, missed_goal, repeat
from app.sim import SimCell
from app.teaching import Observation, RepeatPlan, Station, TeachSession, tool_down
from ropecpd import topology
from ropecpd.similarity import rope_length
from server.library import Library, step_record

KINDS = ("slip", "knock")
KNOT_KINDS = ("slip", "knock", "miss")
"""The kinds injected into a task that ties a knot, in turn."""
DURING_STEP = ("slip", "miss")
"""The kinds that strike while a step runs (``slip_step``), seen at the decision after it; a
knock strikes before a step is planned, seen at that decision."""
MISS_DISTANCE = 0.08
"""How far to the side of its planned place a missed step lays the rope down, metres (five rope
diameters: beside where the end was to lie, not on it)."""
SLIP_DISTANCE = 0.25
"""The rope slips once the gripper has carried it this far across the table, metres (checked at
every tracked frame, ``app.loop.FRAME_EVERY_MOVING`` apart)."""
KNOCK_CENTRE = 30
"""Node of the simulated rope (its own numbering) at the middle of the knocked part."""
KNOCK_NODES = 15
"""Nodes swept by a knock."""
KNOCK_DISTANCE = 0.22
"""How far a knock sweeps the middle of that part across the table, metres."""
KNOCK_TIME = 0.4
"""How long a knock lasts, seconds."""
RECOVERY_LIFT = 0.05
"""The scripted recovery lifts the rope this far while carrying it, metres."""
REDO_LIFT = 0.10
"""The failed move made again (``recovery_move``'s ``redo``) lifts the rope this far while
carrying it, metres (``RECOVERY_LIFT`` for the other moves): a missed ``over-tail`` is made again
by laying a strand over another from farther away than the taught move starts, and the rope
hanging from the gripper must clear that strand rather than sweep it along the table. Followed
against the simulator's rope (75703 and 75704, the miss's recovery repeated): at 5 cm neither
repeat laid the strand over the tail, at 10 cm both did. With the rule that a redo is the whole
recovery of a knot (``teach_recovery``), knot 77700-77711 with failures tied 9/12 against 7/12 at
5 cm without it (misses 2/3 against 0/3), 77500-77511 7/12 either way."""
RECOVERY_MOVES = 4
"""Most grasp-and-place moves in a scripted recovery."""
RECOVERED = 0.97
"""The scripted operator stops once the rope is this similar to the state it restores (a
recovery repeated on another rope lands less precisely than its demonstration, and the step
after it starts from there)."""


@dataclass(frozen=True)
class Aim:
    """A move as it was planned: the arm, the node of the tracked rope its gripper closed on (the
    tracker's numbering), and where it was to lay the rope down (the point where it opens)."""

    arm: str
    node: int
    place: np.ndarray


def aim_of(rp: RepeatPlan) -> Aim | None:
    """The planned move of the arm that carries the rope farthest in ``rp`` (``carried``), from the
    decision's warped trajectories (as planned, before anything bent them) and the rope it was
    planned on; None when no gripper holds the rope."""
    trs = rp.plan.trajectories
    reach = {arm: carried(tr.waypoints) for arm, tr in trs.items()}
    arms = [arm for arm, r in reach.items() if r is not None]
    if not arms:
        return None
    arm = max(arms, key=lambda a: reach[a] or 0.0)
    wps = trs[arm].waypoints
    held = _held(wps)
    assert held is not None
    nodes = rp.observation.nodes
    node = int(np.argmin(np.linalg.norm(nodes[:, :2] - wps[held[0]].position[:2], axis=1)))
    return Aim(arm, node, wps[min(held[1] + 1, len(wps) - 1)].position.copy())


@dataclass(frozen=True)
class Injection:
    """One failure: its kind and the taught step it strikes (0: the first step; a slip or a
    miss strikes while that step runs, a knock just before it is planned); None: ``slip_step``
    for a slip, ``miss_step`` for a miss."""

    kind: str
    decision: int | None = None


def _held(wps: Sequence[ropecpd.Waypoint]) -> tuple[int, int] | None:
    """The first and the last of the waypoints at which the gripper is closed (None: it never
    closes)."""
    closed = [k for k, w in enumerate(wps) if w.gripper == "closed"]
    return (closed[0], closed[-1]) if closed else None


def carried(wps: Sequence[ropecpd.Waypoint]) -> float | None:
    """How far (in plan) one arm's waypoints carry the rope from where the gripper closes, at
    most, metres (None: the gripper never closes)."""
    held = _held(wps)
    if held is None:
        return None
    at = wps[held[0]].position[:2]
    return max(float(np.linalg.norm(w.position[:2] - at)) for w in wps[held[0] : held[1] + 1])


def slip_step(steps: list[ropecpd.Scenario]) -> int:
    """The step a slip strikes: of the steps a later step follows, the one whose taught grippers
    carry the rope farthest (in plan) from where they close; the first of equals. A short carry
    slipping half way leaves the rope much as the step found it, and the step is simply run
    again (a knot's first step carries it 7 cm, its fifth 21 cm)."""
    carries = [
        max((carried(tr.waypoints) or 0.0 for tr in s.trajectories.values()), default=0.0) for s in steps[:-1]
    ]
    return int(np.argmax(carries or [0.0]))


def miss_step(steps: list[ropecpd.Scenario]) -> int:
    """The step a miss strikes: the last of the steps a later step follows whose taught move lays
    the rope across itself (the next step's start, as tracked when it was taught, crosses itself
    in plan more often than the step's own start); ``slip_step`` where none does. On the knot,
    ``over-tail`` (one crossing before, three after): the loop's far side laid over the tail, and
    missed, the tail lies beside the loop instead of through it. A miss in the longest carry
    (``tail-round``, as a slip) only laid the end further along its own line, and the knot tied
    all the same after 9 of the 11 misses so on 70100-70111, 70300-70311 and 73100-73111."""
    more = [
        k
        for k in range(len(steps) - 1)
        if len(topology.crossings(steps[k + 1].state)) > len(topology.crossings(steps[k].state))
    ]
    return more[-1] if more else slip_step(steps)


def knock(
    cell: SimCell,
    centre: int = KNOCK_CENTRE,
    nodes: int = KNOCK_NODES,
    distance: float = KNOCK_DISTANCE,
    seconds: float = KNOCK_TIME,
) -> None:
    """Sweep ``nodes`` nodes around ``centre`` sideways by about ``distance`` metres: each capsule's
    velocity is held, for ``seconds``, at a bell-shaped share of distance / seconds along the
    rope's left normal there (``SimCell.sweep_rope``). Simulated cells only (a real cell is
    knocked by the world)."""
    g = cell.ground_truth()
    tangent = g[min(centre + 2, len(g) - 1)] - g[max(centre - 2, 0)]
    normal = np.array([-tangent[1], tangent[0], 0.0])
    normal /= max(float(np.linalg.norm(normal)), 1e-9)
    half = nodes // 2
    idx = np.arange(max(centre - half, 0), min(centre + half + 1, len(g)))
    weight = np.cos(0.5 * np.pi * (idx - centre) / (half + 1)) ** 2
    cell.sweep_rope(idx, (distance / seconds) * weight[:, None] * normal, seconds)
    cell.step(0.5)


def miss(rp: RepeatPlan, rope: np.ndarray, distance: float = MISS_DISTANCE) -> bool:
    """Bend the plan's held path so that it lays the rope down ``distance`` metres to the side of
    where it was planned to: sideways to the carry's last leg (the last ``distance`` of the held
    path before the gripper opens, the way the rope trailing the gripper lies there; sideways to
    the whole carry, a carry bent round a via point would be missed along that leg), away from
    the rest of the rope ``rope`` (N, 3) there, growing from nothing where the gripper closes to
    all of it where it opens, and kept for the rise after. False (nothing changed)
    when no arm carries the rope in this plan."""
    done = False
    for arm, wps in rp.trajectories.items():
        held = _held(wps)
        if held is None:
            continue
        c0, c1 = held[0], min(held[1] + 1, len(wps) - 1)  # c1: the sample where the gripper opens
        start, end = wps[c0].position[:2], wps[c1].position[:2]
        if float(np.linalg.norm(end - start)) < 1e-6:
            continue
        # the carry's last leg: from the last held sample at least ``distance`` short of where it
        # opens (the rope trails the gripper along it, so that is the way the end will lie)
        back = [k for k in range(c0, c1) if np.linalg.norm(wps[k].position[:2] - end) >= distance]
        leg = end - wps[back[-1] if back else c0].position[:2]
        side = np.array([-leg[1], leg[0]]) / max(float(np.linalg.norm(leg)), 1e-9)
        rest = rope[:, :2].mean(axis=0) - end
        if float(side @ rest) > 0.0:
            side = -side  # away from the rest of the rope
        s = np.array([float(np.linalg.norm(w.position[:2] - start)) for w in wps[c0 : c1 + 1]])
        ramp = np.clip(np.maximum.accumulate(s) / max(float(s.max()), 1e-9), 0.0, 1.0)
        for k in range(c0, len(wps)):
            w = wps[k]
            f = ramp[k - c0] if k <= c1 else 1.0
            at = w.position + np.r_[f * distance * side, 0.0]
            wps[k] = ropecpd.Waypoint(arm, at, w.rotation, w.gripper)
        done = True
    return done


@dataclass
class Injector:
    """Makes one failure happen in one trial and records what the planner made of it."""

    injection: Injection
    fired: bool = False
    decision: int = -1
    struck: int | None = None  # the decision it struck at (None: the injection's step, as a decision)
    grasped_at: np.ndarray | None = None
    carry: float = SLIP_DISTANCE  # how far the gripper carries the rope before it slips, metres
    aim: Aim | None = None  # the struck move as planned (a slip, a miss)
    outcome: dict[str, Any] = field(default_factory=dict)

    def before_plan(self, trial: Trial, k: int) -> None:
        self.decision = k
        inj = self.injection
        if inj.decision is None:
            steps = trial.task.steps
            step = {"slip": slip_step, "miss": miss_step}[inj.kind](steps) if inj.kind in DURING_STEP else 1
            inj = self.injection = Injection(inj.kind, step)
        if inj.kind == "knock" and not self.fired and k == inj.decision:
            knock(trial.cell)
            settle(trial.station)
            self.fired, self.struck = True, k

    def on_plan(self, trial: Trial, rp: RepeatPlan) -> None:
        """The decision a slip or a miss strikes at: the first that runs its step (a step run
        again, or a recovery before it, puts it later than the step's place in the task). A
        slip slips half way along the carry, if that is shorter than ``SLIP_DISTANCE`` (a knot's
        moves carry the rope 7-21 cm); a miss bends the planned path (``miss``)."""
        inj = self.injection
        if inj.kind not in DURING_STEP or self.struck is not None or rp.plan.kind != "step":
            return
        steps = trial.task.steps
        if inj.decision is None or inj.decision >= len(steps) or rp.plan.step != steps[inj.decision].name:
            return
        self.struck = self.decision
        self.aim = aim_of(rp)
        if inj.kind == "miss":
            self.fired = miss(rp, trial.cell.ground_truth())
            return
        for wps in rp.trajectories.values():
            reach = carried(wps)
            if reach is not None:
                self.carry = min(SLIP_DISTANCE, 0.5 * reach)

    def on_frame(self, trial: Trial, obs: Observation) -> None:
        if self.injection.kind != "slip" or self.fired or self.decision != self.struck:
            return
        cell = trial.cell
        held = [arm for arm in cell.arms if cell.holding(arm)]
        if not held:
            return
        at = cell.pose(held[0]).position[:2]
        if self.grasped_at is None:
            self.grasped_at = at.copy()
        elif np.linalg.norm(at - self.grasped_at) >= self.carry:
            for arm in held:
                cell.open_gripper(arm)
            self.fired = True


def placed_on(target: np.ndarray, failure: np.ndarray, rounds: int = 4) -> np.ndarray:
    """``target`` (N, 3) moved rigidly on the table (yaw, shift) onto the part of ``failure``
    (N, 3) that the failure left as it was, in the failure's node order: an ordered fit of all
    nodes, then refits on the half that fits best (trimmed Procrustes), for either node order."""
    best, best_err = target, np.inf
    for T in (target, target[::-1]):
        keep = np.ones(len(T), dtype=bool)
        for _ in range(rounds):
            A, B = T[keep, :2], failure[keep, :2]
            ca, cb = A.mean(axis=0), B.mean(axis=0)
            h = ((A - ca)[:, 0] * (B - cb)[:, 1] - (A - ca)[:, 1] * (B - cb)[:, 0]).sum()
            c = ((A - ca) * (B - cb)).sum()
            a = np.arctan2(h, c)
            R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
            moved = T.copy()
            moved[:, :2] = (T[:, :2] - ca) @ R.T + cb
            err = np.linalg.norm((moved - failure)[:, :2], axis=1)
            keep = err <= np.median(err)
        score = float(np.median(err))
        if score < best_err:
            best, best_err = moved, score
    return best


def recovery_move(
    failure: np.ndarray, target: np.ndarray, arm: str | None = None, redo: Aim | None = None
) -> tuple[str, list[tuple[np.ndarray, np.ndarray, str]]]:
    """One grasp-and-place of the scripted operator from the tracked ``failure`` state towards
    ``target`` (both (N, 3) metres): the node farthest from where ``target``, placed rigidly on
    the failure, has it is carried there; with ``redo``, the failed move made again: its node
    carried to where that move was to lay it. Returns the arm (``arm``, or the one on that side
    of the table) and its waypoints."""
    if redo is not None:
        k = min(max(redo.node, 2), len(failure) - 3)
        grasp, place = failure[k, :2], np.asarray(redo.place, dtype=float)[:2]
    else:
        placed = placed_on(target, failure)
        err = np.linalg.norm((failure - placed)[:, :2], axis=1)
        err[:2] = err[-2:] = -1.0  # grasp a little way in from an end
        k = int(np.argmax(err))
        grasp, place = failure[k, :2], placed[k, :2]
    if arm is None:
        arm = "left" if (grasp[1] + place[1]) > 0 else "right"
    g = failure[k] + [0.0, 0.0, tasks.GRASP_DZ]
    R = tool_down(arm)
    up = np.array([0.0, 0.0, tasks.APPROACH])
    lift = np.array([0.0, 0.0, RECOVERY_LIFT if redo is None else REDO_LIFT])
    dest = np.array([place[0], place[1], g[2]])
    wps = [
        (g + up, R, "open"),
        (g, R, "closed"),
        (g + lift, R, "closed"),
        (dest + lift, R, "closed"),
        (dest + [0, 0, 0.004], R, "open"),
        (dest + up, R, "open"),
    ]
    return arm, wps


def teach_recovery(
    station: Station,
    library: Library,
    task: str,
    failure_id: str,
    target: np.ndarray,
    name: str,
    moves: int = RECOVERY_MOVES,
    redo: Aim | None = None,
) -> list[str]:
    """The scripted operator's recovery for a failure, taught one move at a time: up to ``moves``
    grasp-and-place moves towards ``target`` (``recovery_move``, chosen on the move's own X_s: the
    failure's tracked state for the first, the rope as the camera sees it after the previous one
    for each later one), until the rope is ``RECOVERED`` similar to ``target``. Each move is saved
    as a recovery scenario of its own (``name``, then ``name-2``, ...). A move after which the rope is less
    similar to ``target`` than before is taken back from its draft and not saved (the rope stays
    where it left it; the next move starts from there); when the first move does not help, the
    operator stops. redo: the move that failed (a slip, a miss), made again first, as an operator
    would: the node it held, where the rope lies now, laid where that move was to lay it (moved
    only when it lies over a node spacing from there), lifting the rope ``REDO_LIFT``; when it
    brings the rope to ``ropecpd.planner.THRESHOLD`` like a ``target`` that lies across itself,
    it is the whole recovery. Returns the names of the moves saved, in the order they were
    taught."""
    cell = station.cell
    kin = cell.kinematics if isinstance(cell, KinematicCell) else None
    saved: list[str] = []
    before = ropecpd.similarity(target, station.state())
    for _ in range(moves):
        if before >= RECOVERED:
            break
        teach = TeachSession(station, library)
        draft = teach.start_recovery(task, failure_id, name=f"{name}-{len(saved) + 1}" if saved else name)
        again = redo if not saved and redo is not None and _off_place(draft.state, redo) else None
        first = again.arm if again is not None else recovery_move(draft.state, target)[0]
        for arm in (first, "right" if first == "left" else "left"):
            arm, wps = recovery_move(draft.state, target, arm, again)
            if kin is not None and not all(kin(arm).ik(p, R).success for p, R, _ in wps):
                continue  # that arm cannot reach this move
            if _demonstrate_or_undo(teach, arm, wps):
                break
        after = ropecpd.similarity(target, station.state()) if draft.waypoints else before
        if after <= before:  # no arm could make it, or it did not help: not part of the recovery
            teach.cancel()
            if not saved:
                break
        else:
            try:
                saved.append(teach.save().name)
            except ValueError:  # it did not raise the rope's likeness to a taught step enough
                teach.cancel()
                break
            if again is not None and after >= ropecpd.planner.THRESHOLD and _crosses(target):
                break  # the failed move, made again, laid the strand over the other: go on from there
        before = after
    return saved


def _crosses(state: np.ndarray) -> bool:
    """Whether the rope ``state`` (N, 3) lies across itself (``ropecpd.planner.sure_crossings``)."""
    return bool(ropecpd.planner.sure_crossings(state, ropecpd.planner.CROSSING_HEIGHT))


def _off_place(state: np.ndarray, aim: Aim) -> bool:
    """Whether the node ``aim`` held lies over a node spacing (in plan) from where its move was to
    lay it."""
    X = np.asarray(state, dtype=float)
    k = min(max(aim.node, 0), len(X) - 1)
    return float(np.linalg.norm(X[k, :2] - np.asarray(aim.place)[:2])) > rope_length(X) / (len(X) - 1)


def _demonstrate_or_undo(teach: TeachSession, arm: str, wps: list) -> bool:
    """Demonstrate one move; if the arm cannot follow it, take its waypoints back (False)."""
    draft = teach.draft
    assert draft is not None
    before = len(draft.waypoints)
    try:
        tasks.demonstrate(teach, arm, wps)
    except RuntimeError:
        for i in reversed(range(before, len(draft.waypoints))):
            teach.delete_waypoint(i)
        clear_view(teach.station)
        return False
    return True


@dataclass
class Recoveries:
    """The recoveries taught so far in a run, by failure kind, and the failure each answers."""

    taught: dict[str, str] = field(default_factory=dict)  # kind -> recovery name


def make_on_failure(
    injector: Injector, recoveries: Recoveries
) -> Callable[[Trial, RepeatPlan, TrialRecorder], bool]:
    """The trial's answer to a needed recovery: the first time a kind is flagged, teach one."""

    def on_failure(trial: Trial, rp: RepeatPlan, rec: TrialRecorder) -> bool:
        inj = injector.injection
        if not injector.fired or inj.kind in recoveries.taught:
            return False  # not ours, or a kind that has had its one recovery already
        plan = rp.plan
        if plan.failure is None:
            return False
        steps = trial.task.steps
        # the state the rope should be in: after the slipped step, or before the knocked one
        k = inj.decision + 1 if inj.kind in DURING_STEP else inj.decision
        target = steps[k].state if k < len(steps) else trial.task.goal
        name = f"recover-{inj.kind}"
        taught = teach_recovery(
            trial.station, trial.library, trial.spec.name, plan.failure, target, name, redo=injector.aim
        )
        if not taught:  # the operator found no move that helps
            return False
        for name in taught:
            rec.session.event("/events/recovery", _recovery_record(trial, name))
        recoveries.taught[inj.kind] = taught[0]
        injector.outcome["taught"] = taught[0]
        injector.outcome["moves"] = len(taught)
        return True

    return on_failure


def _recovery_record(trial: Trial, name: str) -> Any:
    step = trial.task.find(name)
    assert step is not None
    return step_record(trial.spec.name, step)


def assess(
    injector: Injector,
    result: TrialResult,
    step_names: set[str],
    recovery_names: set[str],
    had_recovery: bool,
) -> dict[str, Any]:
    """What became of the injected failure in a finished trial."""
    inj = injector.injection
    at = injector.struck if injector.struck is not None else inj.decision
    out: dict[str, Any] = {"kind": inj.kind, "step": inj.decision, "decision": at, "fired": injector.fired}
    later = inj.kind in DURING_STEP  # seen at the decision after the one it struck
    if not injector.fired or at is None or at + later >= len(result.steps):
        out.update(flagged=None, detected=None, missed=None, recovered_automatically=None)
        return out
    after = at + later
    first = result.steps[after]
    best_step = max((v for k, v in first.similarities.items() if k in step_names), default=0.0)
    # flagged: below 80 % against every taught step, or the planner asked for a recovery all the
    # same (the most similar step crosses otherwise than the rope: ``Planner``'s crossing rule)
    asked = first.status in ("needs_recovery", "recovered") and first.kind == "step"
    low = best_step < 0.8
    struck = result.steps[at]
    # astray: the step the failure struck left the rope off course (``app.loop.astray``), and the
    # loop said so: the decision after it ran that step again or a recovery, or asked for one
    strayed = later and bool(struck.astray)
    # disturbed: the rope had moved since the decision before left it, with no arm holding it
    # (``app.loop.disturbed``), and the decision chose only among the steps already run and the
    # recoveries, or asked for a recovery
    moved = bool(first.disturbed)
    flagged = low or asked or strayed or moved
    out["flagged_by"] = (
        "similarity"
        if low
        else ("astray" if strayed else ("disturbed" if moved else ("crossings" if asked else None)))
    )
    chose_recovery = first.step in recovery_names and first.kind == "recovery"
    # retried: a slipped or missed step chosen again at once (the planner saw it undone, and ran
    # it again rather than asking); flagged too when the loop found the step astray
    retried = later and not (low or asked) and first.kind == "step" and first.step == struck.step
    # caught at the goal: the run went on to its last step, but the camera found the rope not at
    # the goal there (``app.loop.goal_check``), so the run did not end as if it had worked
    caught = missed_goal(result) and not (flagged or chose_recovery or retried)
    out["best_step_similarity"] = best_step
    out["chosen"] = first.step
    out["flagged"] = flagged
    out["retried"] = bool(retried)
    out["caught_at_goal"] = caught
    out["detected"] = flagged or chose_recovery or retried or caught
    out["missed"] = not (flagged or chose_recovery or retried or caught)
    # absorbed: missed, but the task succeeded all the same (the failure did no harm the judge
    # sees: a knot still tied); missed and failed is what the planner let through
    out["absorbed"] = bool(out["missed"] and result.success)
    out["had_recovery"] = had_recovery
    out["taught"] = injector.outcome.get("taught")
    out["recovered_automatically"] = bool(had_recovery and chose_recovery and result.success)
    # recovered with no help, whichever way: after its kind's one recovery was taught, the failure
    # was detected and the task done with nothing taught (its recovery run, or the step again)
    out["recovered_unaided"] = bool(had_recovery and out["detected"] and result.success and not out["taught"])
    out["capped"] = any(s.status == "capped" for s in result.steps)
    return out


class Injections:
    """The failure campaign of a run (``app.repeat.Campaign``): trial i suffers one failure,
    the kinds in turn (slip, knock; and miss where the task ties a knot); the first of each kind
    that is flagged is answered by a scripted
    recovery; the run's report counts what the planner made of them (``count``)."""

    def __init__(self, task: str) -> None:
        self.desc = f"repeat {task} with failures"
        self.kinds = KNOT_KINDS if tasks.spec(task).knot is not None else KINDS
        self.recoveries = Recoveries()
        self.injectors: dict[int, Injector] = {}
        self.had: dict[int, bool] = {}

    def hooks(self, index: int) -> TrialHooks:
        kinds = self.kinds
        kind = kinds[index % len(kinds)]
        injector = self.injectors[index] = Injector(Injection(kind, None if kind in DURING_STEP else 1))
        self.had[index] = kind in self.recoveries.taught
        return TrialHooks(
            injector.on_frame,
            injector.before_plan,
            make_on_failure(injector, self.recoveries),
            injector.on_plan,
        )

    def after(self, trial: Trial, index: int, result: TrialResult) -> None:
        names = {s.name for s in trial.task.steps}
        rnames = {s.name for s in trial.task.recoveries}
        result.injected = assess(self.injectors[index], result, names, rnames, self.had[index])

    def report(self, results: list[TrialResult]) -> dict[str, Any]:
        return {"injected": count(results)}


def repeat_with_failures(task: str, trials: int, seed: int = 0, **options: Any) -> dict[str, Any]:
    """Trials of ``task`` with one injected failure each (``Injections``), through
    ``app.repeat.repeat``; the summary holds ``injected``: the failure counts."""
    return repeat(task, trials, seed, campaign=Injections(task), **options)


def count(results: list[TrialResult]) -> dict[str, Any]:
    """Failure counts over trials: injected, flagged (below 80 % against every taught step,
    refused for its crossings, or the struck step found astray by the loop: ``assess``; how
    many by each in ``flagged_by``),
    retried (a slipped or missed step run again at once), caught at the goal (neither, but the
    goal check after the last step found the rope not at the goal), detected (flagged, answered
    by its recovery, retried or caught at the goal), missed, absorbed (missed, but the trial
    succeeded all the same), recoveries taught, repeats after a recovery was taught and how many
    of those were recovered by it (``recovered_automatically``: the taught recovery chosen, the
    task done) and with no help at all (``recovered_unaided``: detected, the task done with
    nothing taught, by the recovery or by the step run again), and trials stopped at the cap on
    recovery moves (``capped``)."""
    inj = [r.injected for r in results if r.injected and r.injected.get("flagged") is not None]
    repeats = [x for x in inj if x["had_recovery"]]
    out: dict[str, Any] = {
        "injected": len(inj),
        "flagged": sum(x["flagged"] for x in inj),
        "detected": sum(x["detected"] for x in inj),
        "missed": sum(x["missed"] for x in inj),
        "retried": sum(x.get("retried", False) for x in inj),
        "caught_at_goal": sum(x.get("caught_at_goal", False) for x in inj),
        "absorbed": sum(x.get("absorbed", False) for x in inj),
        "recoveries_taught": sum(1 for x in inj if x.get("taught")),
        "repeats_after_recovery": len(repeats),
        "recovered_automatically": sum(x["recovered_automatically"] for x in repeats),
        "recovered_unaided": sum(x.get("recovered_unaided", False) for x in repeats),
        "capped": sum(x["capped"] for x in inj),
    }
    out["flagged_by"] = {
        why: sum(x.get("flagged_by") == why for x in inj)
        for why in ("similarity", "crossings", "astray", "disturbed")
    }
    out["flagged_rate"] = out["flagged"] / len(inj) if inj else 0.0
    out["recovered_rate"] = out["recovered_automatically"] / len(repeats) if repeats else 0.0
    out["unaided_rate"] = out["recovered_unaided"] / len(repeats) if repeats else 0.0
    by_kind: dict[str, dict[str, int]] = {}
    for x in inj:
        zero = {
            "injected": 0,
            "flagged": 0,
            "retried": 0,
            "absorbed": 0,
            "repeats": 0,
            "recovered": 0,
            "unaided": 0,
        }
        k = by_kind.setdefault(x["kind"], zero)
        k["injected"] += 1
        k["flagged"] += int(x["flagged"])
        k["retried"] += int(x.get("retried", False))
        k["absorbed"] += int(x.get("absorbed", False))
        k["repeats"] += int(x["had_recovery"])
        k["recovered"] += int(x["recovered_automatically"])
        k["unaided"] += int(x.get("recovered_unaided", False))
    out["by_kind"] = by_kind
    return out
