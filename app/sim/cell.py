"""``SimCell``: the robot cell in pybullet (DIRECT mode, no display).

A table, a 1 m rope of 50 red capsules joined by point-to-point constraints, two Franka Pandas
facing each other across the table, and an RGB-D camera above it. Kinematics and IK come from
pinocchio (``app.sim.kinematics``); the camera cloud goes through ``ropecpd.perception``.

World frame: origin at the middle of the table top, z up. The left arm stands at +y and looks
towards -y, the right arm at -y. Everything random comes from the seed given to ``reset``.

Simplifications, stated: a grasp is a fixed constraint between the hand and the nearest capsule,
created when the gripper closes within ``grasp_radius`` of a capsule centre. By default the
fingers and the hand do not collide with the rope (``SimConfig.gripper_contact`` makes them, but
for the capsules a gripper holds and their neighbours); the other arm links do collide with it. Each
capsule collides as a capsule (``SimConfig.rope_spheres`` makes it the sphere at its centre, which
lets a strand pulled across another sink through it: ``bench/rope_crossing.py``). Neighbouring
capsules do not collide; bending
beyond ``kink_angle`` per link meets a torque, so the rope curves freely but does not fold into
hairpins.

Measured figures (speed, camera time, IK, stretch, tracking): ``bench/sim_speed.py``.

    cell = SimCell(seed=7, shape="s")
    down = cell.pose("left").rotation  # the home pose points the gripper down
    node = cell.ground_truth()[25]
    grab = [Waypoint("left", node + [0, 0, 0.08], down), Waypoint("left", node, down, "closed")]
    out = cell.execute({"left": grab + [Waypoint("left", node + [0.1, 0, 0.05], down, "closed")]})
    # out.status: "reached"; out.events[0].grasped: True
    cloud = cell.cloud()  # (about 200, 3) world points
"""

from __future__ import annotations

import functools
import os
import tempfile
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import TypeVar

import numpy as np
import numpy.typing as npt
import pybullet as pb
import pybullet_data
from scipy.spatial.transform import Rotation, Slerp

from app.cell import (
    ARMS,
    Arm,
    ArmMotion,
    CameraImage,
    Cloud,
    GraspEvent,
    Gripper,
    JointState,
    Motion,
    MotionEvent,
    Outcome,
    Pose,
    Refusal,
    Sync,
    Table,
    TrackingHints,
    Trajectories,
    Waypoint,
)
from app.sim.camera import CameraModel, render, rope_cloud
from app.sim.kinematics import HOME, PANDA_URDF, PARK, REST, PandaKinematics
from app.sim.limits import Limits, MotionChecker, stack
from app.sim.shapes import SHAPES, Shape, rope_centreline
from ropecpd.task import check_syncs, settle_syncs
from ropecpd.tracker import DepthImage

FloatArray = npt.NDArray[np.float64]
T = TypeVar("T")

ARM_JOINTS = list(range(7))
FINGERS = (9, 10)
HAND_LINK = 8
TOOL_LINK = 11  # panda_grasptarget
NO_ROPE_CONTACT_LINKS = (8, 9, 10, 11)
ARM_FORCES = [87.0] * 4 + [12.0] * 3


@dataclass(frozen=True)
class SimConfig:
    """Everything fixed about the simulated cell (units: metres, seconds, kilograms, radians).

    time_step: physics step. solver_iterations: constraint solver iterations per step.
    solver_erp: share of a constraint's position error corrected per step (pybullet's default
    0.2 lets table friction hold the rope's links apart by centimetres when it is dragged).
    table: the table (``app.cell.Table``: top half extents, height, thickness).
    arm_y: the arm bases stand at (0, +-arm_y, 0).
    workspace: where ropes are placed ((x_min, x_max), (y_min, y_max)).
    rope_nodes, rope_length, rope_radius, rope_mass: the rope (mass of the whole rope).
    rope_friction, rope_damping: lateral friction with the table, linear and angular damping.
    rope_spheres: collide each capsule as the sphere at its centre (drawn as a capsule) rather than
    as the capsule: one table contact per node instead of two, but the spheres of a strand leave
    4 mm between neighbours, and a strand lying over that gap, pressed onto it while rope is drawn
    along them (a knot pulled tight, a loop's far side dragged over its tail), sinks level with it
    and the two slide apart: the crossing is gone with no upper strand ever changing. Capsules of
    neighbours overlap, so a strand has no gap (``bench/rope_crossing.py --pulls``: as spheres 33
    of 40 pulled knots sank within a radius of level, as capsules none, strands at least 12.8 mm
    apart at a crossing).
    rope_inertia: rotational inertia of each capsule, kg m^2 (about 20 times a solid capsule's:
    heavier rotation keeps the constraint chain and the kink torques stable at this time step).
    link_force: maximum force of each point-to-point link, newtons.
    kink_angle, kink_stiffness: neighbouring capsules bent by more than kink_angle (rad) feel a
    torque kink_stiffness (N m / rad) per radian beyond it (0 turns this off).
    grasp_radius: a closing gripper grasps the nearest capsule if its centre is this close.
    gripper_contact: the hands and fingers collide with the rope too, except the capsule a gripper
    holds and ``grasp_clear`` capsules either side of it while it holds them (off: they pass
    through the rope, as the shipped tasks were taught).
    follow_speed, follow_turn: lead-through limits on the tool, m/s and rad/s;
    follow_accel, follow_turn_accel: and on its acceleration, m/s^2 and rad/s^2.
    move_speed, move_turn: peak tool speeds along executed trajectories, m/s and rad/s.
    plan_every: physics steps between IK solutions along executed trajectories (joint-space
    interpolation between them).
    gripper_time: time a gripper event takes. settle_time: the rope settles this long on reset.
    reach_tol: position (m) and angle (rad) within which an arm counts as at its last waypoint.
    position_gain, integral_gain: the joint position motors' gain (pybullet's) and the integral
    term's gain per step. control_every: physics steps between integral updates; the kink
    torques are updated twice as often (each read of the rope's 50 bodies costs as much as a
    fifth of a physics step).
    camera: the RGB-D camera. coarse_visuals: draw the arms with their collision meshes (faster
    rendering; the arms occlude as much as their collision shapes do). limits: the workspace
    limits every motion is checked against before it runs (``app.sim.limits``).
    """

    time_step: float = 1.0 / 120.0
    solver_iterations: int = 30
    solver_erp: float = 0.9
    table: Table = field(default_factory=Table)
    arm_y: float = 0.5
    workspace: tuple[tuple[float, float], tuple[float, float]] = ((-0.48, 0.48), (-0.27, 0.27))
    rope_nodes: int = 50
    rope_length: float = 1.0
    rope_radius: float = 0.008
    rope_mass: float = 0.5
    rope_friction: float = 0.6
    rope_damping: float = 0.5
    link_force: float = 200.0
    rope_inertia: float = 2e-5
    rope_spheres: bool = False
    kink_angle: float = np.deg2rad(25.0)
    kink_stiffness: float = 0.01
    grasp_radius: float = 0.03
    gripper_contact: bool = False
    grasp_clear: int = 2
    follow_speed: float = 0.5
    follow_turn: float = 2.0
    follow_accel: float = 2.0
    follow_turn_accel: float = 8.0
    move_speed: float = 0.25
    move_turn: float = 1.0
    plan_every: int = 2
    gripper_time: float = 0.3
    settle_time: float = 0.5
    reach_tol: tuple[float, float] = (0.005, np.deg2rad(3.0))
    position_gain: float = 0.6
    control_every: int = 4
    integral_gain: float = 0.03
    camera: CameraModel = field(default_factory=CameraModel)
    coarse_visuals: bool = True
    limits: Limits = field(default_factory=Limits)


