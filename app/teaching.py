"""Teaching and repeating, as state: what the console does, without viser or a browser.

Three objects, each usable from a script or a test as well as from the console::

    station = Station(cell)                       # the cell, a tracker on its camera, one lock
    obs = station.observe()                       # fresh cloud -> tracked nodes (never ground truth)
    station.step(0.5)                             # advance the cell (arms follow their targets)

    teach = TeachSession(station, library)        # library: server.library.Library
    teach.start_step("lay-flat", "push-left")     # records the rope state X_s from the camera
    r = teach.add_waypoint("left")                # at the arm's current pose; r.index, r.ok
    r = teach.move_waypoint(0, position, rotation)  # the arm follows by IK; r.ok False: no IK
    teach.wait_arms()                             # step the cell until the arms are there
    r = teach.set_gripper(0, "closed")            # actuated in the cell when the arm is there
    teach.delete_waypoint(1); teach.reorder(0, 2)
    scenario = teach.save()                       # ropecpd.Scenario, written to the library file

    repeat = Repeater(station, library)
    plan = repeat.plan("lay-flat")                # decision, similarities, warped waypoints, grid
    report = repeat.execute(plan)                 # runs the warped trajectories in the cell
    report = repeat.run_step("lay-flat")          # plan + execute (or stop at needs_recovery)
    reports = repeat.run_task("lay-flat")         # step after step until the last step is done
    repeat.stop()                                 # from any thread: stops between chunks

    teach.start_recovery("lay-flat", report.plan.failure)   # the failure's state becomes X_s
    ...; teach.save()                             # kind 'recovery'; joins the planner at once

Waypoints of both arms live in one ordered list (the order the operator made them); ``save``
splits it per arm, keeping that order. Poses are world frame, metres; rotations 3x3 matrices
(world from tool). Every call that can fail for operator reasons returns a :class:`Result` with a
sentence saying why; programming errors (bad index, unknown arm) raise ``ValueError``.
Everything touching the cell holds ``station.lock``, so a console's drawing thread and its
callbacks can share one station.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

import ropecpd
from app.cell import ARMS, TABLE, Cell, Cloud, Outcome, Pose, TableCell, TrackingHints
from app.cell import Waypoint as CellWaypoint
from server.library import Library, LibraryError, PerArm, Step
from server.security import check_name

AT_WAYPOINT = 0.01
"""An arm within this distance (metres) of a waypoint is there (its gripper may act)."""


# --------------------------------------------------------------------------------------------
# The station: cell + tracker + lock


@dataclass(frozen=True)
class Observation:
    """One camera frame and the rope tracked in it: cloud (M, 3) m, nodes (N, 3) m, cell time s."""

    cloud: Cloud
    nodes: np.ndarray
    time: float
    quality: ropecpd.FitQuality | None = None


@dataclass(frozen=True)
class Hold:
    """Nodes a gripper holds: the tool pose at the grasp and each held node's offset (3,) in the
    tool frame, metres (a fixed grasp keeps them)."""

    pose: Pose
    offsets: dict[int, np.ndarray]

    @classmethod
    def of(cls, nodes: np.ndarray, pose: Pose) -> Hold:
        """The hold of a gripper closed at ``pose`` on the rope ``nodes`` (N, 3): the node nearest
        the tool and its two neighbours (the grasp holds the node's position and direction)."""
        j = int(np.argmin(np.linalg.norm(nodes - pose.position, axis=1)))
        held = (i for i in (j - 1, j, j + 1) if 0 <= i < len(nodes))
        return cls(pose, {i: pose.rotation.T @ (nodes[i] - pose.position) for i in held})

    def made_at(self, pose: Pose) -> bool:
        """Whether this hold is the one made at the grasp pose ``pose``."""
        same = np.array_equal(pose.position, self.pose.position)
        return bool(same and np.array_equal(pose.rotation, self.pose.rotation))

    def anchors(self, pose: Pose) -> dict[int, np.ndarray]:
        """{node: (3,) world position} of the held nodes with the tool at ``pose``."""
        return {i: pose.position + pose.rotation @ off for i, off in self.offsets.items()}


class Station:
    """A cell, a tracker fed by its camera, and the lock every user of the cell holds.

    cloud_target: points per cloud asked of the cell (None: every segmented point).

    The default tracker takes what the cell knows of its rope and camera
    (``cell.tracking_hints()``, :class:`app.cell.TrackingHints`: node count, radius, camera
    centre, how far the rope goes on past its end nodes). Each frame it is also told, where the
    cell can say:

    * what the arms hide from the camera: a cell whose own class implements
      :class:`app.cell.DepthCell` gives the depth image of each cloud (the console's camera
      mirror, ``app.console.CameraCell``, gives its own; a wrapper that only forwards attributes
      to a cell but takes its clouds elsewhere does not count: the depth would not be of its
      cloud);
    * which nodes a gripper holds: once ``cell.holding(arm)`` says an arm holds the rope, the
      tracked node nearest the tool at the grasp (``cell.grasp_pose(arm)`` where the cell has it,
      :class:`app.cell.GraspCell`; else the tool pose when the station first sees the hold) and
      its two neighbours are anchored to the hand, each at its offset in the tool frame then
      (``ropecpd.Tracker.update(anchors=...)``), until the arm lets go.
    """

    def __init__(
        self, cell: Cell, tracker: ropecpd.Tracker | None = None, *, cloud_target: int | None = None
    ):
        self.cell = cell
        if tracker is None:
            hints = getattr(cell, "tracking_hints", None)
            config = (hints() if hints is not None else TrackingHints()).tracker_config()
            tracker = ropecpd.Tracker(**config)  # type: ignore[arg-type]
        self.tracker = tracker
        self.cloud_target = cloud_target
        self.lock = threading.RLock()
        self.latest: Observation | None = None
        self._started = False
        self._depth = callable(getattr(type(cell), "cloud_and_view", None))
        self.holds: dict[str, Hold] = {}
        """The holds the tracker is told of, per arm (see the class docstring)."""

    def observe(self) -> Observation:
        """Take a cloud and track the rope in it (the first frame finds the rope from scratch)."""
        with self.lock:
            if self._depth:
                cloud, view = self.cell.cloud_and_view(self.cloud_target)  # type: ignore[attr-defined]
            else:
                cloud, view = self.cell.cloud(self.cloud_target), None
            if not self._started:
                nodes = self.tracker.initialize(cloud.points)
                self._started = True
                self.holds.clear()
            else:
                anchors = self._anchors()
                nodes = self.tracker.update(cloud.points, anchors=anchors or None, visible=view)
            self.latest = Observation(cloud, nodes, cloud.time, self.tracker.quality)
            return self.latest

    def _anchors(self) -> dict[int, np.ndarray]:
        """{node: (3,) position, metres} of the nodes the grippers hold now; starts a hold for an
        arm that took the rope since the last frame (from the estimate of that frame, which is
        the rope as it lay when the gripper closed) and ends the hold of an arm that let go."""
        cell = self.cell
        grasp_pose = getattr(cell, "grasp_pose", None)
        anchors: dict[int, np.ndarray] = {}
        for arm in cell.arms:
            if not cell.holding(arm):
                self.holds.pop(arm, None)
                continue
            at = grasp_pose(arm) if grasp_pose is not None else None
            hold = self.holds.get(arm)
            if hold is None or (at is not None and not hold.made_at(at)):
                hold = Hold.of(self.tracker.nodes, at if at is not None else cell.pose(arm))
                self.holds[arm] = hold
            anchors.update(hold.anchors(cell.pose(arm)))
        return anchors

    def restart_tracking(self) -> None:
        """Find the rope from scratch in the next frame (after a reset of the cell)."""
        with self.lock:
            self._started = False
            self.holds.clear()

    def step(self, seconds: float) -> None:
        with self.lock:
            self.cell.step(seconds)

    def state(self) -> np.ndarray:
        """(N, 3) the current tracked rope, from a fresh frame."""
        return self.observe().nodes


# --------------------------------------------------------------------------------------------
# Teaching


@dataclass(frozen=True)
class Result:
    """What became of an operator action: ok, the waypoint it concerns, and a sentence."""

    ok: bool
    index: int | None = None
    detail: str = ""


@dataclass
class DraftWaypoint:
    arm: str
    position: np.ndarray  # (3,) metres
    rotation: np.ndarray  # (3, 3)
    gripper: str = "open"


@dataclass
class Draft:
    """A step (or recovery) being taught: task, name, kind, the rope state X_s and the waypoints."""

    task: str
    name: str
    kind: str  # 'step' or 'recovery'
    state: np.ndarray  # (N, 3) metres, recorded when teaching began
    waypoints: list[DraftWaypoint] = field(default_factory=list)
    index: int | None = None  # place among the task's steps (None: last)
    failure: str | None = None  # the failure a recovery answers

    def per_arm(self) -> PerArm:
        """{arm: ((K, 3) positions, (K, 3, 3) rotations, K grippers)} in the taught order."""
        out: PerArm = {}
        for arm in ARMS:
            wps = [w for w in self.waypoints if w.arm == arm]
            P = np.array([w.position for w in wps], dtype=np.float64).reshape(-1, 3)
            R = np.array([w.rotation for w in wps], dtype=np.float64).reshape(-1, 3, 3)
            out[arm] = (P, R, [w.gripper for w in wps])
        return out


def scenario_of(step: Step) -> ropecpd.Scenario:
    """The library's step as a ``ropecpd.Scenario`` (a trajectory per arm that has waypoints)."""
    trajectories = {}
    for arm, (P, R, grippers) in step.waypoints.items():
        if len(P):
            trajectories[arm] = ropecpd.Trajectory(
                ropecpd.Waypoint(arm, p, r, g) for p, r, g in zip(P, R, grippers, strict=True)
            )
    metadata = {} if step.failure is None else {"failure": step.failure}
    return ropecpd.Scenario(step.name, step.state, trajectories, step.kind, step.index, metadata)


class TeachSession:
    """Teach steps and recoveries by lead-through: waypoints drive the arms through the cell's IK."""

    def __init__(self, station: Station, library: Library):
        self.station = station
        self.library = library
        self.draft: Draft | None = None
        self._lock = threading.RLock()

    # ---- starting

    def start_step(self, task: str, name: str, index: int | None = None) -> Draft:
        """Begin teaching step ``name`` of ``task`` from the rope as the camera sees it now."""
        check_name(task, "task name")
        check_name(name, "step name")
        existing = self.library.tasks.get(task)
        if existing is not None and existing.find(name) is not None:
            raise ValueError(f"task {task!r} has a step or recovery named {name!r} already")
        state = self.station.state()
        with self._lock:
            self.draft = Draft(task, name, "step", state, index=index)
            return self.draft

    def start_recovery(self, task: str, failure_id: str, name: str | None = None) -> Draft:
        """Begin teaching a recovery move for a failure. The first move's X_s is the failure's
        rope state; a further move (the failure has a recovery already) starts from the rope as
        the camera sees it now, where the previous moves left it. Each move is saved as a
        recovery scenario of its own, so that repeating re-plans on the rope after every move.
        name: default ``recovery-<failure id>`` (``-<k>`` added for move k >= 2)."""
        failure = self.library.failure(task, failure_id)
        moves = len(failure.recoveries)
        default = f"recovery-{failure_id}" + (f"-{moves + 1}" if moves else "")
        name = check_name(name or default, "recovery name")
        existing = self.library.task(task).find(name)
        if existing is not None:
            raise ValueError(f"task {task!r} has a step or recovery named {name!r} already")
        state = self.station.state() if moves else failure.state.copy()
        with self._lock:
            self.draft = Draft(task, name, "recovery", state, failure=failure_id)
            return self.draft

    def cancel(self) -> None:
        with self._lock:
            self.draft = None

    def _need_draft(self) -> Draft:
        if self.draft is None:
            raise ValueError("no step is being taught: start a step (or a recovery) first")
        return self.draft

    def _waypoint(self, i: int) -> DraftWaypoint:
        d = self._need_draft()
        if not (isinstance(i, int | np.integer) and 0 <= i < len(d.waypoints)):
            raise ValueError(f"no waypoint {i}: the draft has {len(d.waypoints)}")
        return d.waypoints[int(i)]

    # ---- waypoints

    def add_waypoint(
        self,
        arm: str,
        position: np.ndarray | None = None,
        rotation: np.ndarray | None = None,
        gripper: str | None = None,
        *,
        wait: bool = False,
    ) -> Result:
        """Append a waypoint for ``arm``: at the given pose (the arm follows) or at its current
        pose. gripper: default the arm's previous waypoint's (or 'open'). ``wait``: step the cell
        until the arm is there. The gripper acts in the cell once the arm is at the waypoint."""
        if arm not in ARMS:
            raise ValueError(f"unknown arm {arm!r}; expected one of {ARMS}")
        with self._lock:
            d = self._need_draft()
            with self.station.lock:
                here = self.station.cell.pose(arm)
            p = here.position if position is None else ropecpd.task.as_position("position", position)
            r = here.rotation if rotation is None else ropecpd.task.as_rotation("rotation", rotation)
            if gripper is None:
                previous = [w for w in d.waypoints if w.arm == arm]
                gripper = previous[-1].gripper if previous else "open"
            if gripper not in ("open", "closed"):
                raise ValueError(f"gripper must be 'open' or 'closed', got {gripper!r}")
            if position is not None or rotation is not None:
                with self.station.lock:
                    if not self.station.cell.follow(arm, p, r):
                        return Result(
                            False, None, f"{arm} arm: no IK solution at {_fmt(p)}; no waypoint added"
                        )
            d.waypoints.append(DraftWaypoint(arm, np.array(p, float), np.array(r, float), gripper))
            i = len(d.waypoints) - 1
        if wait:
            self.wait_arms()
        return Result(True, i, f"waypoint {i} ({arm}) at {_fmt(p)}; " + self._actuate(i))

    def move_waypoint(self, i: int, position: np.ndarray, rotation: np.ndarray | None = None) -> Result:
        """Move waypoint ``i``; its arm follows there by IK. Refused (the waypoint stays where it
        was, ``ok`` False) when the pose has no IK solution."""
        with self._lock:
            w = self._waypoint(i)
            p = ropecpd.task.as_position("position", position)
            r = w.rotation if rotation is None else ropecpd.task.as_rotation("rotation", rotation)
            with self.station.lock:
                ok = self.station.cell.follow(w.arm, p, r)
            if not ok:
                return Result(
                    False, i, f"{w.arm} arm cannot reach {_fmt(p)} (no IK solution): waypoint {i} stays put"
                )
            w.position, w.rotation = np.array(p, float), np.array(r, float)
            return Result(True, i, f"waypoint {i} ({w.arm}) at {_fmt(p)}")

    def go_to(self, i: int) -> Result:
        """Send waypoint ``i``'s arm to it (to act its gripper there, or after a reorder)."""
        w = self._waypoint(i)
        return self.move_waypoint(i, w.position, w.rotation)

    def set_gripper(self, i: int, gripper: str) -> Result:
        """Open or close the gripper at waypoint ``i``; the cell's gripper acts if the arm is there."""
        if gripper not in ("open", "closed"):
            raise ValueError(f"gripper must be 'open' or 'closed', got {gripper!r}")
        with self._lock:
            self._waypoint(i).gripper = gripper
        return Result(True, i, f"waypoint {i}: gripper {gripper}; " + self._actuate(i))

    def _actuate(self, i: int) -> str:
        w = self._waypoint(i)
        arm = w.arm
        with self.station.lock:
            cell = self.station.cell
            far = float(np.linalg.norm(cell.pose(arm).position - w.position))
            if far > AT_WAYPOINT:
                return f"the {arm} gripper acts when the arm gets there ({far * 100:.0f} cm away)"
            if w.gripper == "closed":
                held = cell.close_gripper(arm)
                return f"{arm} gripper closed, " + ("holding the rope" if held else "holding nothing")
            cell.open_gripper(arm)
            return f"{arm} gripper open"

    def delete_waypoint(self, i: int) -> Result:
        with self._lock:
            w = self._waypoint(i)
            del self._need_draft().waypoints[i]
            return Result(True, None, f"waypoint {i} ({w.arm}) deleted")

    def reorder(self, i: int, j: int) -> Result:
        """Move waypoint ``i`` to place ``j`` (the others shift)."""
        with self._lock:
            d = self._need_draft()
            self._waypoint(i)
            if not (0 <= j < len(d.waypoints)):
                raise ValueError(f"no place {j}: the draft has {len(d.waypoints)} waypoints")
            d.waypoints.insert(j, d.waypoints.pop(i))
            return Result(True, j, f"waypoint {i} is now waypoint {j}")

    def wait_arms(self, timeout: float = 10.0, tick: float = 0.05) -> bool:
        """Step the cell until every arm is within ``AT_WAYPOINT`` of its last waypoint (simulated
        seconds up to ``timeout``); True when they all are. Then act the grippers there."""
        d = self._need_draft()
        goals = {}
        for k, w in enumerate(d.waypoints):
            goals[w.arm] = k
        t = 0.0
        while True:
            with self.station.lock:
                cell = self.station.cell
                far = [
                    k
                    for arm, k in goals.items()
                    if np.linalg.norm(cell.pose(arm).position - d.waypoints[k].position) > AT_WAYPOINT
                ]
                if not far or t >= timeout:
                    break
                cell.step(tick)
            t += tick
        for k in goals.values():
            self._actuate(k)
        return not far

    # ---- saving

    def save(self) -> ropecpd.Scenario:
        """Write the draft to the library (the task's MCAP file) and return it as a Scenario. A
        recovery joins the task's planner at once. Raises ``ValueError`` when there is nothing to
        save or the library refuses (its reason)."""
        with self._lock:
            d = self._need_draft()
            if not d.waypoints:
                raise ValueError("the step has no waypoints: add at least one before saving")
            try:
                if d.kind == "recovery":
                    assert d.failure is not None
                    step = self.library.teach_recovery(
                        d.task, d.failure, d.per_arm(), name=d.name, state=d.state
                    )
                else:
                    step = self.library.teach_step(d.task, d.name, d.state, d.per_arm(), d.index)
            except LibraryError as exc:
                raise ValueError(exc.detail) from None
            self.draft = None
            return scenario_of(step)


# --------------------------------------------------------------------------------------------
# Repeating


@dataclass(frozen=True)
class RepeatPlan:
    """A planner decision ready to run, computed before anything moves.

    plan: the library's decision (step, kind, similarities, needs_recovery, failure id, grid).
    taught / warped: {arm: (K, 3) positions} of the chosen scenario, as taught and warped onto
    the current state. trajectories: the warped waypoints per arm, as the cell runs them (with
    the tool tilted where the arm could not otherwise reach, ``fit_reach``; tilts says how far).
    observation: the frame the decision was made on.
    """

    plan: object  # server.library.Plan
    taught: dict[str, np.ndarray]
    warped: dict[str, np.ndarray]
    trajectories: dict[str, list[CellWaypoint]]
    observation: Observation
    tilts: dict[str, float] = field(default_factory=dict)  # {arm: largest tool tilt, radians}


@dataclass(frozen=True)
class StepReport:
    """status: 'done' (the trajectories ran to their end), 'needs_recovery' (nothing moved),
    'failed' (the cell refused or timed out: outcome says why), 'stopped' (by ``stop``)."""

    status: str
    plan: RepeatPlan
    outcome: Outcome | None = None
    detail: str = ""


MAX_RECOVERY_MOVES = 8
"""Most recovery moves one run of a task makes (twice the moves a scripted recovery teaches): the
planner re-plans after every move, so a rope that a move leaves in its own start state, or two
moves that undo each other, would otherwise be recovered forever. Planning one more is refused
before anything moves and reported as a failure (``too_many_recoveries``)."""


def too_many_recoveries(rp: RepeatPlan, made: int, cap: int = MAX_RECOVERY_MOVES) -> str | None:
    """Why ``rp`` must not run when ``made`` recovery moves ran already in this run (None: it may)."""
    p = rp.plan
    if p.kind != "recovery" or made < cap:
        return None
    return (
        f"the planner chose recovery {p.step!r} after {made} recovery moves in this run "
        f"(at most {cap}): stopped, the rope is not recovering"
    )


GRID_SPACING = 0.06
"""Spacing of the warped grid drawn over the table (the paper's Fig. 10), metres."""


class Repeater:
    """Plan a step from the tracked rope and run its warped trajectory in the cell.

    spacing: the warped trajectory is sampled this densely (metres) and run ``chunk`` samples
    at a time, the rope tracked between chunks (``on_frame`` is called with each observation,
    so a console redraws). chunk None runs each step in one ``cell.execute`` call.
    reach: where the cell would refuse a warped trajectory, tilt the tool so that the arm can
    follow it (``fit_reach``; cells that cannot check a trajectory beforehand are left alone).

    A recovery taught as several moves is followed in its order: after move k of a failure's
    recovery has run, the next decision chooses between move k + 1 and the taught steps, each
    registered onto the rope as it lies now (the moves are taught one from where the previous
    left the rope, and their starts can look alike to the similarity); when none of them reaches
    the threshold, it chooses among every scenario as usual (``following``).
    """

    def __init__(
        self,
        station: Station,
        library: Library,
        *,
        spacing: float = 0.04,
        chunk: int | None = 3,
        on_frame: Callable[[Observation], None] | None = None,
        on_plan: Callable[[RepeatPlan], None] | None = None,
        reach: bool = True,
    ):
        self.station = station
        self.library = library
        self.reach = reach
        self.spacing = spacing
        self.chunk = chunk
        self.on_frame = on_frame
        self.on_plan = on_plan
        self._stop = threading.Event()
        self.after: str | None = None  # the recovery move that ran last (None: no recovery under way)
        self.recovery_moves = 0
        """Recovery moves run (or tried) since :meth:`begin`; see :meth:`capped`."""

    def stop(self) -> None:
        """Ask a running step or task to stop (between chunks; the arms stop where they are)."""
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    def begin(self) -> None:
        """Start a new run of a task: no recovery under way, no recovery moves counted."""
        self._stop.clear()
        self.after = None
        self.recovery_moves = 0

    def capped(self, rp: RepeatPlan) -> str | None:
        """Why ``rp`` must not run: a recovery move after ``MAX_RECOVERY_MOVES`` of them in this
        run (None: it may run)."""
        return too_many_recoveries(rp, self.recovery_moves)

    def plan(self, task: str) -> RepeatPlan:
        """The decision for the rope as the camera sees it now; a failure is recorded when it
        needs a recovery. Raises ``ValueError`` (the library's reason) e.g. for a task without steps."""
        obs = self.station.observe()
        cell = self.station.cell
        table = cell.table if isinstance(cell, TableCell) else TABLE
        kw = {"cloud": obs.cloud.points, "grid": (*table.corners(), GRID_SPACING)}
        try:
            plan = None
            among = self.following(task)
            if among is not None:
                plan = self.library.plan(task, obs.nodes, record_failure=False, among=among, **kw)
            if plan is None or plan.needs_recovery:
                plan = self.library.plan(task, obs.nodes, **kw)
        except LibraryError as exc:
            raise ValueError(exc.detail) from None
        chosen = self.library.task(task).find(plan.step)
        taught = {a: np.asarray(w[0]) for a, w in (chosen.waypoints.items() if chosen else ()) if len(w[0])}
        warped = {a: np.asarray(w[0]) for a, w in plan.waypoints.items() if len(w[0])}
        trajectories = {}
        for arm, (P, R, g) in plan.waypoints.items():
            if len(P):
                tr = ropecpd.Trajectory.from_poses(arm, P, R, g)
                s = tr.sample(spacing=self.spacing)
                trajectories[arm] = [
                    CellWaypoint(s.positions[k], s.rotations[k], s.grippers[k]) for k in range(len(s))
                ]
        tilts: dict[str, float] = {}
        if self.reach:
            with self.station.lock:
                for arm in list(trajectories):
                    trajectories[arm], tilts[arm] = fit_reach(self.station.cell, arm, trajectories[arm])
        rp = RepeatPlan(plan, taught, warped, trajectories, obs, tilts)
        if self.on_plan is not None:
            self.on_plan(rp)
        return rp

    def following(self, task: str) -> list[str] | None:
        """The scenarios the next decision chooses from while a recovery is under way: the
        task's taught steps and the move after the one that ran last, if it has one (None: no
        recovery under way, every scenario)."""
        t = self.library.task(task)
        last = t.find(self.after) if self.after is not None else None
        if last is None or last.kind != "recovery":
            return None
        failure = t.failures.get(last.failure or "")
        moves = failure.recoveries if failure is not None else []
        after = moves[moves.index(last.name) + 1 :][:1] if last.name in moves else []
        return [s.name for s in t.steps] + after

    def execute(self, rp: RepeatPlan, timeout: float = 60.0) -> StepReport:
        """Run the plan's warped trajectories (refused when the plan needs a recovery)."""
        if rp.plan.needs_recovery:
            return StepReport("needs_recovery", rp, None, _needs(rp))
        self.recovery_moves += rp.plan.kind == "recovery"
        trs = rp.trajectories
        size = max(len(v) for v in trs.values())
        pieces = 1 if self.chunk is None else max(1, int(np.ceil(size / self.chunk)))
        started = time.monotonic()
        outcome: Outcome | None = None
        for j in range(pieces):
            if self._stop.is_set():
                return StepReport("stopped", rp, outcome, f"stopped after {j} of {pieces} parts")
            part = {}
            for arm, wps in trs.items():
                a, b = round(j * len(wps) / pieces), round((j + 1) * len(wps) / pieces)
                if b > a:
                    part[arm] = wps[a:b]
            with self.station.lock:
                outcome = self.station.cell.execute(part, timeout=timeout)
            if self.on_frame is not None or j == pieces - 1:
                obs = self.station.observe()
                if self.on_frame is not None:
                    self.on_frame(obs)
            if not outcome.ok:
                return StepReport("failed", rp, outcome, outcome.detail)
        took = time.monotonic() - started
        self.after = rp.plan.step if rp.plan.kind == "recovery" else None
        return StepReport("done", rp, outcome, f"{rp.plan.step} done in {took:.1f} s")

    def run_step(self, task: str) -> StepReport:
        """Plan one step and run it (nothing moves when it needs a recovery)."""
        self._stop.clear()
        return self.execute(self.plan(task))

    def run_task(self, task: str, max_steps: int | None = None) -> list[StepReport]:
        """Step after step until the task's last taught step has run; stops early at a failure,
        a needed recovery, ``stop``, or a recovery move beyond ``MAX_RECOVERY_MOVES`` (reported
        'failed', nothing moved). max_steps: decisions at most (default 2 x steps + 2, plus the
        recovery moves allowed)."""
        self.begin()
        steps = self.library.task(task).steps
        last = steps[-1].name if steps else None
        limit = max_steps if max_steps is not None else 2 * len(steps) + 2 + MAX_RECOVERY_MOVES
        reports: list[StepReport] = []
        for _ in range(limit):
            if self._stop.is_set():
                break
            rp = self.plan(task)
            capped = self.capped(rp)
            report = StepReport("failed", rp, None, capped) if capped else self.execute(rp)
            reports.append(report)
            if report.status != "done" or report.plan.plan.step == last:
                break
        return reports


def _needs(rp: RepeatPlan) -> str:
    p = rp.plan
    return (
        f"best match {p.step!r} at {p.similarity:.0%} is below the {p.threshold:.0%} threshold: "
        "teach a recovery"
    )


def _fmt(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:+.3f}" for v in p) + ") m"


