"""Teaching by lead-through, as state: what the console does, without viser or a browser.

Usable from a script or a test as well as from the console::

    station = Station(cell)                       # the cell, a tracker on its camera, one lock
    obs = station.observe()                       # fresh cloud -> tracked nodes (never ground truth)

    teach = TeachSession(station, library)        # library: server.library.Library
    teach.start_step("lay-flat", "push-left")     # records the rope state X_s from the camera
    r = teach.add_waypoint("left")                # at the arm's current pose; r.index, r.ok
    r = teach.move_waypoint(0, position, rotation)  # the arm follows by IK; r.ok False: no IK
    teach.wait_arms()                             # step the cell until the arms are there
    r = teach.set_gripper(0, "closed")            # actuated in the cell when the arm is there
    r = teach.set_wait(3)                         # waypoint 3 waits for the other arm (a Sync)
    teach.delete_waypoint(1); teach.reorder(0, 2)
    scenario = teach.save()                       # ropecpd.Scenario, written to the library file

    repeat = Repeater(station, library)           # the one task loop (app.loop)
    reports = repeat.run_task("lay-flat")         # one report per decision: .status, .step

    teach.start_recovery("lay-flat", failure_id)  # the failure's state becomes X_s
    ...; teach.save()                             # kind 'recovery'; joins the planner at once

Waypoints of both arms live in one ordered list (the order the operator made them); ``save``
splits it per arm, keeping that order, and turns each waypoint marked to wait into a
``ropecpd.Sync`` on the other arm's latest waypoint before it. Poses are world frame, metres;
rotations 3x3 matrices (world from tool). Every call that can fail for operator reasons returns a
:class:`Result` with a sentence saying why; programming errors (bad index, unknown arm) raise
``ValueError``. Everything touching the cell holds ``station.lock``, so a console's drawing
thread and its callbacks can share one station.

``Station``, ``Observation``, ``Repeater``, ``RepeatPlan``, ``StepReport``, ``MAX_RECOVERY_MOVES``
and ``MAX_RUNS_IN_A_ROW`` are importable from here too (their homes: ``app.station``, ``app.loop``).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field, replace

import numpy as np
from scipy.spatial.transform import Rotation

import ropecpd
from app.cell import ARMS, LimitedCell, RestingCell
from app.loop import (
    AT_WAYPOINT,
    MAX_RECOVERY_MOVES,
    MAX_RUNS_IN_A_ROW,
    Repeater,
    RepeatPlan,
    StepReport,
    clear_view,
)
from app.station import Hold, Observation, Station
from server.library import TRACKERS, Library, LibraryError
from server.security import check_name

__all__ = [
    "AT_WAYPOINT",
    "MAX_RECOVERY_MOVES",
    "MAX_RUNS_IN_A_ROW",
    "Draft",
    "Hold",
    "Observation",
    "Repeater",
    "RepeatPlan",
    "Result",
    "Station",
    "StepReport",
    "TeachSession",
    "tool_down",
]


@dataclass(frozen=True)
class Result:
    """What became of an operator action: ok, the waypoint it concerns, and a sentence."""

    ok: bool
    index: int | None = None
    detail: str = ""


@dataclass
class Draft:
    """A step (or recovery) being taught: task, name, kind, the rope state X_s (N, 3) metres,
    recorded when teaching began, and the waypoints of both arms in the order they were made.

    waits[i]: waypoint i waits for the other arm's latest waypoint before it (:meth:`awaited`).
    index: place among the task's steps (None: last). failure: the failure a recovery answers.
    """

    task: str
    name: str
    kind: str  # 'step' or 'recovery'
    state: np.ndarray
    waypoints: list[ropecpd.Waypoint] = field(default_factory=list)
    waits: list[bool] = field(default_factory=list)
    index: int | None = None
    failure: str | None = None
    undone: list[tuple[tuple[ropecpd.Waypoint, ...], tuple[bool, ...]]] = field(default_factory=list)
    redone: list[tuple[tuple[ropecpd.Waypoint, ...], tuple[bool, ...]]] = field(default_factory=list)

    def snapshot(self) -> tuple[tuple[ropecpd.Waypoint, ...], tuple[bool, ...]]:
        return tuple(self.waypoints), tuple(self.waits)

    def restore(self, snap: tuple[tuple[ropecpd.Waypoint, ...], tuple[bool, ...]]) -> int | None:
        """Put the waypoints back as ``snap`` has them; returns the first place that changed."""
        old = self.waypoints
        self.waypoints, self.waits = list(snap[0]), list(snap[1])
        return next(
            (
                i
                for i in range(max(len(old), len(self.waypoints)))
                if i >= len(old) or i >= len(self.waypoints) or old[i] != self.waypoints[i]
            ),
            None,
        )

    def insert(self, i: int, waypoint: ropecpd.Waypoint, wait: bool = False) -> int:
        """Put a waypoint at place ``i``; returns ``i``."""
        self.waypoints.insert(i, waypoint)
        self.waits.insert(i, wait)
        return i

    def remove(self, i: int) -> tuple[ropecpd.Waypoint, bool]:
        """Take waypoint ``i`` out; returns it and whether it waited."""
        return self.waypoints.pop(i), self.waits.pop(i)

    def awaited(self, i: int) -> int | None:
        """The waypoint (its place in the list) that waypoint ``i`` would wait for: the other
        arm's latest one before it (None: the other arm has none before it)."""
        arm = self.waypoints[i].arm
        return next((j for j in range(i - 1, -1, -1) if self.waypoints[j].arm != arm), None)

    def _own(self, i: int) -> int:
        """Waypoint ``i``'s index among its own arm's waypoints."""
        arm = self.waypoints[i].arm
        return sum(w.arm == arm for w in self.waypoints[:i])

    def trajectories(self) -> dict[str, ropecpd.Trajectory]:
        """{arm: ropecpd.Trajectory} of the arms with waypoints, in the taught order."""
        out = {}
        for arm in ARMS:
            wps = [w for w in self.waypoints if w.arm == arm]
            if wps:
                out[arm] = ropecpd.Trajectory(wps)
        return out

    def syncs(self) -> tuple[ropecpd.Sync, ...]:
        """The waits as ``ropecpd.Sync`` (indices of each arm's own waypoints)."""
        out = []
        for i, wait in enumerate(self.waits):
            j = self.awaited(i) if wait else None
            if j is not None:
                out.append(
                    ropecpd.Sync(self.waypoints[i].arm, self._own(i), self.waypoints[j].arm, self._own(j))
                )
        return tuple(out)