@dataclass
class _ArmState:
    body: int
    kin: PandaKinematics
    q_cmd: FloatArray
    set_pos: FloatArray  # the tool setpoint that moves towards the follow target
    set_rot: Rotation
    target_pos: FloatArray | None = None
    target_rot: Rotation | None = None
    gripper: Gripper = "open"
    dq_cmd: FloatArray = field(default_factory=lambda: np.zeros(7))
    dirty: bool = True  # the motors have not been sent the current command
    speed: float = 0.0  # lead-through setpoint speed, m/s
    turn_rate: float = 0.0  # and turning rate, rad/s
    bias: FloatArray = field(default_factory=lambda: np.zeros(7))  # integral action, rad
    grasp: int | None = None  # constraint id
    grasped: int | None = None  # capsule index
    grasp_pose: Pose | None = None  # the tool pose when the gripper closed on it
    parked: bool = False  # at the park posture (it comes back to the rest posture before it moves)


def coarse_panda_urdf() -> str:
    """Path of a copy of pybullet_data's Panda URDF that draws the convex collision meshes
    instead of the 100k-triangle visual ones (the tiny renderer's time goes into triangles: a
    frame takes about a third as long). Written once per process to a temporary directory."""
    global _COARSE_URDF
    if _COARSE_URDF is None or not os.path.exists(_COARSE_URDF):
        meshes = os.path.join(os.path.dirname(PANDA_URDF), "meshes")
        with open(PANDA_URDF, encoding="utf-8") as f:
            text = f.read()
        text = text.replace("package://meshes/visual/", "package://meshes/collision/")
        text = text.replace("package://meshes/", meshes + os.sep)
        folder = tempfile.mkdtemp(prefix="ropecpd_panda_")
        path = os.path.join(folder, "panda_coarse.urdf")
        with open(path, "w", encoding="utf-8") as f:
            f.write(text)
        _COARSE_URDF = path
    return _COARSE_URDF


_COARSE_URDF: str | None = None


def arm_base(y: float) -> FloatArray:
    """4x4 base placement of the arm standing at (0, y, 0) and facing the table centre."""
    yaw = -np.pi / 2 if y > 0 else np.pi / 2
    t = np.eye(4)
    t[:3, :3] = Rotation.from_euler("z", yaw).as_matrix()
    t[:3, 3] = (0.0, y, 0.0)
    return t


def _locked(method: Callable[..., T]) -> Callable[..., T]:
    """Run the method under the cell's lock: the console calls in from several threads."""

    @functools.wraps(method)
    def wrapper(self: SimCell, *args: object, **kwargs: object) -> T:
        with self._lock:
            return method(self, *args, **kwargs)

    return wrapper


def _smoothstep(u: FloatArray) -> FloatArray:
    """Quintic time scaling: zero velocity and acceleration at both ends; peak speed 1.875."""
    return u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)


@dataclass
class _ArmPlan:
    """One arm's executed trajectory, planned: the joint targets (7,) at every physics step; the
    gripper events {step: waypoint}; for each waypoint, the step its segment starts at and the
    step it is reached at (its gripper acted). bad / error: the first waypoint refused, and why."""

    samples: list[FloatArray] = field(default_factory=list)
    events: dict[int, int] = field(default_factory=dict)
    starts: list[int] = field(default_factory=list)
    reached: list[int] = field(default_factory=list)
    bad: int | None = None
    error: str = ""

    def hold(self, k: int, steps: int) -> None:
        """Wait ``steps`` physics steps where the segment to waypoint ``k`` starts (at the pose
        before it): everything from there on happens that much later."""
        at = self.starts[k]
        q = self.samples[at - 1] if at else self.samples[at]
        self.samples[at:at] = [q] * steps
        self.events = {i + steps if i >= at else i: w for i, w in self.events.items()}
        self.starts[k:] = [i + steps for i in self.starts[k:]]
        self.reached[k:] = [i + steps for i in self.reached[k:]]


def _hold_for(plans: dict[Arm, _ArmPlan], syncs: tuple[Sync, ...]) -> None:
    """Delay segments until the waypoints their syncs await are reached, the step after
    (``ropecpd.task.settle_syncs``)."""
    settle_syncs(
        syncs,
        lambda y: plans[y.after_arm].reached[y.after_waypoint] + 1 - plans[y.arm].starts[y.waypoint],
        lambda y, late: plans[y.arm].hold(y.waypoint, int(late)),
    )


