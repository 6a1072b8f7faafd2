"""The robot cell as the console, the service and end-to-end runs see it.

A cell has two arms (``"left"``, ``"right"``) with parallel grippers, a depth camera that gives a
world-frame point cloud, and a clock. ``app.sim.SimCell`` implements it with pybullet; a driver
for real robots can implement the same protocol without touching its users.

Beyond :class:`Cell`, a cell may offer more, each as a Protocol of its own that its users test
with ``isinstance`` (never by probing attributes), and do without where the cell lacks it:

* what helps track its rope (``app.teaching.Station``): the depth image each cloud came from
  (:class:`DepthCell`), the tool pose at which a gripper closed on what it holds
  (:class:`GraspCell`), and the rope's and the camera's geometry (:class:`HintedCell`, giving
  :class:`TrackingHints`);
* what lets a motion be checked or drawn before it runs: each arm's kinematics
  (:class:`KinematicCell`, giving :class:`Kinematics`), a check of a waypoint list against
  everything ``execute`` would refuse (:class:`CheckingCell`), a check of a whole two-arm motion
  against the workspace limits (:class:`LimitedCell`, giving a :class:`Refusal`), and the table
  (:class:`TableCell`, giving :class:`Table`);
* where each arm waits out of the camera's view and of the other arm's way (:class:`RestingCell`);
* what shows the cell to people: the colour image each cloud came from (:class:`ImageCell`,
  giving a :class:`CameraImage`);
* resources to let go of (:class:`ClosableCell`).

Conventions: world frame, metres, z up; rotations are 3x3 matrices (world from tool); the tool
frame is the grasp point between the fingertips, z along the approach direction.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Mapping, Sequence
from contextlib import AbstractContextManager
from dataclasses import dataclass, field
from typing import Literal, Protocol, runtime_checkable

import numpy as np
import numpy.typing as npt

from ropecpd.checks import non_negative, positive
from ropecpd.task import Sync, Waypoint  # the one waypoint and sync of the project
from ropecpd.tracker import DepthImage

Arm = Literal["left", "right"]
ARMS: tuple[Arm, Arm] = ("left", "right")
Gripper = Literal["open", "closed"]
Status = Literal["reached", "ik_failed", "timed_out", "stopped"]

FloatArray = npt.NDArray[np.float64]


def _pose_arrays(position: npt.ArrayLike, rotation: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
    p = np.array(position, dtype=np.float64)
    r = np.array(rotation, dtype=np.float64)
    if p.shape != (3,) or r.shape != (3, 3):
        raise ValueError(f"position must be (3,) and rotation (3, 3), got {p.shape} and {r.shape}")
    if not (np.all(np.isfinite(p)) and np.all(np.isfinite(r))):
        raise ValueError("pose contains NaN or inf")
    p.flags.writeable = False
    r.flags.writeable = False
    return p, r


@dataclass(frozen=True)
class Pose:
    """A tool pose: position (3,) metres and rotation (3, 3) matrix, world frame."""

    position: FloatArray
    rotation: FloatArray

    def __post_init__(self) -> None:
        p, r = _pose_arrays(self.position, self.rotation)
        object.__setattr__(self, "position", p)
        object.__setattr__(self, "rotation", r)


@dataclass(frozen=True)
class GraspEvent:
    """A gripper event during execution: which arm, at which waypoint, and what it did."""

    arm: Arm
    waypoint: int
    gripper: Gripper
    grasped: bool
    time: float


@dataclass(frozen=True)
class Outcome:
    """What became of ``Cell.execute``.

    status: ``reached`` (every arm reached its last waypoint), ``ik_failed`` (some waypoint or
    interpolated pose has no IK solution; nothing moved), ``timed_out`` (an arm did not reach
    its last waypoint in time, for example when blocked), or ``stopped`` (asked to stop: the arms
    hold where they were).
    detail: a sentence for the operator. arm / waypoint: where it failed, when it did.
    events: the gripper events that happened, in order. duration: simulated seconds spent.
    """

    status: Status
    detail: str = ""
    arm: Arm | None = None
    waypoint: int | None = None
    events: tuple[GraspEvent, ...] = ()
    duration: float = 0.0

    @property
    def ok(self) -> bool:
        return self.status == "reached"


@dataclass(frozen=True)
class Cloud:
    """A camera frame turned into world points.

    points: (M, 3) float64, metres, world frame. colours: (M, 3) uint8 RGB or None.
    time: the cell's clock when it was taken, seconds.
    """

    points: FloatArray
    colours: npt.NDArray[np.uint8] | None = None
    time: float = 0.0


@dataclass(frozen=True)
class JointState:
    """Joint positions (radians) and velocities (rad/s) of an arm's 7 joints, and the finger
    opening (metres, the gap between the fingers)."""

    positions: FloatArray
    velocities: FloatArray
    gripper_width: float = 0.0
    names: tuple[str, ...] = field(default=())


Trajectories = Mapping[Arm, Sequence[Waypoint]]
"""Per arm, the ``ropecpd.Waypoint`` list to run (each waypoint's ``arm`` is its key)."""


@runtime_checkable
class Cell(Protocol):
    """Two arms, their grippers, a camera and a clock."""

    @property
    def arms(self) -> tuple[Arm, ...]:
        """The arm names, ``("left", "right")``."""
        ...

    @property
    def time(self) -> float:
        """Cell clock, seconds since the last reset."""
        ...

    def reset(self, seed: int = 0, shape: str = "random") -> None:
        """Start over: arms at home, grippers open, a new rope of the given shape (a simulated
        cell understands ``straight``, ``bent``, ``s``, ``random``), placed from ``seed``."""
        ...

    def step(self, seconds: float) -> None:
        """Advance the cell by ``seconds`` (arms follow their targets meanwhile)."""
        ...

    def pose(self, arm: Arm) -> Pose:
        """The arm's current tool pose."""
        ...

    def joints(self, arm: Arm) -> JointState:
        """The arm's current joint state."""
        ...

    def follow(self, arm: Arm, position: npt.ArrayLike, rotation: npt.ArrayLike) -> bool:
        """Lead-through: make ``arm`` move smoothly, within its velocity limits, towards the tool
        pose (position (3,) m, rotation (3, 3)) as time advances. Returns False and keeps the old
        target when the pose has no IK solution."""
        ...

    def execute(
        self,
        trajectories: Trajectories,
        timeout: float = 60.0,
        syncs: Sequence[Sync] = (),
        stop: threading.Event | None = None,
        on_tick: Callable[[], None] | None = None,
        tick_every: float = 0.1,
    ) -> Outcome:
        """Run a waypoint trajectory per arm, interpolating positions linearly and rotations by
        slerp, with gripper events at their waypoints. The arms run at once, each on its own
        time, except where ``syncs`` make one wait for the other (``ropecpd.Sync``: indices into
        these lists). Returns when done, or within a control step of ``stop`` being set (from any
        thread; the arms then hold where they are). ``on_tick`` is called every ``tick_every``
        seconds of the cell's clock while the motion runs, in the caller's thread (to track the
        rope and draw it meanwhile)."""
        ...

    def close_gripper(self, arm: Arm) -> bool:
        """Close the gripper; True when it holds something."""
        ...

    def open_gripper(self, arm: Arm) -> None:
        """Open the gripper, releasing what it holds."""
        ...

    def holding(self, arm: Arm) -> bool:
        """Whether the arm's gripper holds something."""
        ...

    def cloud(self, target: int | None = 200) -> Cloud:
        """The camera's rope cloud in the world frame, downsampled to about ``target`` points
        (None: every segmented point)."""
        ...

    def ground_truth(self) -> FloatArray | None:
        """(50, 3) rope node positions from the simulator, metres, ordered end to end; None
        where the cell has no ground truth (a real cell)."""
        ...


@dataclass(frozen=True)
class TrackingHints:
    """What a cell knows of its rope and camera that a tracker can use.

    nodes: nodes of the rope state (``ground_truth`` where the cell has it). radius: the rope's
    radius, metres (None: unknown). end_inset: how far the rope goes on past each end node, in
    node spacings (0: the end nodes are the rope's ends; 0.5: the nodes are the centres of
    ``nodes`` equal pieces of the rope), as ``ropecpd.TrackerConfig.end_inset``. camera: (3,)
    the camera's centre, world frame, metres (None: unknown).
    """

    nodes: int = 50
    radius: float | None = None
    end_inset: float = 0.0
    camera: tuple[float, float, float] | None = None

    def __post_init__(self) -> None:
        if isinstance(self.nodes, bool) or int(self.nodes) != self.nodes or self.nodes < 3:
            raise ValueError(f"nodes must be an integer >= 3, got {self.nodes!r}")
        if self.radius is not None:
            positive("radius", self.radius)
        non_negative("end_inset", self.end_inset)
        if self.camera is not None:
            c = np.asarray(self.camera, dtype=np.float64)
            if c.shape != (3,) or not np.isfinite(c).all():
                raise ValueError(f"camera must be a finite (3,) position, got {self.camera!r}")
            object.__setattr__(self, "camera", (float(c[0]), float(c[1]), float(c[2])))

    def tracker_config(self) -> dict[str, object]:
        """These hints as ``ropecpd.Tracker`` keywords (n_nodes, and radius, camera, end_inset
        where known)."""
        out: dict[str, object] = {"n_nodes": int(self.nodes), "end_inset": float(self.end_inset)}
        if self.radius is not None:
            out["radius"] = float(self.radius)
        if self.camera is not None:
            out["camera"] = self.camera
        return out


@dataclass(frozen=True)
class Table:
    """The table the rope lies on: its top is the rectangle |x| <= half[0], |y| <= half[1] at
    height ``top`` in the world frame, ``thickness`` deep (metres). The one description of the
    table: the simulator builds it from this, the console draws it and the planner's warped grid
    spans it."""

    half: tuple[float, float] = (0.6, 0.42)
    top: float = 0.0
    thickness: float = 0.04

    def __post_init__(self) -> None:
        hx, hy = (positive("table half extent", float(v)) for v in self.half)
        object.__setattr__(self, "half", (hx, hy))
        object.__setattr__(self, "thickness", positive("table thickness", self.thickness))
        if not np.isfinite(self.top):
            raise ValueError(f"table top must be finite, got {self.top!r}")

    def corners(self) -> tuple[FloatArray, FloatArray]:
        """The lower and upper corners (3,) of the table top, metres (z = ``top`` for both)."""
        hx, hy = self.half
        return np.array([-hx, -hy, self.top]), np.array([hx, hy, self.top])


TABLE = Table()
"""The cell's table when the cell does not say (:class:`TableCell`)."""


@runtime_checkable
class TableCell(Protocol):
    """A cell that describes its table."""

    @property
    def table(self) -> Table:
        """The table the rope lies on."""
        ...


class IKSolution(Protocol):
    """What an inverse-kinematics solve gives: joint angles (radians) and whether they reach."""

    q: FloatArray
    success: bool


class Kinematics(Protocol):
    """One arm's kinematics: base (4, 4) base-to-world transform; lower, upper (7,) joint
    limits, radians; forward and inverse kinematics of the tool frame (see the module docstring)."""

    base: FloatArray
    lower: FloatArray
    upper: FloatArray

    def fk(self, q: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Tool pose for joint angles q (7,): position (3,) m and rotation (3, 3), world frame."""
        ...

    def ik(
        self, position: npt.ArrayLike, rotation: npt.ArrayLike, q0: npt.ArrayLike | None = None, **kw: object
    ) -> IKSolution:
        """Joint angles reaching the tool pose, started from q0 (default the home posture)."""
        ...


@runtime_checkable
class KinematicCell(Protocol):
    """A cell that gives each arm's kinematics (to check reach, or to draw an arm at a pose)."""

    def kinematics(self, arm: Arm) -> Kinematics:
        """The arm's kinematics."""
        ...


@runtime_checkable
class CheckingCell(Protocol):
    """A cell that can say, before anything moves, whether ``execute`` would accept a motion."""

    def check(self, arm: Arm, waypoints: Sequence[Waypoint]) -> tuple[int | None, str]:
        """(None, "") when ``execute`` would run ``waypoints`` for ``arm`` from where it is now,
        else (the first refused waypoint, why)."""
        ...


@dataclass(frozen=True)
class Refusal:
    """Why a motion may not run, found before anything moves: the ``limit`` it breaks
    (``table``: a gripper too near the table top; ``arms``: the arms too near each other;
    ``reach``: a pose without an IK solution within the joint limits), ``by`` how much (metres;
    0 for reach), the ``arm`` and its ``waypoint`` the motion was heading to, ``time`` seconds into
    the motion, and a sentence for the operator."""

    limit: str
    by: float
    arm: str | None
    waypoint: int | None
    time: float
    detail: str


@dataclass(frozen=True, eq=False)
class ArmMotion:
    """One arm's planned motion at every control step: ``joints`` (T, 7) radians, ``fingers`` (T,)
    metres between the fingers, and the ``waypoint`` (T,) each step heads to."""

    joints: FloatArray
    fingers: FloatArray
    waypoint: npt.NDArray[np.int_]


@dataclass(frozen=True)
class MotionEvent:
    """A gripper acting during a planned motion: ``time`` seconds in, which ``arm``, at which
    ``waypoint``, to what ``gripper`` state, with the tool at ``position`` (3,) metres."""

    time: float
    arm: str
    waypoint: int
    gripper: Gripper
    position: tuple[float, float, float]


@dataclass(frozen=True, eq=False)
class Motion:
    """A two-arm motion as the cell will run it, before it runs: each arm's :class:`ArmMotion`
    on one clock (``dt`` seconds a step; syncs applied), the gripper events in time order, and
    ``refusal`` when a pose cannot be reached (the arms are then empty)."""

    dt: float
    arms: Mapping[str, ArmMotion]
    events: tuple[MotionEvent, ...] = ()
    refusal: Refusal | None = None

    @property
    def duration(self) -> float:
        return self.dt * max((len(a.joints) for a in self.arms.values()), default=0)


@runtime_checkable
class LimitedCell(Protocol):
    """A cell that plans a whole two-arm motion before it runs (to preview it: where each arm is
    at any moment, where grippers close and open) and checks it against its workspace limits."""

    def plan_motion(
        self, trajectories: Trajectories, syncs: Sequence[Sync] = (), check: bool = False
    ) -> Motion:
        """The motion ``execute`` would run from where the arms are now; nothing moves. ``check``:
        its ``refusal`` also says the worst workspace limit it would break (``check_motion``)."""
        ...

    def check_motion(self, trajectories: Trajectories, syncs: Sequence[Sync] = ()) -> Refusal | None:
        """The first limit the motion would break, over its whole sweep (every control step,
        every link of both arms, the arms together in time), as ``execute`` would run it from
        where the arms are now; None when it breaks none."""
        ...


@runtime_checkable
class HintedCell(Protocol):
    """A cell that knows its rope's and camera's geometry."""

    def tracking_hints(self) -> TrackingHints:
        """What a tracker can use (see :class:`TrackingHints`)."""
        ...


@runtime_checkable
class RestingCell(Protocol):
    """A cell that can put its arms out of the way between steps: out of the camera's view of the
    rope and of the other arm's reach."""

    def rest_pose(self, arm: Arm) -> Pose:
        """The arm's rest pose: ready to work (where it comes back to from its park), above the
        table and clear of the camera's view of the rope."""
        ...

    def park(self, arms: Sequence[Arm]) -> None:
        """Move these arms (those that hold nothing) out of the way, along a path the cell chooses,
        and return when they are there. An arm asked to move afterwards (``follow``, ``execute``)
        first comes back to its rest pose the same way."""
        ...

    def parked(self, arm: Arm) -> bool:
        """Whether the arm is parked."""
        ...


@runtime_checkable
class ClosableCell(Protocol):
    """A cell holding resources (a simulator, a driver connection) to let go of."""

    def close(self) -> None:
        """Let go of them; the cell is unusable afterwards."""
        ...


@dataclass(frozen=True)
class CameraImage:
    """A camera's colour image: rgb (H, W, 3) uint8, and the camera's pose when it was taken,
    camera_to_world (4, 4), world from the optical frame (x right, y down, z along the view),
    metres."""

    rgb: npt.NDArray[np.uint8]
    camera_to_world: FloatArray


@runtime_checkable
class ImageCell(Protocol):
    """A cell whose camera gives the colour image its clouds come from."""

    def last_image(self) -> CameraImage | None:
        """The colour image the last cloud was segmented from (None before the first cloud).
        May share memory with the cell: read it, do not write it."""
        ...


@runtime_checkable
class DepthCell(Protocol):
    """A cell whose camera gives, with each cloud, the depth image it came from."""

    def cloud_and_view(self, target: int | None = 200) -> tuple[Cloud, DepthImage]:
        """:meth:`Cell.cloud` and the depth image of the same frame (with the camera's
        intrinsics and extrinsics), which tells a tracker what the arms hide from the camera."""
        ...


@runtime_checkable
class StreamingCell(Protocol):
    """A cell whose camera can render in the background (a pipeline one frame deep)."""

    def streaming(self) -> AbstractContextManager[None]:
        """A block in which clouds taken on this thread may come one frame late from the camera's
        pipeline: the frame read at the previous call, rendered meanwhile. For views that follow
        a motion (the console's live scene, the rope tracked while the arms move); a state that is
        planned on is taken outside it, as the cell is at the call."""
        ...


@runtime_checkable
class GraspCell(Protocol):
    """A cell that remembers where each gripper closed on what it holds."""

    def grasp_pose(self, arm: Arm) -> Pose | None:
        """The arm's tool pose when its gripper closed on what it holds now; None when it holds
        nothing."""
        ...
