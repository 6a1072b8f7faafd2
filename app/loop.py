"""The one task loop: plan -> warp -> check -> execute -> track -> clear the view -> next decision.

The console's "Repeat one step" and "Repeat whole task", ``ropecpd repeat`` and the failure
benchmark all run :class:`Repeater`, so what a benchmark measures is what an operator runs::

    repeater = Repeater(station, library, on_frame=draw)   # hooks: see the class
    reports = repeater.run_task("z_shape")                 # one StepReport per decision
    reports[-1].status, reports[-1].step                   # 'done', 'fold-right'

Each decision is made on the rope as the camera sees it (the tracker, never the simulator), with
the arms out of the camera's view: the loop parks them after every step (``clear_view``; an arm
that still holds the rope stays where it is), lets the rope settle and makes sure the estimate
covers the rope the camera sees (``reacquire``). The chosen scenario's trajectories are warped
onto the tracked rope (eqs. 13-14), sampled densely, tilted where an arm cannot hold a pose as
warped (``app.reach.fit_reach``) and raised where a gripper would come too near the table
(``app.reach.fit_table``); the whole motion of both arms is checked against the cell's workspace
limits before anything moves (``Repeater.motion``), then run as one, the cell holding an arm
where it waits for the other (``ropecpd.Sync``), the rope tracked every ``FRAME_EVERY_MOVING``
seconds of the cell's clock meanwhile.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial import cKDTree

from app.cell import (
    TABLE,
    Cell,
    LimitedCell,
    Motion,
    Outcome,
    Pose,
    Refusal,
    RestingCell,
    Sync,
    TableCell,
    Waypoint,
)
from app.reach import by_the_other_arm, fit_reach, fit_table
from app.station import Observation, Station
from ropecpd.checks import positive
from ropecpd.initialize import polyline_distance
from ropecpd.planner import Planner, crossing_conflicts, ends_off, off_course, sure_crossings
from ropecpd.similarity import TemplateSet, rope_length
from ropecpd.task import Trajectory
from server.library import TRACKERS, Failure, Library, LibraryError, Plan, Task

AT_WAYPOINT = 0.01
"""An arm within this distance (metres) of a waypoint is there (its gripper may act)."""
FRAME_EVERY = 0.1
"""While the arms move outside an executed trajectory, the camera frame is tracked this often
(simulated seconds)."""
CLEAR_FRAMES = 6
"""Frames tracked with the arms out of the camera's view after each step (the tracker loses the
parts an arm hides and finds them again once they are seen)."""
FRAME_EVERY_MOVING = 0.1
"""While a step's motion runs, the rope is tracked every this many seconds of the cell's clock
(``Cell.execute``'s ``on_tick``): the tool moves at most 2.5 cm a frame at the cell's peak speed of
0.25 m/s, and a console draws the cloud, the tracked rope and the arms as often as it does with
the arms still. The same in the console and in ``ropecpd repeat``."""
GRID_SPACING = 0.06
"""Spacing of the warped grid drawn over the table (the paper's Fig. 10), metres."""
MAX_RECOVERY_MOVES = 8
"""Most recovery moves one run of a task makes (twice the moves a scripted recovery teaches): the
planner re-plans after every move, so a rope that a move leaves in its own start state, or two
moves that undo each other, would otherwise be recovered forever. Planning one more is refused
before anything moves and reported ``capped``."""

OFF_COURSE_SPACINGS = 2.5
"""A taught step has gone astray when ``OFF_COURSE_NODES`` nodes of where it should have left the
rope lie farther than this many node spacings (the rope's length over its nodes less one, the
longest chain known: ``astray``) from the rope tracked after it (``ropecpd.planner.off_course``).
Chosen from knot runs on seeds used in development (60000-60009, 59000-59011): the third-farthest
node of a step that worked lay at most 1.9 spacings off, of a slip half way through a carry
3.4-5.6."""
OFF_COURSE_NODES = 3
"""Nodes that must be off course together: a stretch of rope two spacings long, not one node the
tracker placed poorly."""
PLACE_SPACINGS = 2.0
"""A move has also gone astray when, once the view has cleared after it, the tracked rope passes
farther than this many node spacings (of the same longest chain as ``OFF_COURSE_SPACINGS``) from
a point where its warped trajectory opens a gripper that held the rope (``released``; the
stretch of rope that gripper held, ``place_off``): a gripper lays the rope where it opens, so the
rope lies there to within the tracker's error and the gripper's width, wherever the rest of it
went. Where the rest of the rope should lie is known only
as well as the warp predicts it (``OFF_COURSE_SPACINGS``); where the gripper let go, far better.
It sees a strand laid beside its place that lies along another strand of where the step should
have left the rope, which ``off_course`` takes for on course. Measured on the knot, every release
of 40 trials with nothing injected (75000-75019, 75200-75219, never used before): at most 3.3 cm
(``tuck``, whose gripper holds the end) and 1.3 cm for ``over-tail``, whose gripper holds the
middle; the one release farther off (4.5 cm) was a ``tuck`` run again in a trial already lost.
In a failure run a ``tuck`` that worked read 4.5 cm (75703: found astray, and the knot tied).
An ``over-tail`` missed by 8 cm (``app.failures.miss``, 75100-75111 and 75300-75311): 3.4-6.0 cm,
5 of 8 beyond the limit, measured to the whole rope. Measured to the stretch the gripper held
(``place_off`` now): the steps that hold the middle, in 20 plain trials that tied (75000-75019),
at most 2.9 cm (``round``), ``over-tail`` 1.3 cm; the misses of 75700-75711 and 77500-77511
4.8-8.0 cm, 75711's among them (3.0 cm to the whole rope, where the tail lies under the place)."""
PLACE_NEAR_SPACINGS = 1.0
"""Rope lying within this many node spacings of where a gripper opened counts as the rope it laid
there, whatever the tracker numbers it (``place_off``'s ``near``). Knot 78017 (never used
before): ``over-tail`` left the rope 0.8 cm from where the gripper opened and the stretch the
tracker numbered as held 8.1 cm away; found astray on that, the step ran twice more and the knot
was lost, where taking the rope lying there for it, the knot tied."""
HELD_NODES = 3
"""``place_off`` measures from a release to the nodes within this many of the one a gripper closed
on (a stretch six spacings long): the tracker keeps its numbering, but it can slide a node or two
along the rope while an arm hides it."""

MAX_RUNS_IN_A_ROW = 3
"""Most times one run of a task runs the same taught step in a row. A step that leaves the rope as
like its own start as before (a grasp that slips every time, a move the arm cannot make as
taught) would otherwise be chosen again until the run's decisions ran out; one retry or two is
what an operator would allow a move that missed. Planning it once more is refused before anything
moves, reported ``capped`` and kept as an execution failure of the task (a recovery can be taught
from it)."""


# --------------------------------------------------------------------------------------------
# What a decision is and what became of it


@dataclass(frozen=True)
class RepeatPlan:
    """A planner decision ready to run, computed before anything moves.

    plan: the library's decision (step, kind, similarities, needs_recovery, failure id, grid,
    the warped trajectories). taught / warped: {arm: (K, 3) positions} of the chosen scenario's
    waypoints, as taught and warped onto the current state. trajectories: the warped trajectory
    per arm sampled as the cell runs it (the tool tilted where the arm could not otherwise reach,
    ``tilts`` says how far, radians; raised where a gripper would come too near the table,
    ``lifts`` says how far, metres; a one-arm move the cell refuses by its taught arm is made by
    the other, ``app.reach.by_the_other_arm``, and keyed by that arm). syncs: the scenario's syncs
    on those samples.
    observation: the frame the decision was made on.
    """

    plan: Plan
    taught: dict[str, np.ndarray]
    warped: dict[str, np.ndarray]
    trajectories: dict[str, list[Waypoint]]
    observation: Observation
    tilts: dict[str, float] = field(default_factory=dict)
    syncs: tuple[Sync, ...] = ()
    lifts: dict[str, float] = field(default_factory=dict)

    @property
    def step(self) -> str:
        """The chosen step's or recovery's name."""
        return self.plan.step


@dataclass(frozen=True)
class StepReport:
    """One decision of the loop and what became of it.

    status: 'done' (the trajectories ran to their end), 'needs_recovery' (nothing moved),
    'recovered' (nothing moved; the ``on_failure`` hook had a recovery taught and demonstrated),
    'capped' (refused before anything moved: a recovery move after ``MAX_RECOVERY_MOVES`` of them, or a
    taught step that ran ``MAX_RUNS_IN_A_ROW`` decisions in a row),
    'refused' (nothing moved: the motion would break a workspace limit, ``refusal`` says which and
    by how much), 'failed' (the cell refused or timed out: ``outcome`` says why), 'stopped' (by
    ``stop``). A capped, refused or failed step is recorded in the library as an execution failure
    (``failure`` its id).
    seconds: wall time of the decision, its execution and the clearing after it.
    """

    status: str
    plan: RepeatPlan
    outcome: Outcome | None = None
    detail: str = ""
    seconds: float = 0.0
    failure: str | None = None
    refusal: Refusal | None = None
    off_course: np.ndarray | None = None
    """(N,) for a taught step that ran: how far each node of where it should have left the rope
    (``Plan.expected``) lies from the rope tracked once the view cleared after it, metres
    (``ropecpd.planner.off_course``)."""
    astray: Astray | None = None
    """The step went astray (``astray``, or ``misplaced``): the next decision runs it again or a recovery."""
    ends_off: np.ndarray | None = None
    """(2,) for a taught step that ran: how far the rope's ends lie from where it should have
    left them, metres (``ropecpd.planner.ends_off``)."""
    place_off: dict[str, np.ndarray] | None = None
    """{arm: (K,)} for a taught step that ran: how far the stretch of rope that arm's gripper held,
    tracked after it, lies from each point where the gripper laid it down, metres (``place_off``,
    ``misplaced``)."""
    disturbed: Disturbed | None = None
    """The rope had moved, with no arm holding it, since the decision before this one left it
    (``disturbed``): this decision chose only among the steps already run and the recoveries,
    or needed a recovery."""

    @property
    def failure_id(self) -> str | None:
        """The failure recorded for this decision: the planner's, or the execution's."""
        return self.failure or self.plan.plan.failure

    @property
    def step(self) -> str:
        """The chosen step's or recovery's name."""
        return self.plan.step


@dataclass(frozen=True)
class Astray:
    """A taught step that left the rope off course (``astray``): its name, how far off
    (``OFF_COURSE_NODES``-th largest of ``off_course``, metres), the limit, and the node farthest;
    or, with ``arm`` (``misplaced``), how far the rope lies from where that arm's gripper let it
    go (node: the release, counted from 0 along the trajectory)."""

    step: str
    distance: float
    limit: float
    node: int
    arm: str | None = None

    @property
    def text(self) -> str:
        if self.arm is not None:
            return (
                f"{self.step} left no rope where the {self.arm} gripper laid it down: the rope lies "
                f"{100 * self.distance:.1f} cm from there "
                f"(more than {100 * self.limit:.1f} cm counts as astray)"
            )
        return (
            f"{self.step} left the rope {100 * self.distance:.1f} cm from where it should lie "
            f"(around node {self.node}; more than {100 * self.limit:.1f} cm counts as astray)"
        )


def astray(step: str, off: np.ndarray, *ropes: np.ndarray) -> Astray | None:
    """Whether a taught step went astray: ``OFF_COURSE_NODES`` of its ``off`` (N,) distances
    (``ropecpd.planner.off_course``) beyond ``OFF_COURSE_SPACINGS`` node spacings, the spacing
    of the longest of ``ropes`` (each (N, 3): the rope as tracked after the step, the step's
    taught start, where it should have left the rope; a tracker shortens a chain where the rope
    crowds, as in a knot, and a warp can shrink one, but neither lengthens it) (None: on
    course). A slip that leaves the carry half made, a grasp on the wrong strand, a rope the
    move dragged along behind it; the next decision then runs the step again or a recovery,
    never the step after it as if it had worked (``Repeater.following``).

    The rope's ends are not checked apart (``StepReport.ends_off`` reports them): on the knot,
    ``tail-round`` runs that went on to tie leave the tail end 5.2-6.5 cm from its expected
    place (65000-65019), as far as one that lays it 8 cm to the side (4.1-6.3 cm, 67100-67111)."""
    far = _off_stretch(off, ropes)
    return None if far is None else Astray(step, *far)


def released(trajectories: Mapping[str, Trajectory]) -> dict[str, np.ndarray]:
    """{arm: (K, 3)} the points where each trajectory opens a gripper that was closed (the
    waypoint that opens it: where the move lays the rope down), in order; arms that never let
    go of anything are left out."""
    return {arm: places for arm, (_, places) in _holds(trajectories).items()}


def _holds(trajectories: Mapping[str, Trajectory]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """{arm: ((K, 3), (K, 3))} for each time a trajectory's gripper closes and then opens again:
    where it closed (the first closed waypoint; the first waypoint when it starts closed) and
    where it opened (``released``); arms that never let go of anything are left out."""
    out = {}
    for arm, tr in trajectories.items():
        wps = tr.waypoints
        grips, places = [], []
        closed_at = wps[0].position if wps and wps[0].gripper == "closed" else None
        for a, w in zip(wps[:-1], wps[1:], strict=True):
            if (a.gripper, w.gripper) == ("open", "closed"):
                closed_at = w.position
            elif (a.gripper, w.gripper) == ("closed", "open"):
                grips.append(a.position if closed_at is None else closed_at)
                places.append(w.position)
                closed_at = None
        if places:
            out[arm] = (np.array(grips, dtype=float), np.array(places, dtype=float))
    return out


def place_off(
    trajectories: Mapping[str, Trajectory], planned: np.ndarray, nodes: np.ndarray, near: float = 0.0
) -> dict[str, np.ndarray]:
    """{arm: (K,)} how far, in plan, the rope ``nodes`` (N, 3) lies from each point where that
    arm's gripper opened (``released``), metres: from the stretch of rope the gripper held (the
    nodes within ``HELD_NODES`` of the node of ``planned``, N x 3, the rope the move was planned
    on and numbered as ``nodes``, nearest where it closed: the tracker keeps its numbering),
    unless some of the rope lies within ``near`` of that point (then that distance: a gripper
    lays the rope where it opens, so rope lying right there is most likely what it laid, the
    tracker's numbering slid along it). A strand laid beside its place can pass a few
    centimetres from other rope lying there (the knot's ``over-tail`` lays the loop over the
    tail: a miss read 3.0 cm to the whole rope, 5.3 cm to the stretch it held). A gripper that
    closed within ``HELD_NODES`` of an end is measured to the whole rope: the end is the part of
    the chain a tracker follows least well while an arm hides it (after the knot's ``tuck``,
    which draws the end out through the loop, the tracked end node lay 12-27 cm from where the
    gripper let go in 4 of 4 trials that tied, the rope within 1.4 cm of there)."""
    P = np.asarray(planned, dtype=float)[:, :2]
    X = np.asarray(nodes, dtype=float)[:, :2]
    numbered = len(P) == len(X)  # the planned rope numbered as the tracked one
    out = {}
    for arm, (grips, places) in _holds(trajectories).items():
        d = polyline_distance(places[:, :2], X)
        for k, (g, p) in enumerate(zip(grips, places, strict=True)):
            if not numbered or d[k] <= near:
                continue
            i = int(np.argmin(np.linalg.norm(P - g[:2], axis=1)))
            lo, hi = i - HELD_NODES, i + HELD_NODES + 1
            if lo >= 0 and hi <= len(X):
                d[k] = polyline_distance(p[None, :2], X[lo:hi])[0]
        out[arm] = d
    return out


def misplaced(step: str, off: Mapping[str, np.ndarray], *ropes: np.ndarray) -> Astray | None:
    """Whether a move left no rope where a gripper laid it down: the stretch of rope it held,
    tracked after it, farther than ``PLACE_SPACINGS`` node spacings (of the longest of ``ropes``,
    as ``astray``) from a point where a gripper opened (``off``: ``place_off``) (None: rope lies
    at every one). A strand laid beside its place, an end that slipped out on the way."""
    if not off or not ropes:
        return None
    limit = PLACE_SPACINGS * _spacing(ropes)
    arm, k = max(((a, int(np.argmax(d))) for a, d in off.items()), key=lambda ak: off[ak[0]][ak[1]])
    d = float(off[arm][k])
    return Astray(step, d, limit, k, arm) if d > limit else None


def _spacing(ropes: Sequence[np.ndarray]) -> float:
    """The node spacing of the longest of ``ropes`` (each (N, 3)), metres: the unit of the
    off-course and place limits."""
    return max(rope_length(r) / (len(r) - 1) for r in ropes)


def _off_stretch(off: np.ndarray, ropes: Sequence[np.ndarray]) -> tuple[float, float, int] | None:
    """(distance, limit, node) where ``OFF_COURSE_NODES`` of the ``off`` (N,) distances lie
    beyond ``OFF_COURSE_SPACINGS`` node spacings of the longest of ``ropes`` (the
    ``OFF_COURSE_NODES``-th largest distance, the limit, the node farthest off); None where they
    do not: the test ``astray`` and ``disturbed`` share."""
    off = np.asarray(off, dtype=float)
    if len(off) < OFF_COURSE_NODES:
        return None
    limit = OFF_COURSE_SPACINGS * _spacing(ropes)
    d = float(np.sort(off)[-OFF_COURSE_NODES])
    return (d, limit, int(np.argmax(off))) if d > limit else None


@dataclass(frozen=True)
class Disturbed:
    """The rope moved between two decisions with no arm holding it (``disturbed``): since
    ``after`` left it, ``OFF_COURSE_NODES`` of its nodes moved ``distance`` metres or more
    (more than ``limit``), the farthest ``node``."""

    after: str
    distance: float
    limit: float
    node: int

    @property
    def text(self) -> str:
        return (
            f"the rope moved {100 * self.distance:.1f} cm (around node {self.node}) since {self.after} "
            f"left it, with no arm holding it (more than {100 * self.limit:.1f} cm counts as disturbed)"
        )


def disturbed(after: str, left: np.ndarray, nodes: np.ndarray) -> Disturbed | None:
    """Whether the rope ``nodes`` (N, 3), as tracked when a decision is made, has moved from
    where the decision before left it, ``left`` (N, 3), tracked once the arms had cleared the
    view: ``OFF_COURSE_NODES`` nodes of ``left`` farther than ``OFF_COURSE_SPACINGS`` node
    spacings from the rope now (``ropecpd.planner.off_course``, blind to the chain's numbering,
    which can slide along the rope when a tracker re-acquires it) (None: it lies where it was
    left). Nothing moves the rope between decisions but the world: something knocked it, it
    slid off an edge, someone moved it. The decision then chooses only among the steps already
    run and the recoveries, or asks for a recovery (``Repeater.following``), instead of going on
    with the task as if the step's work were still there."""
    far = _off_stretch(off_course(left, nodes), (left, nodes))
    return None if far is None else Disturbed(after, *far)


@dataclass(frozen=True)
class Progress:
    """Where a run of the loop is, for a console to show: ``phase`` ('planning', 'executing' or
    'clearing' the view), the ``decision`` (from 0), the ``step`` chosen (None while planning)
    with its place among the task's ``steps`` (``index`` from 1; None for a recovery move), and
    the ``part`` of its motion running out of ``parts``."""

    phase: str
    decision: int
    steps: int
    step: str | None = None
    index: int | None = None
    part: int = 0
    parts: int = 0

    def text(self) -> str:
        """'step 2 of 4 (fold-right): part 3 of 12', or what the loop does now."""
        if self.step is None:
            return f"planning decision {self.decision + 1}"
        where = f"step {self.index} of {self.steps}" if self.index else "recovery move"
        what = {"executing": f"part {self.part} of {self.parts}", "clearing": "arms clearing the view"}
        return f"{where} ({self.step}): {what.get(self.phase, self.phase)}"


FrameHook = Callable[[Observation], None]
PlanHook = Callable[[RepeatPlan], None]
DecisionHook = Callable[[int], None]
FailureHook = Callable[[RepeatPlan], bool]
StepHook = Callable[[StepReport], None]
ProgressHook = Callable[[Progress], None]


# --------------------------------------------------------------------------------------------
# Two arms in time


def sample_syncs(syncs: Sequence[Sync], at: Mapping[str, np.ndarray]) -> tuple[Sync, ...]:
    """The syncs of waypoint lists carried onto their samples: ``at[arm]`` (K,) is the sample
    index of each waypoint of that arm."""
    return tuple(
        Sync(y.arm, int(at[y.arm][y.waypoint]), y.after_arm, int(at[y.after_arm][y.after_waypoint]))
        for y in syncs
        if y.arm in at and y.after_arm in at
    )


# --------------------------------------------------------------------------------------------
# Keeping the camera's view clear


def rest_poses(cell: Cell) -> dict[str, Pose]:
    """Each arm's rest pose (:class:`app.cell.RestingCell`); empty for a cell that has none."""
    if not isinstance(cell, RestingCell):
        return {}
    return {arm: cell.rest_pose(arm) for arm in cell.arms}


def clear_view(
    station: Station, on_frame: FrameHook | None = None, stop: threading.Event | None = None
) -> None:
    """Put the arms that hold nothing out of the way (:class:`app.cell.RestingCell`: parked out of
    the camera's view and of the other arm's reach; not part of any taught trajectory); an arm
    that holds the rope stays where it is. Then let the rope settle, tracking it (``settle``).
    ``stop`` set: return at once. A cell that cannot park its arms leaves them where they are."""
    cell = station.cell
    if stop is not None and stop.is_set():
        return
    if isinstance(cell, RestingCell):
        with station.lock:
            cell.park([arm for arm in cell.arms if not cell.holding(arm)])
    settle(station, on_frame=on_frame, stop=stop)


def settle(
    station: Station,
    frames: int = CLEAR_FRAMES,
    on_frame: FrameHook | None = None,
    stop: threading.Event | None = None,
) -> None:
    """Let the rope come to rest with the arms out of view, tracking it meanwhile; then make sure
    the estimate covers the whole rope the camera sees (``reacquire``). ``stop`` set: return."""
    for _ in range(frames):
        if stop is not None and stop.is_set():
            return
        station.step(FRAME_EVERY)
        obs = station.observe()
        if on_frame is not None:
            on_frame(obs)
    if reacquire(station):
        obs = station.observe()
        if on_frame is not None:
            on_frame(obs)


UNEXPLAINED = 0.015
"""A cloud point farther than this from the tracked chain is not explained by it, metres."""
MAX_UNEXPLAINED = 0.02
"""Share of unexplained points above which the estimate is checked against a fresh chain."""
REORDER_UNEXPLAINED = 0.1
"""Share of unexplained points up to which a tracked estimate keeps its order along the rope
against a fresh chain that explains the cloud better but orders it otherwise (``reorders``):
the tracked order was followed through the motion, a fresh chain's order where the rope crosses
itself is a guess; an estimate that misses more than this of the rope is given up."""


def unexplained(cloud: np.ndarray, nodes: np.ndarray, far: float = UNEXPLAINED) -> float:
    """Share of the cloud's points (M, 3) farther than ``far`` metres from the chain (N, 3)."""
    if len(cloud) == 0:
        return 0.0
    u = np.linspace(0.0, 1.0, 5, endpoint=False)
    X = np.asarray(nodes, dtype=np.float64)
    dense = (X[:-1, None] + u[None, :, None] * (X[1:] - X[:-1])[:, None]).reshape(-1, 3)
    d, _ = cKDTree(np.vstack([dense, X[-1:]])).query(np.asarray(cloud, dtype=np.float64))
    return float(np.mean(d > far))


def reacquire(station: Station) -> bool:
    """With the arms out of view, a tracker can be left with part of the rope it lost while an
    arm hid it (CPD takes points far from every node for outliers, so a lagging end never comes
    back). When more than ``MAX_UNEXPLAINED`` of the last cloud lies away from the estimate, find
    the chain afresh in that cloud (``ropecpd.find_chain``, as the first frame does) and keep it
    if it explains the cloud better and orders the rope as the estimate does (``reorders``),
    numbered as the estimate and with its crossings' order (which strand is on top, which a
    chain found afresh cannot see where the lower strand is hidden). A fresh chain that orders
    the rope otherwise took its own guess through the crossings: the estimate registered again
    on its own path (``ropecpd.Tracker.refit``) is kept instead when it explains the cloud at
    least as well and keeps the order; failing that, an estimate that misses more than
    ``REORDER_UNEXPLAINED`` of the cloud is given up for the fresh chain. Then, unless refitted
    (a refit mends its own), an end that went astray is laid again along the rope the cloud
    shows past the rest of the chain (``ropecpd.Tracker.mend``): a strand laid over an end drags
    the end's nodes along with it, and a chain found afresh through the crossings of a knot is
    often not kept. Uses the camera only; True when the tracker was reset; otherwise the
    tracker is left as it was."""
    obs = station.latest
    if obs is None:
        return False
    cloud = obs.cloud.points
    before = unexplained(cloud, obs.nodes)
    if before <= MAX_UNEXPLAINED:
        return False
    tracker = station.tracker
    old, rest = tracker.nodes, tracker.rest_length
    reset = False
    try:
        found = tracker.find(cloud)  # as the first frame: find_chain, seen-half corrected
    except ValueError:
        found = None
    fresh = unexplained(cloud, found) if found is not None else math.inf
    better = fresh < before
    if better and reorders(old, found):
        # the fresh chain's path through the crossings is a guess: the estimate registered again,
        # on its own path, is kept instead where it explains the cloud as well
        refit = tracker.refit(cloud)
        if unexplained(cloud, refit) <= fresh and not reorders(old, refit):
            tracker.reset(refit, rest, keep_crossings=True)
            return True
        better = before > REORDER_UNEXPLAINED
    if better:
        assert found is not None
        if np.linalg.norm(found - old[::-1], axis=1).sum() < np.linalg.norm(found - old, axis=1).sum():
            found = found[::-1]  # numbered as before, node 0 at the same end
        tracker.reset(found, rest, keep_crossings=True)  # which strand is on top, as tracked
        reset = True
    mended, _ = tracker.mend(cloud)
    if np.any(mended != tracker.nodes):
        tracker.reset(mended, rest, keep_crossings=True)
        reset = True
    return reset


def reorders(old: np.ndarray, new: np.ndarray, slide: int | None = None) -> bool:
    """Whether the chain ``new`` (N, 3) orders the rope otherwise than ``old`` (N, 3): walking
    old, the node of new nearest each node (new taken in the better of its two directions) is
    more than ``slide`` nodes (default N // 8) from it for over a tenth of the nodes. A chain that
    only slid a little along the rope keeps the order; one that goes the other way round a loop,
    or takes the other strand at a crossing, does not."""
    A, B = np.asarray(old, dtype=np.float64), np.asarray(new, dtype=np.float64)
    n = len(A)
    slide = max(2, n // 8) if slide is None else slide
    _, j = cKDTree(B).query(A)
    i = np.arange(n)
    off = min(np.abs(j - i), np.abs((n - 1 - j) - i), key=lambda d: int(np.count_nonzero(d > slide)))
    return bool(np.count_nonzero(off > slide) > 0.1 * n)


# --------------------------------------------------------------------------------------------
# The loop


def too_many_runs(rp: RepeatPlan, last: str | None, runs: int, cap: int = MAX_RUNS_IN_A_ROW) -> str | None:
    """Why ``rp`` must not run when taught step ``last`` ran the last ``runs`` decisions in a row
    (None: it may). Recovery moves have their own cap (:func:`too_many_recoveries`)."""
    if rp.plan.kind != "step" or rp.plan.step != last or runs < cap:
        return None
    return (
        f"{last!r} ran {runs} times in a row and the rope is still most like its start "
        f"(at most {cap}): stopped, the step does not move the rope as taught"
    )


def too_many_recoveries(rp: RepeatPlan, made: int, cap: int = MAX_RECOVERY_MOVES) -> str | None:
    """Why ``rp`` must not run when ``made`` recovery moves ran already in this run (None: it may)."""
    p = rp.plan
    if p.kind != "recovery" or made < cap:
        return None
    return (
        f"the planner chose recovery {p.step!r} after {made} recovery moves in this run "
        f"(at most {cap}): stopped, the rope is not recovering"
    )


class Repeater:
    """Plan a step from the tracked rope and run its warped trajectory in the cell: the one loop.

    spacing: the warped trajectory is sampled this densely (metres) and run as one motion of both
    arms, the rope tracked every ``frame_every`` seconds of the cell's clock while it runs
    (``FRAME_EVERY_MOVING``). reach: where the cell would refuse a warped trajectory, tilt the tool
    so that the arm can follow it (``app.reach.fit_reach``; cells that cannot check a trajectory
    beforehand are left alone).

    Hooks, each optional, each called in the loop's thread:

    * ``on_frame(observation)``: every tracked frame (while a motion runs, while the view clears);
    * ``before_plan(k)``: before decision k of a run (from 0);
    * ``on_plan(plan)``: each decision, before anything moves;
    * ``on_failure(plan)``: the planner needs a recovery; return True when one was taught and
      demonstrated there (the run goes on), False to stop;
    * ``after_step(report)``: after each decision has run (or was refused);
    * ``on_progress(progress)``: when the loop plans, runs each part of a motion, clears the view.

    A recovery taught as several moves is followed in its order: after move k of a failure's
    recovery has run, the next decision chooses between move k + 1 and the taught steps, each
    registered onto the rope as it lies now (the moves are taught one from where the previous
    left the rope, and their starts can look alike to the similarity); when none of them reaches
    the threshold, it chooses among every scenario as usual (``following``).
    """

    FOLLOW_ON_COURSE = True
    """After a taught step that left the rope where its warp was to (``on_course``), the next
    decision tries the task's next step first (``following``)."""

    def __init__(
        self,
        station: Station,
        library: Library,
        *,
        spacing: float = 0.04,
        frame_every: float = FRAME_EVERY_MOVING,
        reach: bool = True,
        on_frame: FrameHook | None = None,
        on_plan: PlanHook | None = None,
        before_plan: DecisionHook | None = None,
        on_failure: FailureHook | None = None,
        after_step: StepHook | None = None,
        on_progress: ProgressHook | None = None,
    ):
        self.station = station
        self.library = library
        self.reach = reach
        self.spacing = spacing
        self.frame_every = positive("frame_every", frame_every)
        self.on_frame = on_frame
        self.on_plan = on_plan
        self.before_plan = before_plan
        self.on_failure = on_failure
        self.after_step = after_step
        self.on_progress = on_progress
        self._decision = 0
        self._stop = threading.Event()
        self.after: str | None = None  # the recovery move that ran last (None: no recovery under way)
        self.starting = False  # a run of the whole task whose first decision is still to come
        self.recovery_moves = 0
        """Recovery moves run (or tried) since :meth:`begin`; see :meth:`capped`."""
        self.in_a_row: tuple[str | None, int] = (None, 0)
        """The scenario the last decisions since :meth:`begin` ran, and how many in a row."""
        self.checks: list[GoalCheck] = []
        """The goal checks of the last run, one each time its last taught step ran (``run_task``)."""
        self.astray: Astray | None = None
        """The taught step that ran last went astray (``astray``); the next decision chooses
        between it and the recoveries (``following``)."""
        self.on_course: str | None = None
        """The taught step that ran last and left the rope where its warp was to (not astray);
        the next decision tries the step after it first (``following``)."""
        self.resume: str | None = None
        """The taught step the run is due to run: the one after the last taught step that ran on
        course, or a step that went astray itself (None: none yet, or the last has run)."""
        self.taught = False
        """The last decision needed a recovery, and one was taught and demonstrated there."""
        self.watching = False
        """A run of the whole task is under way (``run_task``): what a decision leaves is kept
        in ``left``."""
        self.left: tuple[str, np.ndarray] | None = None
        """In a run of the task (``run_task``): the scenario that ran last and the rope as
        tracked once the view cleared after it; the next decision checks that the rope still
        lies there (``disturbed``)."""
        self.disturbed: Disturbed | None = None
        """The rope moved since the last decision left it (``disturbed``): the decision being
        made chooses only among the steps already run and the recoveries (``following``)."""

    def stop(self) -> None:
        """Stop a running step or task from any thread: the cell stops the arms within a control
        step (``Cell.execute``'s ``stop``), where they are."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def begin(self) -> None:
        """Start a new run of a task: no recovery under way, no recovery moves counted."""
        self._stop.clear()
        self.after = None
        self.recovery_moves = 0
        self.in_a_row = (None, 0)
        self.checks = []
        self.astray = None
        self.on_course = None
        self.left = self.disturbed = None
        self.resume = None
        self.taught = False

    @property
    def end(self) -> GoalCheck | None:
        """The last run's last goal check (None: its last taught step never ran, or the task has
        no goal)."""
        return self.checks[-1] if self.checks else None

    def capped(self, rp: RepeatPlan) -> str | None:
        """Why ``rp`` must not run: a recovery move after ``MAX_RECOVERY_MOVES`` of them in this
        run, or a taught step that ran the last ``MAX_RUNS_IN_A_ROW`` decisions (None: it may run)."""
        return too_many_recoveries(rp, self.recovery_moves) or too_many_runs(rp, *self.in_a_row)

    def track_for(self, task: str) -> bool:
        """Track the rope as ``task`` asks (its library's ``tracker`` setting,
        ``server.library.TRACKERS``; ``app.station.Station.configure``): True when the tracker
        changed, and finds the rope afresh in the next frame."""
        return self.station.configure(TRACKERS[self.library.task(task).tracker])

    def clear_view(self) -> None:
        """The arms that hold nothing to their rest poses, the rope settled and tracked
        (:func:`clear_view`); what the loop does before its first decision and after each step."""
        clear_view(self.station, on_frame=self.on_frame, stop=self._stop)

    # ---- one decision

    def plan(self, task: str, *, record: bool = True) -> RepeatPlan:
        """The decision for the rope as the camera sees it now; a failure is recorded when it
        needs a recovery, unless ``record`` is False (a preview: ``record_failure`` keeps it
        later if the operator chooses to teach a recovery from there). Raises ``ValueError`` (the
        library's reason) e.g. for a task without steps."""
        plan, obs = self._decide(task, record)
        taught = {arm: tr.positions for arm, tr in plan.scenario.trajectories.items()}
        warped = {arm: tr.positions for arm, tr in plan.trajectories.items()}
        trajectories, at = {}, {}
        for arm, tr in plan.trajectories.items():
            s = tr.sample(spacing=self.spacing)
            trajectories[arm] = [
                Waypoint(arm, s.positions[k], s.rotations[k], s.grippers[k]) for k in range(len(s))
            ]
            at[arm] = np.flatnonzero(s.waypoint >= 0)
        tilts: dict[str, float] = {}
        lifts: dict[str, float] = {}
        syncs = sample_syncs(plan.syncs, at)
        if self.reach:
            with self.station.lock:
                cell = self.station.cell
                warped_samples = dict(trajectories)
                for arm in list(trajectories):
                    trajectories[arm], tilts[arm] = fit_reach(cell, arm, trajectories[arm])
                trajectories, lifts = fit_table(cell, trajectories, syncs)
                refused = isinstance(cell, LimitedCell) and cell.check_motion(trajectories) is not None
                other = by_the_other_arm(cell, warped_samples) if refused and not syncs else None
                if other is not None:  # a one-arm move refused: made by the other arm instead
                    trajectories, tilts, lifts = other
        rp = RepeatPlan(
            plan=plan,
            taught=taught,
            warped=warped,
            trajectories=trajectories,
            observation=obs,
            tilts=tilts,
            lifts=lifts,
            syncs=syncs,
        )
        if self.on_plan is not None:
            self.on_plan(rp)
        return rp

    def _decide(self, task: str, record: bool) -> tuple[Plan, Observation]:
        """The library's decision on the rope as the camera sees it now, and the frame it was made
        on (``plan`` without the warp, the reach fitting and the ``on_plan`` hook)."""
        obs = self.station.observe()
        self.disturbed = None if self.left is None else disturbed(*self.left, obs.nodes)
        try:
            plan = self._decision_on(task, obs, record=False)
            if plan.needs_recovery and plan.crossed:
                # a crossing the other way round from every step alike: watch the rope a while
                # longer first (the tracker's order of a crossing can lag the cloud's by a few
                # frames after an arm has left it), and decide on what it shows then
                settle(self.station, CLEAR_FRAMES, self.on_frame, self._stop)
                obs = self.station.observe()
                plan = self._decision_on(task, obs, record=False)
            if plan.needs_recovery and record:
                plan = self._decision_on(task, obs, record=True)
        except LibraryError as exc:
            raise ValueError(exc.detail) from None
        return plan, obs

    def _decision_on(self, task: str, obs: Observation, record: bool) -> Plan:
        """The library's decision on the frame ``obs``: first among ``following``'s scenarios
        where it names some, else (or when none of them will do) among all; with ``record``, a
        decision that needs a recovery keeps the frame as a failure."""
        cell = self.station.cell
        table = cell.table if isinstance(cell, TableCell) else TABLE
        kw = {"cloud": obs.cloud.points, "grid": (*table.corners(), GRID_SPACING)}
        plan = None
        among = self.following(task)
        if self.disturbed is not None:  # back to a step already run, or a recovery; never on
            if among:
                plan = self.library.plan(task, obs.nodes, record_failure=False, among=among, **kw)
                if not plan.needs_recovery:
                    return plan
            if plan is None:
                plan = self.library.plan(task, obs.nodes, record_failure=False, **kw)
            return self._needs_plan(plan, obs, record, self.disturbed.text)
        if among is not None:
            plan = self.library.plan(task, obs.nodes, record_failure=False, among=among, **kw)
            if self.astray is not None:  # the step again or a recovery; nothing else will do
                return self._needs_plan(plan, obs, record, self.astray.text) if plan.needs_recovery else plan
        if plan is None or plan.needs_recovery:
            plan = self.library.plan(task, obs.nodes, record_failure=record, **kw)
        return plan

    def _needs_plan(self, plan: Plan, obs: Observation, record: bool, why: str) -> Plan:
        """A decision that found none of the scenarios it may choose from like the rope (after a
        step that went astray: neither the step nor a recovery; after a disturbance: no
        recovery): it needs a recovery, and says why (kept as a failure with ``record``)."""
        reason = f"{why}, and {plan.reason}" if plan.reason else why
        plan = replace(plan, reason=reason, crossed=False, needs_recovery=True, expected=None)
        if not record:
            return plan
        return replace(
            plan, failure=self.library.record_failure(plan.task, _failure(plan, obs, "planning", reason))
        )

    def check(self, rp: RepeatPlan) -> Refusal | None:
        """The worst workspace limit the plan's whole motion would break (``motion``); None when
        it breaks none or the cell cannot say."""
        m = self.motion(rp)
        return None if m is None else m.refusal

    def record_failure(self, rp: RepeatPlan, kind: str = "planning", detail: str = "") -> str:
        """Keep the decision's rope (its frame's tracked state and cloud) as a failure of the task
        (a preview the operator teaches a recovery from; a step whose execution failed); its id."""
        p = rp.plan
        detail = detail or (_needs(rp) if p.needs_recovery else "")
        return self.library.record_failure(p.task, _failure(p, rp.observation, kind, detail))

    def following(self, task: str) -> list[str] | None:
        """The scenarios the next decision chooses from first (when none of them reaches the
        threshold, or their crossings differ, it chooses from all): while a recovery is under
        way, the task's taught steps and the move after the one that ran last, if it has one; at
        the first decision of a run of the whole task (``starting``), its first step, so that a
        run starts where the task starts when the rope is like it (a trial rope bent a little
        is as like the start of a step that only bent the rope a little, which the run would
        skip); None otherwise: every scenario, the most similar chosen (eq. 12). After a taught
        step that went astray (``astray``), that step and the recoveries, and nothing else: when
        none of them reaches the threshold the decision needs a recovery (``_decision_on``).
        After the rope moved between decisions with no arm holding it (``disturbed``), the
        steps up to the one that ran last (the world may have undone its work, or an earlier
        one's) and the recoveries, never a step further on: when none of them reaches the
        threshold the decision needs a recovery (``_decision_on``).
        After a taught step that ran on course (``on_course``, ``FOLLOW_ON_COURSE``), the task's
        next step: the rope lies where that step's warp was to leave it, which is the next
        step's start carried onto the table, so a step further on that looks as like the rope
        in plan (the knot's ``tuck`` after ``tail-round``, ``over-tail`` not yet run) is not
        run in its place. Once a recovery is done, the step the run was due to run and the one
        after it (``_resuming``)."""
        t = self.library.task(task)
        if self.disturbed is not None:
            names = [s.name for s in t.steps]
            k = names.index(self.disturbed.after) if self.disturbed.after in names else -1
            return names[: k + 1] + [s.name for s in t.recoveries]
        if self.astray is not None:
            return [self.astray.step] + [s.name for s in t.recoveries]
        if self.on_course is not None and self.FOLLOW_ON_COURSE:
            names = [s.name for s in t.steps]
            k = names.index(self.on_course) if self.on_course in names else len(names)
            if k + 1 < len(names):
                return [names[k + 1]]
        if self.starting and self.after is None and t.steps:
            return [t.steps[0].name]
        last = t.find(self.after) if self.after is not None else None
        if last is None or last.kind != "recovery":
            return self._resuming(t) if self.taught else None
        failure = t.failures.get(last.failure or "")
        moves = failure.recoveries if failure is not None else []
        after = moves[moves.index(last.name) + 1 :][:1] if last.name in moves else []
        if not after:  # the recovery's last move has run
            return self._resuming(t) or [s.name for s in t.steps]
        return [s.name for s in t.steps] + after

    def _due(self, task: str, step: str, strayed: bool) -> str | None:
        """The step due after taught ``step`` ran: itself if it went astray, else the next."""
        names = [s.name for s in self.library.task(task).steps]
        if strayed or step not in names:
            return step if step in names else None
        k = names.index(step)
        return names[k + 1] if k + 1 < len(names) else None

    def _resuming(self, t: Task) -> list[str] | None:
        """Once a recovery is done (its last move run, or taught and demonstrated just now): the
        step the run was due to run (``resume``) and the one after it (a recovery restores the
        rope either for the step that failed or for the one that step was to lead to), so that
        the run takes up the task where it left it rather than wherever a start looks alike (the
        knot's ``tuck`` after a recovery, ``over-tail`` skipped; ``over-tail`` after a knock's
        recovery, ``arc`` not yet run). None: the run has no step due."""
        names = [s.name for s in t.steps]
        if self.resume not in names:
            return None
        k = names.index(self.resume)
        return names[k : k + 2]

    def execute(self, rp: RepeatPlan, timeout: float = 60.0) -> StepReport:
        """Run the plan's warped trajectories (refused when the plan needs a recovery, or when the
        motion would break a workspace limit), both arms in one motion, the rope tracked every
        ``frame_every`` seconds of the cell's clock meanwhile (``on_frame``) and once at the end."""
        if rp.plan.needs_recovery:
            return StepReport(status="needs_recovery", plan=rp, detail=_needs(rp))
        self.recovery_moves += rp.plan.kind == "recovery"
        motion = self.motion(rp)
        refusal = None if motion is None else motion.refusal
        if refusal is not None:
            fid = self.record_failure(rp, "execution", f"{rp.plan.step}: refused: {refusal.detail}")
            return StepReport(
                status="refused",
                plan=rp,
                detail=f"refused before moving: {refusal.detail}",
                failure=fid,
                refusal=refusal,
            )
        frames = 0 if motion is None else max(1, int(motion.duration / self.frame_every))
        seen = [0]

        def tick() -> None:  # in the cell's thread, under its lock: track the rope as it moves
            seen[0] += 1
            self._progress(rp.plan.task, "executing", rp, min(seen[0], frames), frames)
            obs = self.station.observe()
            if self.on_frame is not None:
                self.on_frame(obs)

        started = time.monotonic()
        if self._stop.is_set():
            return StepReport(status="stopped", plan=rp, detail="stopped before the motion began")
        with self.station.lock, self.station.following():  # the final frame below is fresh
            outcome = self.station.cell.execute(
                rp.trajectories,
                timeout=timeout,
                syncs=rp.syncs,
                stop=self._stop,
                on_tick=tick,
                tick_every=self.frame_every,
            )
        obs = self.station.observe()
        if self.on_frame is not None:
            self.on_frame(obs)
        if outcome.status == "stopped":
            return StepReport(status="stopped", plan=rp, outcome=outcome, detail=outcome.detail)
        if not outcome.ok:
            # the rope as the failed step left it (the frame just tracked), kept for Review
            fid = self.record_failure(
                replace(rp, observation=obs), "execution", f"{rp.plan.step}: {outcome.detail}"
            )
            return StepReport(status="failed", plan=rp, outcome=outcome, detail=outcome.detail, failure=fid)
        took = time.monotonic() - started
        self.after = rp.plan.step if rp.plan.kind == "recovery" else None
        return StepReport(
            status="done", plan=rp, outcome=outcome, detail=f"{rp.plan.step} done in {took:.1f} s"
        )

    def motion(self, rp: RepeatPlan) -> Motion | None:
        """The plan's whole motion as the cell will run it from where the arms are now, checked
        against its workspace limits (``app.cell.LimitedCell``: ``refusal`` says the worst break);
        None for a cell that cannot say."""
        cell = self.station.cell
        if not isinstance(cell, LimitedCell):
            return None
        with self.station.lock:
            return cell.plan_motion(rp.trajectories, rp.syncs, check=True)

    def _progress(
        self, task: str, phase: str, rp: RepeatPlan | None = None, part: int = 0, parts: int = 0
    ) -> None:
        if self.on_progress is None:
            return
        names = [s.name for s in self.library.task(task).steps]
        step = None if rp is None else rp.step
        self.on_progress(
            Progress(
                phase=phase,
                decision=self._decision,
                steps=len(names),
                step=step,
                index=names.index(step) + 1 if step in names else None,
                part=part,
                parts=parts,
            )
        )

    def decide(self, task: str, k: int = 0) -> StepReport:
        """One decision of the loop: plan on the tracked rope; when it needs a recovery, ask
        ``on_failure``; else run it (unless capped) and clear the view after it."""
        t0 = time.perf_counter()
        self._decision = k
        self._progress(task, "planning")
        if self.before_plan is not None:
            self.before_plan(k)
        rp = self.plan(task)
        moved = self.disturbed
        self.astray = self.on_course = self.disturbed = None  # they have had their say in this decision
        self.left = None
        self.taught = False
        if rp.plan.needs_recovery:
            if self.on_failure is not None and self.on_failure(rp):
                self.taught = True
                report = StepReport(
                    status="recovered", plan=rp, detail="a recovery was taught and demonstrated"
                )
            else:
                report = StepReport(status="needs_recovery", plan=rp, detail=_needs(rp))
        elif (capped := self.capped(rp)) is not None:
            fid = self.record_failure(rp, "execution", f"{rp.plan.step}: {capped}")
            report = StepReport(status="capped", plan=rp, detail=capped, failure=fid)
        else:
            report = self.execute(rp)
            if report.status == "done":
                name, runs = self.in_a_row
                self.in_a_row = (rp.plan.step, runs + 1 if name == rp.plan.step else 1)
            if report.status != "stopped":
                self._progress(task, "clearing", rp)
                self.clear_view()
                seen = self.station.latest
                if report.status == "done" and seen is not None and self.watching:
                    self.left = (rp.plan.step, seen.nodes.copy())
                if report.status == "done" and rp.plan.expected is not None and seen is not None:
                    off = off_course(rp.plan.expected, seen.nodes)
                    ends = ends_off(rp.plan.expected, seen.nodes)
                    ropes = (seen.nodes, rp.plan.scenario.state, rp.plan.expected)
                    near = PLACE_NEAR_SPACINGS * _spacing(ropes)
                    placed = place_off(rp.plan.trajectories, rp.observation.nodes, seen.nodes, near)
                    self.astray = astray(rp.plan.step, off, *ropes) or misplaced(rp.plan.step, placed, *ropes)
                    self.on_course = rp.plan.step if self.astray is None and rp.plan.kind == "step" else None
                    if rp.plan.kind == "step":
                        self.resume = self._due(task, rp.plan.step, self.astray is not None)
                    detail = report.detail + (f"; {self.astray.text}" if self.astray else "")
                    report = replace(
                        report,
                        off_course=off,
                        ends_off=ends,
                        place_off=placed,
                        astray=self.astray,
                        detail=detail,
                    )
        report = replace(report, seconds=time.perf_counter() - t0, disturbed=moved)
        if moved is not None:
            report = replace(report, detail=f"{moved.text}; {report.detail}" if report.detail else moved.text)
        if self.after_step is not None:
            self.after_step(report)
        return report

    # ---- runs

    def run_step(self, task: str) -> StepReport:
        """Clear the view, plan one step and run it (nothing moves when it needs a recovery)."""
        self._stop.clear()
        self.track_for(task)
        self.clear_view()
        return self.decide(task)

    def run_task(self, task: str, max_steps: int | None = None) -> list[StepReport]:
        """Step after step until the task's last taught step has run and the rope is at the
        task's goal; stops early at a failure, a needed recovery that ``on_failure`` does not
        answer, ``stop``, or a recovery move beyond ``MAX_RECOVERY_MOVES``. max_steps: decisions
        at most (default 2 x steps + 2, plus the recovery moves allowed). Returns one report per
        decision.

        Each time the last taught step has run, the camera checks the rope against the goal
        (:func:`goal_check`, kept in ``checks``; a task without a goal ends there unchecked).
        When a taught step's start is more like the rope than the goal and reaches the threshold
        (``GoalCheck.undone``: the planner would run that step now), the run goes on deciding as
        before instead of ending as if the task had worked; otherwise it ends there, the check
        saying whether the camera sees the goal reached. A rope like nothing taught, the goal
        included, ends the run rather than asking for a recovery: on the knot the tracked rope
        is then often a tied knot the camera reads poorly (seed 60010: tied, 75 % like the goal),
        and a run that asked would count it as a failure; the check reports it (``end``)."""
        self.begin()
        self.track_for(task)
        self.watching = True
        try:
            return self._run_task(task, max_steps)
        finally:
            self.watching = False
            self.left = None

    def _run_task(self, task: str, max_steps: int | None) -> list[StepReport]:
        t = self.library.task(task)
        steps = t.steps
        last = steps[-1].name if steps else None
        limit = max_steps if max_steps is not None else 2 * len(steps) + 2 + MAX_RECOVERY_MOVES
        reports: list[StepReport] = []
        self.clear_view()
        for k in range(limit):
            if self._stop.is_set():
                break
            self.starting = k == 0
            try:
                report = self.decide(task, k)
            finally:
                self.starting = False
            reports.append(report)
            if report.status == "recovered":
                continue
            if report.status != "done":
                break
            if report.plan.plan.kind == "step" and report.step == last:
                if t.goal is None:
                    break
                self.checks.append(goal_check(self.library, task, self.station.observe().nodes))
                if self.checks[-1].undone and self._decide(task, record=False)[0].needs_recovery:
                    # nothing would run on it (63117: a tied knot more like tuck's start than the
                    # goal, tuck refused for its crossings): the run ends, the goal unconfirmed,
                    # rather than asking for a recovery on a rope the last step has made
                    self.checks[-1] = replace(self.checks[-1], runnable=False)
                if not self.checks[-1].undone or self._stop.is_set():
                    break
        return reports


@dataclass(frozen=True)
class GoalCheck:
    """What the camera says of a run's end: the tracked rope against the task's goal (the state
    taught after its last step) and against every taught step's start (``goal_check``).

    similarity: eq. (12) eta of the goal on the rope; step / step_similarity: the taught start
    most like the rope; reached: the goal is at least ``threshold`` like the rope and more like
    it than any taught start (the planner's own rule, eq. 12, with the goal as one more scenario).
    crosses_otherwise: the rope crosses itself the other way round from the goal somewhere
    (``ropecpd.planner.crossing_conflicts``), reported but not part of ``reached``: the goal of a
    knot is the rope as tracked when teaching ended, and the shipped knot's reads one of its
    three crossings the other way round from the simulator's rope (it reads as an unknot), so
    that 8 of 12 tied repeats (seeds 59100-59111) would cross otherwise than it."""

    similarity: float
    step: str
    step_similarity: float
    crosses_otherwise: bool
    threshold: float
    runnable: bool = True
    """Whether the planner would run a step now (False: the decision on the rope needs a recovery,
    so a step that looks undone is not run again: ``run_task``)."""

    @property
    def reached(self) -> bool:
        return self.similarity >= self.threshold and self.similarity >= self.step_similarity

    @property
    def like_a_start(self) -> bool:
        """A taught step's start is more like the rope than the goal, and at least ``threshold``
        like it."""
        return self.threshold <= self.step_similarity and self.similarity < self.step_similarity

    @property
    def undone(self) -> bool:
        """``like_a_start``, and a step would run on the rope now (``runnable``): that step's
        work is undone, and the loop runs it again."""
        return self.runnable and self.like_a_start

    @property
    def reason(self) -> str:
        """Why the goal was not reached, in a sentence ('' when it was)."""
        if self.like_a_start:
            return (
                f"the rope is more like {self.step}'s start ({self.step_similarity:.0%}) than the goal "
                f"({self.similarity:.0%})" + ("" if self.runnable else ", but no step would run on it now")
            )
        if self.similarity < self.threshold:
            return f"the rope is {self.similarity:.0%} like the goal, below {self.threshold:.0%}"
        return ""


def goal_check(library: Library, task: str, nodes: np.ndarray) -> GoalCheck:
    """The tracked rope ``nodes`` (N, 3) against ``task``'s goal and taught starts, scored as the
    planner scores scenarios (eq. 12, its sigma and crossing rule). ``ValueError`` for a task
    with no goal or no steps."""
    t = library.task(task)
    if t.goal is None or not t.steps:
        raise ValueError(f"task {task!r} has no goal or no steps to check a run's end against")
    p = Planner(t.steps, threshold=t.threshold)
    Y = np.asarray(nodes, dtype=np.float64)
    sims = p.similarities(Y)
    step = max(sims, key=lambda k: sims[k])
    goal = TemplateSet.from_states([t.goal]).compare(Y, sigma_fraction=p.sigma_fraction, mu=p.mu)[0]
    crossed = False
    if p.crossing_height is not None:
        crossed = crossing_conflicts(
            sure_crossings(t.goal, p.crossing_height),
            sure_crossings(Y, p.crossing_height),
            len(Y) - 1,
            reversed=goal.reversed,
        )
    return GoalCheck(
        similarity=float(goal.eta),
        step=step,
        step_similarity=float(sims[step]),
        crosses_otherwise=bool(crossed),
        threshold=p.threshold,
    )


def _failure(plan: Plan, obs: Observation, kind: str, detail: str) -> Failure:
    """A failure of ``plan``'s task on the frame ``obs`` (its id is made when it is kept)."""
    return Failure(
        id="",
        time=time.time(),
        state=obs.nodes,
        cloud=obs.cloud.points,
        similarities=dict(plan.similarities),
        best_step=plan.step,
        best_similarity=plan.similarity,
        kind=kind,
        detail=detail,
    )


def _needs(rp: RepeatPlan) -> str:
    return f"{rp.plan.reason}: teach a recovery"


def finished(reports: Sequence[StepReport], last: str, end: GoalCheck | None = None) -> bool:
    """Whether a run's reports end with the task's last taught step done (and, given the run's
    goal check ``end``, with no step's work undone: ``GoalCheck.undone``)."""
    if not reports:
        return False
    r = reports[-1]
    done = r.status == "done" and r.plan.plan.kind == "step" and r.step == last
    return done and (end is None or not end.undone)