class SimCell:
    """The simulated cell; implements ``app.cell.Cell``.

    Constructing it resets it (``seed``, ``shape``); ``reset`` starts over at any time. Public
    methods hold a lock, so threads may share one cell; ``execute`` holds it until it returns.
    Call ``close`` (or use it as a context manager) to free the physics client.
    """

    def __init__(self, config: SimConfig | None = None, seed: int = 0, shape: Shape = "random") -> None:
        self.config = config or SimConfig()
        self._lock = threading.RLock()
        self._client = pb.connect(pb.DIRECT)
        self._kin = {arm: PandaKinematics(arm_base(y)) for arm, y in zip(ARMS, self._arm_ys(), strict=True)}
        self._arms: dict[Arm, _ArmState] = {}
        self._rope: list[int] = []
        self._kink_torques: list[tuple[int, list[float]]] = []
        self._regrip: list[tuple[int, Arm, int]] = []  # (step, arm, capsule): contact again from then
        self._checker: MotionChecker | None = None  # made on the first check_motion
        self._steps = 0
        self._frames = 0
        self._image: CameraImage | None = None
        self._camera_to_world = self.config.camera.camera_to_world()
        self._camera_to_world.flags.writeable = False
        self._seed = seed
        self.reset(seed, shape)

    # ----------------------------------------------------------------- life cycle
    def _arm_ys(self) -> tuple[float, float]:
        return (self.config.arm_y, -self.config.arm_y)

    def close(self) -> None:
        """Disconnect from the physics server (and the limits checker's)."""
        if self._client >= 0:
            pb.disconnect(self._client)
            self._client = -1
        if self._checker is not None:
            self._checker.close()
            self._checker = None

    def __enter__(self) -> SimCell:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    @property
    def arms(self) -> tuple[Arm, ...]:
        return ARMS

    @property
    def time(self) -> float:
        return self._steps * self.config.time_step

    @property
    def table(self) -> Table:
        """The table (``app.cell.TableCell``)."""
        return self.config.table

    @property
    def client(self) -> int:
        """The pybullet client id (for tests and tools inside app/sim)."""
        return self._client

    @property
    def rope_bodies(self) -> tuple[int, ...]:
        """The pybullet body ids of the rope's capsules, end to end (for tests and tools)."""
        return tuple(self._rope)

    @_locked
    def reset(self, seed: int = 0, shape: str = "random", nodes: npt.ArrayLike | None = None) -> None:
        """Rebuild the world: arms at home, grippers open, a fresh rope of ``shape`` from ``seed``,
        settled on the table. ``nodes`` (rope_nodes, 2), metres, lays the rope along the given
        table positions instead (``shape`` is then ignored; ``seed`` still drives camera noise);
        (rope_nodes, 3) gives the capsule centres in the world frame (a rope laid over itself,
        e.g. a knot: the upper strand at least a rope diameter above the lower one where they
        cross)."""
        if shape not in SHAPES:
            raise ValueError(f"unknown shape {shape!r}; expected one of {SHAPES}")
        cfg, c = self.config, self._client
        xy = None
        if nodes is not None:
            xy = np.array(nodes, dtype=np.float64)
            if xy.shape not in ((cfg.rope_nodes, 2), (cfg.rope_nodes, 3)) or not np.all(np.isfinite(xy)):
                raise ValueError(
                    f"nodes must be ({cfg.rope_nodes}, 2) or ({cfg.rope_nodes}, 3) finite metres, "
                    f"got shape {xy.shape}"
                )
            if np.any(np.linalg.norm(np.diff(xy, axis=0), axis=1) < 1e-4):
                raise ValueError("nodes must be distinct neighbours")
        self._seed = int(seed)
        rng = np.random.default_rng(self._seed)
        self._noise_rng = np.random.default_rng([self._seed, 1])
        pb.resetSimulation(physicsClientId=c)
        pb.setGravity(0.0, 0.0, -9.81, physicsClientId=c)
        pb.setPhysicsEngineParameter(
            fixedTimeStep=cfg.time_step,
            numSolverIterations=cfg.solver_iterations,
            deterministicOverlappingPairs=1,
            erp=cfg.solver_erp,
            physicsClientId=c,
        )
        pb.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=c)
        self._steps = 0
        self._frames = 0
        self._kink_torques = []
        self._regrip = []
        self._build_table()
        self._build_arms()
        if xy is None:
            xy = rope_centreline(
                shape, rng, n_nodes=cfg.rope_nodes, length=cfg.rope_length, workspace=cfg.workspace
            )
        self._build_rope(xy)
        self._advance(cfg.settle_time)
        self._steps = 0

    def _build_table(self) -> None:
        c, table = self._client, self.config.table
        half = [*table.half, 0.5 * table.thickness]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        vis = pb.createVisualShape(
            pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.55, 0.5, 0.45, 1.0], physicsClientId=c
        )
        centre = [0.0, 0.0, table.top - half[2]]
        self._table = pb.createMultiBody(0.0, col, vis, centre, physicsClientId=c)
        pb.changeDynamics(self._table, -1, lateralFriction=1.0, physicsClientId=c)
        # a floor far below, so a rope pushed off the table comes to rest somewhere
        # (with a speck as its visual: pybullet would otherwise draw the infinite plane)
        floor = pb.createCollisionShape(pb.GEOM_PLANE, physicsClientId=c)
        speck = pb.createVisualShape(pb.GEOM_SPHERE, radius=1e-4, rgbaColor=[0, 0, 0, 0], physicsClientId=c)
        pb.createMultiBody(0.0, floor, speck, [0.0, 0.0, -0.75], physicsClientId=c)

    def _build_arms(self) -> None:
        c, cfg = self._client, self.config
        self._arms = {}
        for arm in ARMS:
            kin = self._kin[arm]
            base = kin.base
            quat = Rotation.from_matrix(base[:3, :3]).as_quat()
            body = pb.loadURDF(
                coarse_panda_urdf() if cfg.coarse_visuals else PANDA_URDF,
                base[:3, 3].tolist(),
                quat.tolist(),
                useFixedBase=True,
                flags=pb.URDF_ENABLE_CACHED_GRAPHICS_SHAPES,
                physicsClientId=c,
            )
            for j, qj in zip(ARM_JOINTS, HOME, strict=True):
                pb.resetJointState(body, j, qj, physicsClientId=c)
            for j in FINGERS:
                pb.resetJointState(body, j, 0.04, physicsClientId=c)
            pos, rot = kin.fk(HOME)
            self._arms[arm] = _ArmState(body, kin, HOME.copy(), pos, Rotation.from_matrix(rot))
            self._command(arm)
            self._command_fingers(arm)

    def _build_rope(self, xy: FloatArray) -> None:
        cfg, c = self.config, self._client
        n, r = cfg.rope_nodes, cfg.rope_radius
        seg = cfg.rope_length / n
        if cfg.rope_spheres:
            col = pb.createCollisionShape(pb.GEOM_SPHERE, radius=r, physicsClientId=c)
        else:
            col = pb.createCollisionShape(pb.GEOM_CAPSULE, radius=r, height=seg - r, physicsClientId=c)
        vis = pb.createVisualShape(
            pb.GEOM_CAPSULE, radius=r, length=seg - r, rgbaColor=[0.8, 0.05, 0.05, 1.0], physicsClientId=c
        )
        centres = xy if xy.shape[1] == 3 else np.column_stack([xy, np.full(n, r + 5e-4)])
        tangent = np.gradient(centres, axis=0)
        tangent /= np.linalg.norm(tangent, axis=1, keepdims=True)
        self._rope = []
        self._pivots: list[tuple[list[float], list[float]]] = []
        mass = cfg.rope_mass / n
        for i in range(n):
            rot, _ = Rotation.align_vectors(tangent[i][None], [[0.0, 0.0, 1.0]])
            body = pb.createMultiBody(
                mass, col, vis, centres[i].tolist(), rot.as_quat().tolist(), physicsClientId=c
            )
            pb.changeDynamics(
                body,
                -1,
                lateralFriction=cfg.rope_friction,
                rollingFriction=1e-4,
                spinningFriction=1e-4,
                linearDamping=cfg.rope_damping,
                angularDamping=cfg.rope_damping,
                localInertiaDiagonal=[cfg.rope_inertia] * 3,
                physicsClientId=c,
            )
            self._rope.append(body)
        for i in range(n - 1):
            a, b = self._rope[i], self._rope[i + 1]
            joint = 0.5 * (centres[i] + centres[i + 1])
            pa = self._to_local(a, joint)
            pbb = self._to_local(b, joint)
            self._pivots.append((pa, pbb))
            cid = pb.createConstraint(
                a, -1, b, -1, pb.JOINT_POINT2POINT, [0, 0, 0], pa, pbb, physicsClientId=c
            )
            pb.changeConstraint(cid, maxForce=cfg.link_force, physicsClientId=c)
            pb.setCollisionFilterPair(a, b, -1, -1, 0, physicsClientId=c)
        for state in self._arms.values():
            for link in NO_ROPE_CONTACT_LINKS:
                for body in self._rope:
                    self._rope_contact(state.body, link, body, False)

    def _rope_contact(self, arm_body: int, link: int, capsule: int, held: bool) -> None:
        """Whether a gripper link collides with a capsule: never without ``gripper_contact``, and
        not while the gripper holds the capsule or one of its neighbours (``held``)."""
        on = self.config.gripper_contact and not held
        pb.setCollisionFilterPair(arm_body, capsule, link, -1, int(on), physicsClientId=self._client)

    def _clear_grasp(self, arm: Arm, node: int) -> None:
        """Let the gripper's links pass through the held capsule and its neighbours."""
        if not self.config.gripper_contact:
            return
        k, body = self.config.grasp_clear, self._arms[arm].body
        for i in range(max(0, node - k), min(len(self._rope), node + k + 1)):
            for link in NO_ROPE_CONTACT_LINKS:
                self._rope_contact(body, link, self._rope[i], True)

    def _touch_again(self) -> None:
        """Capsules a gripper let go of collide with it again once its links are off them (each
        is tried ``gripper_time`` after the release, then every control step); not those it holds
        again meanwhile."""
        cfg, c = self.config, self._client
        due = [r for r in self._regrip if r[0] <= self._steps]
        self._regrip = [r for r in self._regrip if r[0] > self._steps]
        for _, arm, i in due:
            s = self._arms[arm]
            if s.grasped is not None and abs(i - s.grasped) <= cfg.grasp_clear:
                continue
            capsule = self._rope[i]
            if any(
                pb.getClosestPoints(s.body, capsule, 0.0, linkIndexA=link, physicsClientId=c)
                for link in NO_ROPE_CONTACT_LINKS
            ):
                self._regrip.append((self._steps + cfg.control_every, arm, i))
                continue
            for link in NO_ROPE_CONTACT_LINKS:
                self._rope_contact(s.body, link, capsule, False)

    def _to_local(self, body: int, point: FloatArray) -> list[float]:
        pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=self._client)
        inv = pb.invertTransform(pos, orn)
        return list(pb.multiplyTransforms(inv[0], inv[1], point.tolist(), [0, 0, 0, 1])[0])

    # ----------------------------------------------------------------- state
    def _arm(self, arm: Arm) -> _ArmState:
        try:
            return self._arms[arm]
        except KeyError:
            raise ValueError(f"unknown arm {arm!r}; expected one of {ARMS}") from None

    @_locked
    def pose(self, arm: Arm) -> Pose:
        s = self._arm(arm)
        state = pb.getLinkState(
            s.body, TOOL_LINK, computeForwardKinematics=True, physicsClientId=self._client
        )
        rot = np.asarray(pb.getMatrixFromQuaternion(state[5]), dtype=np.float64).reshape(3, 3)
        return Pose(np.asarray(state[4], dtype=np.float64), rot)

    @_locked
    def joints(self, arm: Arm) -> JointState:
        s = self._arm(arm)
        states = pb.getJointStates(s.body, ARM_JOINTS + list(FINGERS), physicsClientId=self._client)
        q = np.array([st[0] for st in states[:7]])
        dq = np.array([st[1] for st in states[:7]])
        width = float(states[7][0] + states[8][0])
        return JointState(q, dq, width, tuple(f"panda_joint{i}" for i in range(1, 8)))

    @_locked
    def teleport(self, arm: Arm, q: npt.ArrayLike) -> None:
        """Put the arm's joints at q (7,) radians at once, at rest, and hold them there (for
        tests and tools; a real cell cannot do this)."""
        s = self._arm(arm)
        s.parked = False
        qq = np.asarray(q, dtype=np.float64)
        if qq.shape != (7,) or not np.all(np.isfinite(qq)):
            raise ValueError(f"q must be 7 finite joint angles, got shape {qq.shape}")
        for j, qj in zip(ARM_JOINTS, qq, strict=True):
            pb.resetJointState(s.body, j, float(qj), 0.0, physicsClientId=self._client)
        s.bias = np.zeros(7)
        self._hold_joints(arm, qq)

    @_locked
    def holding(self, arm: Arm) -> bool:
        return self._arm(arm).grasp is not None

    @_locked
    def grasped_node(self, arm: Arm) -> int | None:
        """Index of the capsule the arm holds, or None."""
        return self._arm(arm).grasped

    @_locked
    def ground_truth(self) -> FloatArray:
        """(50, 3) capsule centres, metres, world frame, ordered end to end."""
        c = self._client
        return np.array([pb.getBasePositionAndOrientation(b, physicsClientId=c)[0] for b in self._rope])

    @_locked
    def link_gaps(self) -> FloatArray:
        """(49,) distance between the two sides of each point-to-point link, metres: how far the
        constraints give. Their sum over the rope length is the rope's stretch."""
        c = self._client
        poses = [pb.getBasePositionAndOrientation(b, physicsClientId=c) for b in self._rope]
        gaps = np.empty(len(self._pivots))
        for i, (pa, pbb) in enumerate(self._pivots):
            wa = pb.multiplyTransforms(poses[i][0], poses[i][1], pa, [0, 0, 0, 1])[0]
            wb = pb.multiplyTransforms(poses[i + 1][0], poses[i + 1][1], pbb, [0, 0, 0, 1])[0]
            gaps[i] = np.linalg.norm(np.subtract(wa, wb))
        return gaps

    def rest_pose(self, arm: Arm) -> Pose:
        """The tool pose at the rest posture (``app.sim.kinematics.REST``): above the arm's base,
        out of the camera's view of the rope and of the other arm's way (``app.cell.RestingCell``)."""
        return Pose(*self.kinematics(arm).fk(REST))

    @_locked
    def sweep_rope(self, nodes: npt.ArrayLike, velocities: npt.ArrayLike, seconds: float) -> None:
        """Something sweeps the rope: the capsules ``nodes`` (K,) are held at ``velocities`` (K, 3)
        m/s for ``seconds`` (the rest of the cell steps on as usual), then let go. Simulated cells
        only: a real rope is swept by the world (``app.failures`` knocks the rope with it)."""
        idx = np.asarray(nodes, dtype=np.intp).reshape(-1)
        vel = np.asarray(velocities, dtype=np.float64).reshape(len(idx), 3)
        if len(idx) and (idx.min() < 0 or idx.max() >= len(self._rope)):
            raise ValueError(f"nodes must lie in [0, {len(self._rope)}), got {idx.tolist()}")
        if not np.isfinite(vel).all() or not (np.isfinite(seconds) and seconds >= 0):
            raise ValueError("velocities and seconds must be finite (seconds >= 0)")
        dt = self.config.time_step
        for _ in range(int(round(seconds / dt))):
            for i, v in zip(idx, vel, strict=True):
                pb.resetBaseVelocity(self._rope[i], v.tolist(), physicsClientId=self._client)
            self._advance(dt)

    def kinematics(self, arm: Arm) -> PandaKinematics:
        """The arm's pinocchio kinematics (world-frame FK and IK of its tool)."""
        return self._arm(arm).kin

    # ----------------------------------------------------------------- grippers
    def _command_fingers(self, arm: Arm) -> None:
        s = self._arms[arm]
        width = 0.04 if s.gripper == "open" else 0.0
        pb.setJointMotorControlArray(
            s.body,
            list(FINGERS),
            pb.POSITION_CONTROL,
            targetPositions=[width, width],
            forces=[20.0, 20.0],
            physicsClientId=self._client,
        )

    @_locked
    def close_gripper(self, arm: Arm) -> bool:
        """Close the gripper; grasps the nearest capsule whose centre is within ``grasp_radius``
        of the tool point. Returns whether something is held."""
        s = self._arm(arm)
        c = self._client
        s.gripper = "closed"
        self._command_fingers(arm)
        if s.grasp is not None:
            return True
        tool = self.pose(arm).position
        centres = self.ground_truth()
        dist = np.linalg.norm(centres - tool, axis=1)
        i = int(np.argmin(dist))
        if dist[i] > self.config.grasp_radius:
            return False
        hand = pb.getLinkState(s.body, HAND_LINK, computeForwardKinematics=True, physicsClientId=c)
        cap_pos, cap_orn = pb.getBasePositionAndOrientation(self._rope[i], physicsClientId=c)
        inv = pb.invertTransform(hand[0], hand[1])
        rel_pos, rel_orn = pb.multiplyTransforms(inv[0], inv[1], cap_pos, cap_orn)
        cid = pb.createConstraint(
            s.body,
            HAND_LINK,
            self._rope[i],
            -1,
            pb.JOINT_FIXED,
            [0, 0, 0],
            rel_pos,
            [0, 0, 0],
            parentFrameOrientation=rel_orn,
            physicsClientId=c,
        )
        pb.changeConstraint(cid, maxForce=100.0, physicsClientId=c)
        s.grasp, s.grasped, s.grasp_pose = cid, i, self.pose(arm)
        self._clear_grasp(arm, i)
        return True

    @_locked
    def grasp_pose(self, arm: Arm) -> Pose | None:
        """The tool pose at which the arm's gripper closed on the capsule it holds (None: it
        holds nothing); implements ``app.cell.GraspCell``."""
        return self._arm(arm).grasp_pose

    @_locked
    def open_gripper(self, arm: Arm) -> None:
        s = self._arm(arm)
        s.gripper = "open"
        self._command_fingers(arm)
        if s.grasp is not None:
            pb.removeConstraint(s.grasp, physicsClientId=self._client)
            if s.grasped is not None and self.config.gripper_contact:
                cfg, k = self.config, self.config.grasp_clear
                later = self._steps + int(np.ceil(cfg.gripper_time / cfg.time_step))
                near = range(max(0, s.grasped - k), min(len(self._rope), s.grasped + k + 1))
                self._regrip += [(later, arm, i) for i in near]
            s.grasp, s.grasped, s.grasp_pose = None, None, None

    # ----------------------------------------------------------------- motion
    def _command(self, arm: Arm, dq: FloatArray | None = None) -> None:
        """Set the arm's joint setpoint velocity (the setpoint itself is ``q_cmd``)."""
        s = self._arms[arm]
        s.dq_cmd = np.zeros(7) if dq is None else dq
        s.dirty = True

    def _drive(self, arm: Arm, update_bias: bool) -> None:
        """Send the joint setpoint to the motors, with an integral term that removes the
        position motors' steady sag under gravity (about 1 cm at the tool without it). The
        integral term is updated every ``control_every`` steps; commands go out when they change."""
        s, cfg = self._arms[arm], self.config
        if update_bias:
            states = pb.getJointStates(s.body, ARM_JOINTS, physicsClientId=self._client)
            q = np.array([st[0] for st in states])
            gain = cfg.integral_gain * cfg.control_every
            s.bias = np.clip(s.bias + gain * (s.q_cmd - q), -0.1, 0.1)
            s.dirty = True
        if not s.dirty:
            return
        pb.setJointMotorControlArray(
            s.body,
            ARM_JOINTS,
            pb.POSITION_CONTROL,
            targetPositions=(s.q_cmd + s.bias).tolist(),
            targetVelocities=s.dq_cmd.tolist(),
            forces=ARM_FORCES,
            positionGains=[cfg.position_gain] * 7,
            velocityGains=[1.0] * 7,
            physicsClientId=self._client,
        )
        s.dirty = False

    @_locked
    def park(self, arms: Sequence[Arm] = ARMS) -> None:
        """Park the arms that hold nothing (``app.sim.kinematics.PARK``: beside their bases, off the
        table), in joint space, and return when they are there (``app.cell.RestingCell``)."""
        goals = {a: PARK for a in arms if not self._arm(a).parked and self._arm(a).grasp is None}
        self._move_joints(goals)
        for a in goals:
            self._arms[a].parked = True

    @_locked
    def parked(self, arm: Arm) -> bool:
        return self._arm(arm).parked

    def _unpark(self, arms: Sequence[Arm]) -> None:
        """Bring parked arms back to the rest posture, in joint space, before they move."""
        goals = {a: REST for a in arms if self._arms[a].parked}
        self._move_joints(goals)
        for a in goals:
            self._arms[a].parked = False

    def _move_joints(self, goals: dict[Arm, FloatArray]) -> None:
        """Move arms to joint targets (7,) at once, each along a quintic in joint space at up to
        half its joint speed limits (they arrive together), holding the cell's lock."""
        if not goals:
            return
        dt = self.config.time_step
        start = {a: self._arms[a].q_cmd.copy() for a in goals}
        span = max(
            float(np.max(1.875 * np.abs(goals[a] - start[a]) / (0.5 * self._arms[a].kin.velocity_limit)))
            for a in goals
        )
        n = max(2, int(np.ceil(span / dt)))
        for i in range(1, n + 1):
            u = float(_smoothstep(np.array([i / n]))[0])
            for a, goal in goals.items():
                s = self._arms[a]
                prev = s.q_cmd
                s.q_cmd = start[a] + u * (goal - start[a])
                self._command(a, (s.q_cmd - prev) / dt)
            self._physics_step()
        for a, goal in goals.items():
            self._hold_joints(a, goal)

    def _hold_joints(self, arm: Arm, q: np.ndarray) -> None:
        """Command ``arm`` to stay at joints ``q``: its tool setpoint there, no lead-through target."""
        s = self._arms[arm]
        s.q_cmd = q.copy()
        p, r = s.kin.fk(q)
        s.set_pos, s.set_rot = p, Rotation.from_matrix(r)
        s.target_pos = s.target_rot = None
        s.speed = s.turn_rate = 0.0
        self._command(arm)

    @_locked
    def follow(self, arm: Arm, position: npt.ArrayLike, rotation: npt.ArrayLike) -> bool:
        """Lead-through target. The arm's setpoint moves towards it at up to ``follow_speed`` and
        ``follow_turn`` while time advances. False (target unchanged) when there is no IK solution.
        A parked arm first comes back to its rest posture (in joint space)."""
        s = self._arm(arm)
        self._unpark([arm])
        target = Pose(np.asarray(position, dtype=np.float64), np.asarray(rotation, dtype=np.float64))
        sol = s.kin.ik(target.position, target.rotation, q0=s.q_cmd)
        if not sol.success:
            return False
        s.target_pos = target.position.copy()
        s.target_rot = Rotation.from_matrix(target.rotation)
        return True

    def _follow_tick(self, arm: Arm, dt: float) -> None:
        s = self._arms[arm]
        if s.target_pos is None or s.target_rot is None:
            return
        cfg = self.config
        delta = s.target_pos - s.set_pos
        dist = float(np.linalg.norm(delta))
        turn = s.target_rot * s.set_rot.inv()
        angle = float(turn.magnitude())
        if dist < 1e-6 and angle < 1e-5:
            s.target_pos = s.target_rot = None
            s.speed = s.turn_rate = 0.0
            return
        # speed limits that also ramp up and down at the acceleration limits
        a, alpha = cfg.follow_accel, cfg.follow_turn_accel
        v = min(cfg.follow_speed, s.speed + a * dt, np.sqrt(2.0 * a * dist))
        w = min(cfg.follow_turn, s.turn_rate + alpha * dt, np.sqrt(2.0 * alpha * angle))
        frac = min(1.0, v * dt / dist if dist > 1e-9 else 1.0, w * dt / angle if angle > 1e-9 else 1.0)
        s.speed, s.turn_rate = frac * dist / dt, frac * angle / dt
        new_pos = s.set_pos + frac * delta
        new_rot = Rotation.from_rotvec(frac * turn.as_rotvec()) * s.set_rot
        sol = s.kin.ik(new_pos, new_rot.as_matrix(), q0=s.q_cmd, restarts=0)
        if not sol.success:
            s.target_pos = s.target_rot = None  # stop where we are rather than jump
            s.speed = s.turn_rate = 0.0
            self._command(arm)
            return
        wanted = sol.q - s.q_cmd
        step = np.clip(wanted, -s.kin.velocity_limit * dt, s.kin.velocity_limit * dt)
        s.q_cmd = s.q_cmd + step
        if np.array_equal(step, wanted):
            s.set_pos, s.set_rot = new_pos, new_rot
        else:  # the joints could not keep up: the setpoint is where the joints are
            p, r = s.kin.fk(s.q_cmd)
            s.set_pos, s.set_rot = p, Rotation.from_matrix(r)
        self._command(arm, step / dt)

    def _advance(self, seconds: float) -> None:
        n = max(0, int(round(seconds / self.config.time_step)))
        for _ in range(n):
            self._tick()

    def _tick(self) -> None:
        dt = self.config.time_step
        for arm in ARMS:
            self._follow_tick(arm, dt)
        self._physics_step()

    def _physics_step(self) -> None:
        every = self.config.control_every
        for arm in ARMS:
            self._drive(arm, self._steps % every == 0)
        if self._steps % every == 0 or self._steps % every == every // 2:
            self._bend_rope()
        c = self._client
        for body, torque in self._kink_torques:
            pb.applyExternalTorque(body, -1, torque, pb.WORLD_FRAME, physicsClientId=c)
        pb.stepSimulation(physicsClientId=c)
        self._steps += 1
        if self._regrip:
            self._touch_again()

    def _bend_rope(self) -> None:
        """Resist sharp kinks: a torque k (theta - theta0) between neighbouring capsules whose axes
        meet at more than theta0. Gentle curves (what a rope keeps lying on a table) feel nothing,
        so the rope neither straightens by itself nor folds into hairpins a real rope of this
        thickness cannot make. The torques found here are applied at every step until the next
        update."""
        cfg, c = self.config, self._client
        if cfg.kink_stiffness <= 0.0:
            return
        get = pb.getBasePositionAndOrientation
        quats = np.array([get(b, physicsClientId=c)[1] for b in self._rope])
        x, y, z, w = quats.T
        ax, ay, az = 2 * (x * z + w * y), 2 * (y * z - w * x), 1 - 2 * (x * x + y * y)
        cx = ay[:-1] * az[1:] - az[:-1] * ay[1:]
        cy = az[:-1] * ax[1:] - ax[:-1] * az[1:]
        cz = ax[:-1] * ay[1:] - ay[:-1] * ax[1:]
        sin = np.sqrt(cx * cx + cy * cy + cz * cz)
        angle = np.arctan2(sin, ax[:-1] * ax[1:] + ay[:-1] * ay[1:] + az[:-1] * az[1:])
        excess = angle - cfg.kink_angle
        bent = np.nonzero(excess > 0.0)[0]
        if bent.size == 0:
            self._kink_torques = []
            return
        torque = np.zeros((len(self._rope), 3))
        cross = np.column_stack([cx[bent], cy[bent], cz[bent]])
        t = cross * (cfg.kink_stiffness * excess[bent] / np.maximum(sin[bent], 1e-9))[:, None]
        np.add.at(torque, bent, t)
        np.add.at(torque, bent + 1, -t)
        self._kink_torques = [(self._rope[i], torque[i].tolist()) for i in np.unique(np.r_[bent, bent + 1])]

    @_locked
    def step(self, seconds: float) -> None:
        """Advance by ``seconds`` (rounded to whole physics steps); arms follow their targets."""
        if not np.isfinite(seconds) or seconds < 0:
            raise ValueError(f"seconds must be finite and >= 0, got {seconds}")
        self._advance(seconds)

    # ----------------------------------------------------------------- execution
    def _plan_arm(self, arm: Arm, waypoints: list[Waypoint]) -> _ArmPlan:
        """Joint targets at every physics step, and where each waypoint's segment starts and ends
        (see :class:`_ArmPlan`); ``bad`` is the first waypoint without an IK solution on the way
        to it or at it (nothing is commanded then). A parked arm is planned from its rest
        posture, where ``execute`` brings it first."""
        cfg = self.config
        s = self._arms[arm]
        dt = cfg.time_step
        if s.parked:
            q = REST.copy()
            p, r = s.kin.fk(REST)
            pos, rot = p, Rotation.from_matrix(r)
        else:
            q = s.q_cmd.copy()
            pos, rot = s.set_pos.copy(), s.set_rot
        gripper = s.gripper
        plan = _ArmPlan()
        for k, wp in enumerate(waypoints):
            goal_rot = Rotation.from_matrix(wp.rotation)
            dist = float(np.linalg.norm(wp.position - pos))
            angle = float((goal_rot * rot.inv()).magnitude())
            duration = max(1.875 * dist / cfg.move_speed, 1.875 * angle / cfg.move_turn, 2 * dt)
            # slow the segment down until the joints keep within their limits (finer steps also
            # help IK follow the path); fail after a few tries
            for _ in range(4):
                qs = self._solve_segment(s.kin, q, pos, rot, wp.position, goal_rot, duration)
                if qs is None:
                    ratio = 2.0 / 1.1
                else:
                    speed = np.abs(np.diff(np.vstack([q, qs]), axis=0)).max(axis=0) / dt
                    ratio = float(np.max(speed / s.kin.velocity_limit))
                    if ratio <= 1.0:
                        break
                duration *= 1.1 * ratio
            else:
                if qs is None:
                    why = f"no IK solution on the way to or at waypoint {k}"
                else:
                    why = f"waypoint {k} needs joint speeds beyond the limits"
                return _ArmPlan(bad=k, error=f"{arm} arm: {why}")
            plan.starts.append(len(plan.samples))
            plan.samples.extend(qs)
            q = qs[-1]
            pos, rot = wp.position.copy(), goal_rot
            if wp.gripper != gripper:
                plan.events[len(plan.samples) - 1] = k
                gripper = wp.gripper
                plan.samples.extend([q] * int(np.ceil(cfg.gripper_time / dt)))
            plan.reached.append(len(plan.samples) - 1)
        return plan

    def _solve_segment(
        self,
        kin: PandaKinematics,
        q: FloatArray,
        pos: FloatArray,
        rot: Rotation,
        goal_pos: FloatArray,
        goal_rot: Rotation,
        duration: float,
    ) -> list[FloatArray] | None:
        """Joint angles at every physics step of one segment (linear position, slerped rotation,
        quintic time scaling). IK is solved every ``plan_every`` steps and at the end, each from
        the previous solution, and the steps between are interpolated in joint space (they lie
        within micrometres of the path). None if a pose has no solution or the solution jumps
        (a change of IK branch)."""
        dt, every = self.config.time_step, max(1, self.config.plan_every)
        n = int(np.ceil(duration / dt))
        solved = sorted(set(range(every - 1, n, every)) | {n - 1})  # sample indices, 0-based
        u = _smoothstep((np.asarray(solved) + 1.0) / n)
        rots = Slerp([0.0, 1.0], Rotation.concatenate([rot, goal_rot]))(u).as_matrix()
        points = pos + u[:, None] * (goal_pos - pos)
        knots_t, knots_q = [-1], [q]
        for k, i in enumerate(solved):
            sol = kin.ik(points[k], rots[k], q0=q, restarts=2)
            if not sol.success or np.abs(sol.q - q).max() > 0.3:
                return None
            q = sol.q
            knots_t.append(i)
            knots_q.append(q)
        kq = np.asarray(knots_q)
        steps = np.arange(n)
        joint_path = np.column_stack([np.interp(steps, knots_t, kq[:, j]) for j in range(kq.shape[1])])
        return list(joint_path)

    @_locked
    def check(self, arm: Arm, waypoints: list[Waypoint]) -> tuple[int | None, str]:
        """Would ``execute`` accept this waypoint list for ``arm`` from where the arm is now?
        Plans it exactly as ``execute`` does (IK at every physics step, joint speeds within
        limits) without moving anything. Returns (None, "") or (the first refused waypoint, why)."""
        self._arm(arm)
        wps = list(waypoints)
        if not wps:
            return None, ""
        plan = self._plan_arm(arm, wps)
        return plan.bad, plan.error

    @_locked
    def plan_motion(
        self, trajectories: Trajectories, syncs: Sequence[Sync] = (), check: bool = False
    ) -> Motion:
        """The motion ``execute`` would run from where the arms are now, both arms on one clock
        (syncs applied), every control step's joints, and where the grippers act; nothing moves.
        ``check``: its ``refusal`` also says the worst workspace limit it breaks. Implements
        ``app.cell.LimitedCell``."""
        plans: dict[Arm, _ArmPlan] = {}
        for arm, wps in trajectories.items():
            self._arm(arm)
            wps = list(wps)
            if not wps:
                continue
            plan = self._plan_arm(arm, wps)
            if plan.bad is not None:
                refusal = Refusal(
                    limit="reach", by=0.0, arm=arm, waypoint=plan.bad, time=0.0, detail=plan.error
                )
                return Motion(dt=self.config.time_step, arms={}, refusal=refusal)
            plans[arm] = plan
        _hold_for(plans, check_syncs({arm: len(p.starts) for arm, p in plans.items()}, syncs))
        length = max((len(p.samples) for p in plans.values()), default=1)
        dt = self.config.time_step
        arms = {arm: self._sweep(arm, plans.get(arm), trajectories.get(arm, ()), length) for arm in ARMS}
        events = sorted(
            (
                MotionEvent(
                    time=i * dt,
                    arm=arm,
                    waypoint=k,
                    gripper=trajectories[arm][k].gripper,
                    position=tuple(float(v) for v in trajectories[arm][k].position),
                )
                for arm, p in plans.items()
                for i, k in p.events.items()
            ),
            key=lambda e: e.time,
        )
        refusal = None
        if check:
            if self._checker is None:
                bases = {arm: self._kin[arm].base for arm in ARMS}
                urdf = coarse_panda_urdf() if self.config.coarse_visuals else PANDA_URDF
                self._checker = MotionChecker(urdf, bases, self.config.table, self.config.limits)
            refusal = self._checker.check(arms, dt)
        return Motion(dt=dt, arms=arms, events=tuple(events), refusal=refusal)

    @_locked
    def check_motion(self, trajectories: Trajectories, syncs: Sequence[Sync] = ()) -> Refusal | None:
        """The worst workspace limit (``app.sim.limits``: grippers above the table top, the arms
        apart, every pose reachable) the motion would break, planned exactly as ``execute`` would
        run it from where the arms are now, both arms together in time; None when it breaks none.
        Implements ``app.cell.LimitedCell``; nothing moves."""
        return self.plan_motion(trajectories, syncs, check=True).refusal

    def _sweep(
        self, arm: Arm, plan: _ArmPlan | None, waypoints: Sequence[Waypoint], length: int
    ) -> ArmMotion:
        """One arm's joints and finger opening at every control step of a planned motion, and the
        waypoint each step heads to (an arm with no plan holds where it is)."""
        s = self._arms[arm]
        shut = 2.0 * self.config.rope_radius  # fingers closed on the rope
        if plan is None:
            q = np.repeat(s.q_cmd[None], length, axis=0)
            width = shut if s.gripper == "closed" else 0.08
            return ArmMotion(q, np.full(length, width), np.zeros(length, dtype=int))
        toward = np.zeros(length, dtype=int)
        for k, start in enumerate(plan.starts):
            end = plan.starts[k + 1] if k + 1 < len(plan.starts) else length
            toward[start:end] = k
        closed = np.full(length, s.gripper == "closed")
        for i, k in sorted(plan.events.items()):  # each gripper event changes it from then on
            closed[i:] = waypoints[k].gripper == "closed"
        return ArmMotion(stack(plan.samples, length), np.where(closed, shut, 0.08), toward)

    @_locked
    def execute(
        self,
        trajectories: Trajectories,
        timeout: float = 60.0,
        syncs: Sequence[Sync] = (),
        stop: threading.Event | None = None,
        on_tick: Callable[[], None] | None = None,
        tick_every: float = 0.1,
    ) -> Outcome:
        """Run a waypoint list per arm, both arms at once, and wait until done.

        Positions are interpolated linearly and rotations by slerp between neighbouring
        waypoints (starting from the current setpoint), with a quintic time scaling whose peak
        speeds are ``move_speed`` and ``move_turn``; every physics step's pose is solved by IK
        beforehand, so an unreachable pose fails with ``ik_failed`` before anything moves. A
        waypoint whose gripper state differs from the current one closes or opens the gripper
        there. Each arm runs on its own time, except that an arm held by a sync
        (``ropecpd.Sync``: indices into these lists) stays where it is until the other arm has
        reached the awaited waypoint and acted its gripper there. ``timed_out`` when an arm is not
        within ``reach_tol`` of its last waypoint by ``timeout`` simulated seconds (blocked, or a
        trajectory longer than the timeout). ``stopped`` within a control step of ``stop`` being
        set (from any thread: it is read without the cell's lock); the arms hold where they are.
        ``on_tick()`` runs every ``tick_every`` simulated seconds of the motion and of the settling
        after it, under the cell's lock (it may read the cell: the lock is re-entrant).
        """
        cfg = self.config
        plans: dict[Arm, _ArmPlan] = {}
        for arm, wps in trajectories.items():
            self._arm(arm)
            wps = list(wps)
            for i, w in enumerate(wps):
                if not isinstance(w, Waypoint):
                    raise TypeError(f"{arm} waypoint {i} is a {type(w).__name__}, expected Waypoint")
                if w.arm != arm:
                    raise ValueError(f"{arm} waypoint {i} is a waypoint of the {w.arm} arm")
            if not wps:
                continue
            plan = self._plan_arm(arm, wps)
            if plan.bad is not None:
                return Outcome(status="ik_failed", detail=plan.error, arm=arm, waypoint=plan.bad)
            plans[arm] = plan
        self._unpark(list(plans))  # as planned: parked arms start from their rest posture
        counts = {arm: len(p.starts) for arm, p in plans.items()}
        _hold_for(plans, check_syncs(counts, syncs))
        for arm in plans:
            self._arms[arm].target_pos = self._arms[arm].target_rot = None
        start = self.time
        log: list[GraspEvent] = []
        length = max((len(p.samples) for p in plans.values()), default=0)
        limit = int(round(timeout / cfg.time_step))
        dt = cfg.time_step
        every = max(1, int(round(tick_every / cfg.time_step)))
        for i in range(min(length, limit)):
            if on_tick is not None and i % every == every - 1:
                on_tick()
            if stop is not None and stop.is_set():
                for arm in plans:
                    s = self._arms[arm]
                    p, r = s.kin.fk(s.q_cmd)
                    s.set_pos, s.set_rot = p, Rotation.from_matrix(r)
                    self._command(arm)
                return Outcome(
                    status="stopped",
                    detail=f"stopped {i * dt:.2f} s into the motion",
                    events=tuple(log),
                    duration=self.time - start,
                )
            for arm, plan in plans.items():
                samples, events = plan.samples, plan.events
                if i >= len(samples):
                    continue
                s = self._arms[arm]
                prev = s.q_cmd
                s.q_cmd = samples[i]
                self._command(arm, (s.q_cmd - prev) / dt)
                if i in events:
                    k = events[i]
                    wp = trajectories[arm][k]
                    if wp.gripper == "closed":
                        grasped = self.close_gripper(arm)
                    else:
                        self.open_gripper(arm)
                        grasped = False
                    log.append(
                        GraspEvent(arm=arm, waypoint=k, gripper=wp.gripper, grasped=grasped, time=self.time)
                    )
            self._physics_step()
        for arm in plans:
            s = self._arms[arm]
            last = trajectories[arm][len(trajectories[arm]) - 1]
            s.set_pos = last.position.copy()
            s.set_rot = Rotation.from_matrix(last.rotation)
            self._command(arm)
        if length > limit:
            return Outcome(
                status="timed_out",
                detail=f"the trajectories take {length * dt:.1f} s, over the {timeout:.1f} s timeout",
                events=tuple(log),
                duration=self.time - start,
            )
        # let the arms settle onto their last waypoint
        pending = set(plans)
        ticks = 0
        while pending and self.time - start < timeout:
            for arm in list(pending):
                last = trajectories[arm][len(trajectories[arm]) - 1]
                if self._at(arm, last):
                    pending.discard(arm)
            if pending:
                self._tick()
                ticks += 1
                if on_tick is not None and ticks % every == 0:
                    on_tick()
        if pending:
            arm = sorted(pending)[0]
            err = np.linalg.norm(self.pose(arm).position - trajectories[arm][-1].position)
            return Outcome(
                status="timed_out",
                detail=f"{arm} arm is {err * 100:.1f} cm from its last waypoint after {timeout:.1f} s",
                arm=arm,
                waypoint=len(trajectories[arm]) - 1,
                events=tuple(log),
                duration=self.time - start,
            )
        return Outcome(
            status="reached",
            detail="every arm reached its last waypoint",
            events=tuple(log),
            duration=self.time - start,
        )

    def _at(self, arm: Arm, wp: Waypoint) -> bool:
        pose = self.pose(arm)
        dp = float(np.linalg.norm(pose.position - wp.position))
        da = float(Rotation.from_matrix(pose.rotation.T @ wp.rotation).magnitude())
        return dp <= self.config.reach_tol[0] and da <= self.config.reach_tol[1]

    # ----------------------------------------------------------------- camera
    @_locked
    def cloud(self, target: int | None = 200) -> Cloud:
        """Render the camera, segment the red rope, add depth noise, and return world points
        downsampled by a voxel grid to about ``target`` points (None: all rope pixels)."""
        return self.cloud_and_depth(target)[0]

    @_locked
    def cloud_and_depth(self, target: int | None = 200) -> tuple[Cloud, FloatArray]:
        """:meth:`cloud` and the (H, W) metric depth image, metres, it was made from (one render;
        the depth is noise-free, the cloud's points carry the camera's depth noise). With
        ``config.camera`` (:meth:`CameraModel.depth_view`) the depth tells a tracker which of its
        nodes something hides from the camera."""
        rgb, depth = render(self.config.camera, self._client)
        self._frames += 1
        self._image = CameraImage(rgb, self._camera_to_world)
        points, colours = rope_cloud(self.config.camera, rgb, depth, self._noise_rng, target=target)
        return Cloud(points, colours, self.time), depth

    def last_image(self) -> CameraImage | None:
        """The colour image the last cloud came from (``app.cell.ImageCell``)."""
        return self._image

    @_locked
    def cloud_and_view(self, target: int | None = 200) -> tuple[Cloud, DepthImage]:
        """:meth:`cloud_and_depth` with the depth as the camera's :class:`ropecpd.DepthImage`
        (:meth:`CameraModel.depth_view`); implements ``app.cell.DepthCell``."""
        cloud, depth = self.cloud_and_depth(target)
        return cloud, self.config.camera.depth_view(depth)

    def tracking_hints(self) -> TrackingHints:
        """The rope's nodes and radius, the camera's centre, and how far the rope goes on past
        its end nodes: ``ground_truth`` gives the centres of ``rope_nodes`` capsules of
        ``rope_length / rope_nodes`` each (``rope_centreline`` places them so), so the rope
        ends half a capsule past each end node."""
        cfg = self.config
        piece = cfg.rope_length / cfg.rope_nodes
        inset = 0.5 * (cfg.rope_length - (cfg.rope_nodes - 1) * piece) / piece
        return TrackingHints(
            nodes=cfg.rope_nodes, radius=cfg.rope_radius, end_inset=inset, camera=cfg.camera.eye
        )

    @_locked
    def camera_image(self) -> tuple[npt.NDArray[np.uint8], FloatArray]:
        """(H, W, 3) uint8 RGB and (H, W) noise-free metric depth, metres."""
        return render(self.config.camera, self._client)