def tool_down(arm: str) -> np.ndarray:
    """A tool rotation pointing straight down, the fingers across the arm's reach (for scripts)."""
    yaw = -np.pi / 2 if arm == "left" else np.pi / 2
    return (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)).as_matrix()


# --------------------------------------------------------------------------------------------
# Reach: tilting the tool where the arm cannot hold it straight down

TILTS = np.deg2rad([10.0, 20.0, 30.0, 40.0])
"""Tool tilts tried at a pose the arm cannot reach as warped, radians (towards and away from
the arm's base)."""
TILT_RATE = np.deg2rad(1.0) / 0.01
"""How fast the tilt is brought in and taken out again along the path's horizontal length,
radians per metre (1 degree per cm: a 30 degree tilt over 30 cm)."""
JOINT_MARGIN = 0.1
"""A pose counts as comfortably reachable when IK solves it with every joint at least this far
from its limits, radians (a joint at its limit leaves no room for the path to it)."""


def tilted(rotation: np.ndarray, position: np.ndarray, base: np.ndarray, angle: float) -> np.ndarray:
    """``rotation`` (3, 3) turned by ``angle`` about the horizontal axis across the line from the
    arm's ``base`` (3,) to ``position`` (3,): positive tips the tool's tip back towards the base
    (the wrist moves outwards: reach near the base), negative away from it (far reach)."""
    d = np.asarray(position, float)[:2] - np.asarray(base, float)[:2]
    d /= max(float(np.linalg.norm(d)), 1e-9)
    axis = np.array([-d[1], d[0], 0.0])
    return Rotation.from_rotvec(axis * angle).as_matrix() @ rotation