class TeachSession:
    """Teach steps and recoveries by lead-through: waypoints drive the arms through the cell's IK."""

    def __init__(self, station: Station, library: Library):
        self.station = station
        self.library = library
        self.draft: Draft | None = None
        self._lock = threading.RLock()
        self._editing: int | None = None  # the waypoint a drag is moving (one undo step for it)

    # ---- starting

    def start_step(self, task: str, name: str, index: int | None = None) -> Draft:
        """Begin teaching step ``name`` of ``task`` from the rope as the camera sees it now."""
        check_name(task, "task name")
        check_name(name, "step name")
        existing = self.library.tasks.get(task)
        if existing is not None and existing.find(name) is not None:
            raise ValueError(f"task {task!r} has a step or recovery named {name!r} already")
        if existing is not None:
            self.station.configure(TRACKERS[existing.tracker])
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

    def recovery_check(self) -> str:
        """Why the recovery being taught may not be saved ("" when it may): with the arms out of
        the camera's view (an arm holding the rope stays), the rope as tracked now must be at
        least ``RECOVERY_GAIN`` more similar to a taught step than the failure's rope, or reach
        the task's threshold."""
        d = self._need_draft()
        task = self.library.task(d.task)
        steps = [s.name for s in task.steps]
        if not steps:
            return ""
        failure = self.library.failure(d.task, d.failure or "")
        clear_view(self.station)
        planner = task.planner()
        before = planner.similarities(failure.state)
        after = planner.similarities(self.station.state())
        b = max(before[n] for n in steps)
        best = max(steps, key=lambda n: after[n])
        a = after[best]
        if a >= task.threshold or a >= b + RECOVERY_GAIN:
            return ""
        return (
            f"this recovery leaves the rope {a:.0%} like the nearest taught step ({best!r}), "
            f"from {b:.0%} at the failure: a recovery must raise that by {RECOVERY_GAIN:.0%} or reach "
            f"{task.threshold:.0%}. Add moves that bring the rope towards a taught step, or cancel"
        )

    def cancel(self) -> None:
        with self._lock:
            self.draft = None

    def _need_draft(self) -> Draft:
        if self.draft is None:
            raise ValueError("no step is being taught: start a step (or a recovery) first")
        return self.draft

    def _waypoint(self, i: int) -> ropecpd.Waypoint:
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
                cell = self.station.cell
                here = cell.pose(arm)
                if isinstance(cell, RestingCell) and cell.parked(arm):  # back to work from its park
                    here = cell.rest_pose(arm)  # where it goes, not the park it leaves
                    cell.follow(arm, here.position, here.rotation)
            p = here.position if position is None else ropecpd.task.as_position("position", position)
            r = here.rotation if rotation is None else ropecpd.task.as_rotation("rotation", rotation)
            if gripper is None:
                previous = [w for w in d.waypoints if w.arm == arm]
                gripper = previous[-1].gripper if previous else "open"
            if gripper not in ("open", "closed"):
                raise ValueError(f"gripper must be 'open' or 'closed', got {gripper!r}")
            if position is not None or rotation is not None:
                refused = self.refusal(arm, p, r, gripper)
                if refused:
                    return Result(False, None, f"{refused}; no waypoint added")
                with self.station.lock:
                    if not self.station.cell.follow(arm, p, r):
                        return Result(
                            False, None, f"{arm} arm: no IK solution at {_fmt(p)}; no waypoint added"
                        )
            self._remember()
            i = d.insert(len(d.waypoints), ropecpd.Waypoint(arm, p, r, gripper))
        if wait:
            self.wait_arms()
        return Result(True, i, f"waypoint {i} ({arm}) at {_fmt(p)}; " + self._actuate(i))

    def move_waypoint(self, i: int, position: np.ndarray, rotation: np.ndarray | None = None) -> Result:
        """Move waypoint ``i``; its arm follows there by IK. Refused (the waypoint stays where it
        was, ``ok`` False) when the way there breaks a workspace limit or the pose has no IK
        solution."""
        with self._lock:
            w = self._waypoint(i)
            p = ropecpd.task.as_position("position", position)
            r = w.rotation if rotation is None else ropecpd.task.as_rotation("rotation", rotation)
            refused = self.refusal(w.arm, p, r, w.gripper)
            if refused:
                return Result(False, i, f"{refused}: waypoint {i} stays put")
            with self.station.lock:
                ok = self.station.cell.follow(w.arm, p, r)
            if not ok:
                return Result(
                    False, i, f"{w.arm} arm cannot reach {_fmt(p)} (no IK solution): waypoint {i} stays put"
                )
            if self._editing != i:  # the moves of one drag are one step to undo
                self._remember()
                self._editing = i
            self._need_draft().waypoints[i] = replace(w, position=p, rotation=r)
            return Result(True, i, f"waypoint {i} ({w.arm}) at {_fmt(p)}")

    def refusal(self, arm: str, position: np.ndarray, rotation: np.ndarray, gripper: str) -> str:
        """Why the arm may not move from where it is to this pose ("" when it may): the workspace
        limits of the cell over the whole way there (``app.cell.LimitedCell``; a cell that cannot
        check says nothing)."""
        cell = self.station.cell
        if not isinstance(cell, LimitedCell):
            return ""
        with self.station.lock:
            found = cell.check_motion({arm: [ropecpd.Waypoint(arm, position, rotation, gripper)]})
        return "" if found is None else found.detail

    def go_to(self, i: int) -> Result:
        """Send waypoint ``i``'s arm to it (to act its gripper there, or after a reorder)."""
        w = self._waypoint(i)
        return self.move_waypoint(i, w.position, w.rotation)

    def set_gripper(self, i: int, gripper: str) -> Result:
        """Open or close the gripper at waypoint ``i``; the cell's gripper acts if the arm is there."""
        if gripper not in ("open", "closed"):
            raise ValueError(f"gripper must be 'open' or 'closed', got {gripper!r}")
        with self._lock:
            w = self._waypoint(i)
            self._remember()
            self._need_draft().waypoints[i] = replace(w, gripper=gripper)
        return Result(True, i, f"waypoint {i}: gripper {gripper}; " + self._actuate(i))

    def set_wait(self, i: int, wait: bool = True) -> Result:
        """Two arms in time: waypoint ``i`` waits (or no longer waits) for the other arm. The arm
        then starts towards it only once the other arm has reached its latest waypoint taught
        before waypoint ``i`` (``ropecpd.Sync``), when the step is repeated. Refused when the
        other arm has no waypoint before it."""
        with self._lock:
            d = self._need_draft()
            w = self._waypoint(i)
            if wait and d.awaited(i) is None:
                other = "right" if w.arm == "left" else "left"
                return Result(False, i, f"the {other} arm has no waypoint before waypoint {i} to wait for")
            self._remember()
            d.waits[i] = bool(wait)
            if not wait:
                return Result(True, i, f"waypoint {i} ({w.arm}) no longer waits")
            j = d.awaited(i)
            return Result(True, i, f"waypoint {i} ({w.arm}) waits for waypoint {j} ({d.waypoints[j].arm})")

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
            self._remember()
            self._need_draft().remove(i)
            return Result(True, None, f"waypoint {i} ({w.arm}) deleted")

    def reorder(self, i: int, j: int) -> Result:
        """Move waypoint ``i`` to place ``j`` (the others shift)."""
        with self._lock:
            d = self._need_draft()
            self._waypoint(i)
            if not (0 <= j < len(d.waypoints)):
                raise ValueError(f"no place {j}: the draft has {len(d.waypoints)} waypoints")
            self._remember()
            d.insert(j, *d.remove(i))
            return Result(True, j, f"waypoint {i} is now waypoint {j}")

    # ---- undo

    def _remember(self) -> None:
        """Keep the waypoints as they are now, before an edit (a new edit forgets what was undone)."""
        d = self._need_draft()
        d.undone.append(d.snapshot())
        d.redone.clear()
        self._editing = None

    def end_edit(self) -> None:
        """A drag of a waypoint has ended: its next move is a new step to undo."""
        with self._lock:
            self._editing = None

    def undo(self) -> Result:
        """Take back the last edit of the draft's waypoints (added, moved, gripper, wait, deleted,
        reordered); the arm of the waypoint it concerns follows back to it."""
        return self._step_back(redo=False)

    def redo(self) -> Result:
        """Do again the last edit taken back by ``undo``."""
        return self._step_back(redo=True)

    def _step_back(self, redo: bool) -> Result:
        with self._lock:
            d = self._need_draft()
            source, target = (d.redone, d.undone) if redo else (d.undone, d.redone)
            what = "redo" if redo else "undo"
            if not source:
                return Result(False, None, f"nothing to {what}")
            target.append(d.snapshot())
            i = d.restore(source.pop())
            self._editing = None
        if i is not None and i < len(d.waypoints):
            w = d.waypoints[i]
            with self.station.lock:
                self.station.cell.follow(w.arm, w.position, w.rotation)
            return Result(True, i, f"{what}: waypoint {i} ({w.arm}) at {_fmt(w.position)}")
        return Result(True, None, f"{what}: {len(d.waypoints)} waypoint(s)")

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
        recovery joins the task's planner at once, if it teaches something (``recovery_check``).
        Raises ``ValueError`` when there is nothing to save, the recovery does not help, or the
        library refuses (its reason); the draft stays."""
        with self._lock:
            d = self._need_draft()
            if not d.waypoints:
                raise ValueError("the step has no waypoints: add at least one before saving")
            if d.kind == "recovery":
                why = self.recovery_check()
                if why:
                    raise ValueError(why)
            trajectories, syncs = d.trajectories(), d.syncs()
            try:
                if d.kind == "recovery":
                    assert d.failure is not None
                    step = self.library.teach_recovery(
                        d.task, d.failure, trajectories, name=d.name, state=d.state, syncs=syncs
                    )
                else:
                    step = self.library.teach_step(
                        d.task, d.name, d.state, trajectories, d.index, syncs=syncs
                    )
            except LibraryError as exc:
                raise ValueError(exc.detail) from None
            self.draft = None
            return step


RECOVERY_GAIN = 0.05
"""A recovery is kept only when, after it ran, the rope is at least this much more similar to a
taught step than it was at the failure (or reaches the planner's threshold): a recovery that
leaves the rope as it was would be chosen again and again on a repeat (seen: one waypoint in the
air, no grasp, run 8 times until the cap)."""


def _fmt(p: np.ndarray) -> str:
    return "(" + ", ".join(f"{v:+.3f}" for v in p) + ") m"


def tool_down(arm: str) -> np.ndarray:
    """A tool rotation pointing straight down, the fingers across the arm's reach (for scripts)."""
    yaw = -np.pi / 2 if arm == "left" else np.pi / 2
    return (Rotation.from_euler("z", yaw) * Rotation.from_euler("x", np.pi)).as_matrix()