def _needed_tilt(
    kin: object,
    position: np.ndarray,
    rotation: np.ndarray,
    base: np.ndarray,
    q0: np.ndarray | None,
    side: float = 1.0,
) -> tuple[float, np.ndarray | None]:
    """The smallest tilt (0 first, then ``TILTS`` either way, the sign of ``side`` first) at which
    the pose is comfortably reachable, and its joint angles; (0, None) when none is."""
    lower, upper = kin.lower + JOINT_MARGIN, kin.upper - JOINT_MARGIN  # type: ignore[attr-defined]
    first = 1.0 if side >= 0 else -1.0
    for angle in (0.0, *[s * a for a in TILTS for s in (first, -first)]):
        R = tilted(rotation, position, base, angle) if angle else rotation
        sol = kin.ik(position, R, q0=q0, restarts=2)  # type: ignore[attr-defined]
        if sol.success and np.all(sol.q >= lower) and np.all(sol.q <= upper):
            return angle, sol.q
    return 0.0, None


def fit_reach(cell: Cell, arm: str, waypoints: list[CellWaypoint]) -> tuple[list[CellWaypoint], float]:
    """The waypoints as the cell will run them: unchanged when the cell accepts them from where
    the arm is; otherwise with the tool tilted where the arm cannot hold it as warped.

    A trajectory carried onto a new rope can come down on the rope close to an arm's base (the
    elbow then folds against its limit, and the path to the pose needs joint speeds beyond the
    limits) or at the edge of its reach. A gripper grasping a rope needs its tip at the rope and
    its fingers across it, not to point straight down, so the tool is tipped about the horizontal
    axis across the line from the base: back towards the base near it, away from it far out.
    Each waypoint gets the smallest tilt in ``TILTS`` at which IK solves it with every joint
    ``JOINT_MARGIN`` from its limits; the tilts are then spread along the path's horizontal length
    at ``TILT_RATE`` (so they come and go smoothly, and a grasp's way down and up keep the
    grasp's tilt), and the cell checks the result; if it still refuses, every tilt grows by one
    step; then the whole trajectory is tilted alike, by each of ``TILTS`` either way, until the
    cell accepts one. Returns the waypoints and the largest tilt, radians (0: unchanged, also
    when nothing helps: the cell then refuses the trajectory as warped).

    Needs a cell that checks a trajectory beforehand (``check``) and has kinematics
    (``kinematics``), as ``app.sim.SimCell``; any other cell gets the waypoints back unchanged.
    """
    check = getattr(cell, "check", None)
    kinematics = getattr(cell, "kinematics", None)
    if check is None or kinematics is None or not waypoints:
        return waypoints, 0.0
    bad, _ = check(arm, waypoints)
    if bad is None:
        return waypoints, 0.0
    kin = kinematics(arm)
    base = np.asarray(kin.base, float)[:3, 3]
    need = np.zeros(len(waypoints))
    q: np.ndarray | None = np.asarray(cell.joints(arm).positions, float)
    side = 1.0
    for k, w in enumerate(waypoints):  # keep to one side along the path where either side works
        need[k], sol = _needed_tilt(kin, w.position, w.rotation, base, q, side)
        if sol is not None:
            q = sol
        if need[k]:
            side = float(np.sign(need[k]))
    xy = np.array([w.position[:2] for w in waypoints])
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(xy, axis=0), axis=1))])
    gap = np.abs(s[:, None] - s[None, :])
    step = float(TILTS[1] - TILTS[0])
    profiles = []
    if np.any(need):
        for extra in (0.0, step):
            grown = np.where(need > 0, need + extra, np.where(need < 0, need - extra, 0.0))
            up = np.max(np.clip(grown, 0.0, None)[None, :] - TILT_RATE * gap, axis=1).clip(0.0, None)
            down = np.max(np.clip(-grown, 0.0, None)[None, :] - TILT_RATE * gap, axis=1).clip(0.0, None)
            profiles.append(np.where(up >= down, up, -down))  # the stronger side wins where both reach
    # then the whole trajectory tilted alike, the smaller tilts first
    profiles += [np.full(len(waypoints), sign * a) for a in TILTS for sign in (1.0, -1.0)]
    for angles in profiles:
        out = [
            CellWaypoint(w.position, tilted(w.rotation, w.position, base, a) if a else w.rotation, w.gripper)
            for w, a in zip(waypoints, angles, strict=True)
        ]
        if check(arm, out)[0] is None:
            return out, float(np.max(np.abs(angles)))
    return waypoints, 0.0
