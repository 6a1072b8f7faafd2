"""Taught-task value types: waypoints, per-arm trajectories, sync points, scenarios (taught steps,
recoveries).

This is the one model of a step: the planner plans with it, the task library stores it, the
service and the recordings convert it at their edges. All are immutable and validated on
construction. Positions are metres in the world frame (z up).
Rotations are held as 3x3 matrices; ``to_dict`` writes them as scalar-last quaternions
``[x, y, z, w]`` (scipy's ``Rotation.as_quat`` convention) under ``"rotation"``, and ``from_dict``
accepts that or a nested 3x3 list. ``to_dict`` output is plain JSON (lists, str, int, float, None).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from types import MappingProxyType
from typing import Any, Literal

import numpy as np
from scipy.spatial.transform import Rotation, Slerp

from .checks import as_points, positive, positive_int

Arm = Literal["left", "right"]
Gripper = Literal["open", "closed"]
Kind = Literal["step", "recovery"]
ARMS: tuple[str, ...] = ("left", "right")
GRIPPERS: tuple[str, ...] = ("open", "closed")
KINDS: tuple[str, ...] = ("step", "recovery")
ROTATION_FORMAT = "quaternion_xyzw"
"""How ``to_dict`` writes rotations: scalar-last unit quaternions."""
ORTHONORMAL_TOL = 1e-6
"""Largest |R^T R - I| entry accepted for a rotation matrix."""


def _frozen(a: np.ndarray) -> np.ndarray:
    a = np.array(a, dtype=np.float64, copy=True)
    a.setflags(write=False)
    return a


def as_position(name: str, value: object) -> np.ndarray:
    """``value`` as a finite (3,) float64 array (metres), or ``ValueError``."""
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be 3 numbers: {exc}") from None
    if arr.shape != (3,):
        raise ValueError(f"{name} must have shape (3,), got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def as_rotation(name: str, value: object) -> np.ndarray:
    """``value`` (3x3 matrix or scalar-last quaternion [x, y, z, w]) as a proper 3x3 rotation.

    A matrix must be orthonormal to ``ORTHONORMAL_TOL`` with det +1; a quaternion must be finite
    and nonzero (it is normalised).
    """
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be a 3x3 matrix or a quaternion [x, y, z, w]: {exc}") from None
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    if arr.shape == (4,):
        n = float(np.linalg.norm(arr))
        if n < 1e-12:
            raise ValueError(f"{name} is a zero quaternion")
        return Rotation.from_quat(arr / n).as_matrix()
    if arr.shape != (3, 3):
        raise ValueError(f"{name} must be a 3x3 matrix or a quaternion [x, y, z, w], got shape {arr.shape}")
    err = float(np.abs(arr.T @ arr - np.eye(3)).max())
    if err > ORTHONORMAL_TOL:
        raise ValueError(f"{name} is not orthonormal (max |R^T R - I| = {err:.2g})")
    if np.linalg.det(arr) < 0:
        raise ValueError(f"{name} is a reflection (det -1), not a rotation")
    return arr


def _choice(name: str, value: object, allowed: tuple[str, ...]) -> str:
    if not isinstance(value, str) or value not in allowed:
        raise ValueError(f"{name} must be one of {', '.join(allowed)}; got {value!r}")
    return value


@dataclass(frozen=True, eq=False)
class Waypoint:
    """One end-effector pose of one arm and its gripper command at that pose.

    position (3,) metres, world frame; rotation (3, 3) world-from-gripper; gripper 'open'/'closed'.
    """

    arm: str
    position: np.ndarray
    rotation: np.ndarray
    gripper: str = "open"

    def __post_init__(self) -> None:
        object.__setattr__(self, "arm", _choice("arm", self.arm, ARMS))
        object.__setattr__(self, "gripper", _choice("gripper", self.gripper, GRIPPERS))
        object.__setattr__(self, "position", _frozen(as_position("position", self.position)))
        object.__setattr__(self, "rotation", _frozen(as_rotation("rotation", self.rotation)))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Waypoint):
            return NotImplemented
        return (
            self.arm == other.arm
            and self.gripper == other.gripper
            and np.array_equal(self.position, other.position)
            and np.array_equal(self.rotation, other.rotation)
        )

    __hash__ = None  # type: ignore[assignment]

    @property
    def quaternion(self) -> np.ndarray:
        """(4,) scalar-last unit quaternion [x, y, z, w] of ``rotation``."""
        return Rotation.from_matrix(self.rotation).as_quat()

    def to_dict(self) -> dict[str, Any]:
        return {
            "arm": self.arm,
            "position": [float(v) for v in self.position],
            "rotation": [float(v) for v in self.quaternion],
            "gripper": self.gripper,
        }

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Waypoint:
        """From ``to_dict`` output; ``rotation`` may be [x, y, z, w] or a nested 3x3 list."""
        if not isinstance(d, Mapping):
            raise ValueError(f"a waypoint must be an object, got {type(d).__name__}")
        missing = [k for k in ("arm", "position", "rotation") if k not in d]
        if missing:
            raise ValueError(f"waypoint is missing {', '.join(missing)}")
        return Waypoint(d["arm"], d["position"], d["rotation"], d.get("gripper", "open"))


@dataclass(frozen=True)
class TrajectorySamples:
    """A trajectory sampled densely. P samples; waypoints are always among them."""

    positions: np.ndarray  # (P, 3) metres
    rotations: np.ndarray  # (P, 3, 3)
    grippers: tuple[str, ...]  # (P,) command in force from each sample on
    waypoint: np.ndarray  # (P,) int: index of the waypoint a sample is, -1 between waypoints

    def __len__(self) -> int:
        return self.positions.shape[0]


@dataclass(frozen=True, eq=False)
class Trajectory:
    """Waypoints of one arm, executed as linear positions and slerped rotations between neighbours.

    The gripper command of a waypoint takes effect at that waypoint and holds until the next one
    (so opening or closing happens exactly at the taught pose, never in between).
    """

    waypoints: tuple[Waypoint, ...]

    def __init__(self, waypoints: Iterable[Waypoint]) -> None:
        wps = tuple(waypoints)
        if not wps:
            raise ValueError("a trajectory needs at least one waypoint")
        for i, w in enumerate(wps):
            if not isinstance(w, Waypoint):
                raise ValueError(f"waypoints[{i}] is a {type(w).__name__}, not a Waypoint")
            if w.arm != wps[0].arm:
                raise ValueError(f"waypoints[{i}] is for arm {w.arm!r}, waypoints[0] for {wps[0].arm!r}")
        object.__setattr__(self, "waypoints", wps)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Trajectory):
            return NotImplemented
        return self.waypoints == other.waypoints

    __hash__ = None  # type: ignore[assignment]

    def __len__(self) -> int:
        return len(self.waypoints)

    @property
    def arm(self) -> str:
        return self.waypoints[0].arm

    @property
    def positions(self) -> np.ndarray:
        """(K, 3) waypoint positions, metres."""
        return np.stack([w.position for w in self.waypoints])

    @property
    def rotations(self) -> np.ndarray:
        """(K, 3, 3) waypoint rotations."""
        return np.stack([w.rotation for w in self.waypoints])

    @property
    def grippers(self) -> tuple[str, ...]:
        return tuple(w.gripper for w in self.waypoints)

    @property
    def length(self) -> float:
        """Path length through the waypoint positions, metres."""
        return float(np.linalg.norm(np.diff(self.positions, axis=0), axis=1).sum())

    @staticmethod
    def from_poses(
        arm: str, positions: np.ndarray, rotations: np.ndarray, grippers: Iterable[str]
    ) -> Trajectory:
        """From positions (K, 3) metres, rotations (K, 3, 3) and K gripper commands."""
        P = as_points("positions", positions, dims=(3,))
        R = np.asarray(rotations, dtype=np.float64)
        g = list(grippers)
        if R.shape != (len(P), 3, 3) or len(g) != len(P):
            raise ValueError(
                f"positions {P.shape}, rotations {R.shape} and {len(g)} grippers"
                " do not describe the same K poses"
            )
        return Trajectory(Waypoint(arm, P[k], R[k], g[k]) for k in range(len(P)))

    def sample(self, spacing: float | None = None, count: int | None = None) -> TrajectorySamples:
        """Interpolated poses: every segment cut into ceil(length / ``spacing``) equal steps, or
        ``count`` samples in all (at least one per waypoint) shared out by segment length.

        Pure rotations (zero-length segments) get one step under ``spacing``. With neither given,
        the waypoints themselves are returned.
        """
        K = len(self.waypoints)
        P, R = self.positions, self.rotations
        seg = np.linalg.norm(np.diff(P, axis=0), axis=1)
        if spacing is not None and count is not None:
            raise ValueError("give spacing or count, not both")
        if spacing is not None:
            spacing = positive("spacing", spacing)
            steps = np.maximum(1, np.ceil(seg / spacing - 1e-9)).astype(int)
        elif count is not None:
            count = positive_int("count", count)
            if count < K:
                raise ValueError(f"count must be at least the number of waypoints ({K}), got {count}")
            steps = np.ones(K - 1, dtype=int)
            extra = count - K
            if K > 1 and extra > 0:
                total = float(seg.sum())
                share = seg / total * extra if total > 0 else np.full(K - 1, extra / (K - 1))
                add = np.floor(share).astype(int)
                left = extra - int(add.sum())
                add[np.argsort(-(share - add), kind="stable")[:left]] += 1
                steps += add
        else:
            steps = np.ones(K - 1, dtype=int)
        if K > 1 and int(steps.sum()) + 1 > 10_000_000:
            raise ValueError("too many samples requested")
        pos, rot, grip, wp = [P[:1]], [R[:1]], [self.waypoints[0].gripper], [0]
        for k in range(K - 1):
            n = int(steps[k])
            u = np.arange(1, n + 1) / n
            pos.append(P[k] + u[:, None] * (P[k + 1] - P[k]))
            slerp = Slerp([0.0, 1.0], Rotation.from_matrix(R[k : k + 2]))
            rk = slerp(u).as_matrix()
            rk[-1] = R[k + 1]  # exact at the waypoint
            rot.append(rk)
            grip.extend([self.waypoints[k].gripper] * (n - 1) + [self.waypoints[k + 1].gripper])
            wp.extend([-1] * (n - 1) + [k + 1])
        return TrajectorySamples(np.concatenate(pos), np.concatenate(rot), tuple(grip), np.asarray(wp))

    def to_dict(self) -> dict[str, Any]:
        return {"arm": self.arm, "waypoints": [w.to_dict() for w in self.waypoints]}

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Trajectory:
        if not isinstance(d, Mapping) or not isinstance(d.get("waypoints"), list):
            raise ValueError("a trajectory must be an object with a list 'waypoints'")
        traj = Trajectory(Waypoint.from_dict(w) for w in d["waypoints"])
        if "arm" in d and d["arm"] != traj.arm:
            raise ValueError(f"trajectory arm {d['arm']!r} differs from its waypoints' arm {traj.arm!r}")
        return traj


@dataclass(frozen=True)
class Sync:
    """Two arms in time: ``arm`` starts towards its waypoint ``waypoint`` only once ``after_arm``
    has reached its waypoint ``after_waypoint`` (and acted its gripper there).

    Indices count each arm's own waypoints from 0. Without syncs the arms run at once, each on its
    own time. Example, one arm holds a strand up while the other passes the free end under it:
    the passing arm's first waypoint under the strand waits for the holding arm's lift, and the
    holding arm's lowering waits for the passing arm's last waypoint beyond it.
    """

    arm: str
    waypoint: int
    after_arm: str
    after_waypoint: int

    def __post_init__(self) -> None:
        _choice("sync arm", self.arm, ARMS)
        _choice("sync after_arm", self.after_arm, ARMS)
        if self.arm == self.after_arm:
            raise ValueError(f"a sync joins two arms; both are {self.arm!r}")
        for name in ("waypoint", "after_waypoint"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int | np.integer) or int(v) < 0:
                raise ValueError(f"sync {name} must be an integer >= 0, got {v!r}")
            object.__setattr__(self, name, int(v))

    def to_dict(self) -> dict[str, Any]:
        return {
            "arm": self.arm,
            "waypoint": self.waypoint,
            "after_arm": self.after_arm,
            "after_waypoint": self.after_waypoint,
        }

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Sync:
        if not isinstance(d, Mapping):
            raise ValueError(f"a sync must be an object, got {type(d).__name__}")
        missing = [k for k in ("arm", "waypoint", "after_arm", "after_waypoint") if k not in d]
        if missing:
            raise ValueError(f"sync is missing {', '.join(missing)}")
        return Sync(d["arm"], d["waypoint"], d["after_arm"], d["after_waypoint"])


def check_syncs(counts: Mapping[str, int], syncs: Iterable[Sync]) -> tuple[Sync, ...]:
    """``syncs`` as a tuple, checked against the waypoint ``counts`` per arm: every index names a
    waypoint, and no set of syncs waits in a circle (the arms would wait for each other forever).
    Raises ``ValueError`` naming the sync at fault."""
    out = tuple(syncs)
    for i, y in enumerate(out):
        if not isinstance(y, Sync):
            raise ValueError(f"syncs[{i}] is a {type(y).__name__}, not a Sync")
        for arm, k in ((y.arm, y.waypoint), (y.after_arm, y.after_waypoint)):
            if k >= counts.get(arm, 0):
                n = counts.get(arm, 0)
                raise ValueError(f"syncs[{i}]: the {arm} arm has no waypoint {k} ({n} in all)")
    # events (arm, k): reaching waypoint k; arm's waypoint k needs (arm, k - 1) and each sync's
    # awaited event. Kahn's algorithm over the events: a circle leaves events unreached.
    needs: dict[tuple[str, int], list[tuple[str, int]]] = {
        (arm, k): ([(arm, k - 1)] if k else []) for arm, n in counts.items() for k in range(n)
    }
    for y in out:
        needs[(y.arm, y.waypoint)].append((y.after_arm, y.after_waypoint))
    done: set[tuple[str, int]] = set()
    while True:
        ready = [e for e, pre in needs.items() if e not in done and all(p in done for p in pre)]
        if not ready:
            break
        done.update(ready)
    if len(done) < len(needs):
        stuck = next(y for y in out if (y.arm, y.waypoint) not in done)
        raise ValueError(
            f"the syncs wait in a circle: the {stuck.arm} arm's waypoint {stuck.waypoint} can never start"
        )
    return out


def settle_syncs(
    syncs: Sequence[Sync], lag: Callable[[Sync], float], delay: Callable[[Sync, float], None]
) -> None:
    """Delay every waiting waypoint until what it waits for is done: ``lag(y)`` says how much
    too early ``y.arm``'s waypoint ``y.waypoint`` starts for sync ``y`` (<= 0: not early) and
    ``delay(y, amount)`` moves it, and every later waypoint of that arm, that much later. Delays
    only grow, so acyclic syncs (:func:`check_syncs`) settle within ``len(syncs) + 1`` rounds."""
    for _ in range(len(syncs) + 1):
        moved = False
        for y in syncs:
            late = lag(y)
            if late > 0:
                delay(y, late)
                moved = True
        if not moved:
            return
    raise ValueError("the syncs wait in a circle")


def _json_copy(name: str, value: Mapping[str, Any]) -> Mapping[str, Any]:
    if not isinstance(value, Mapping):
        raise ValueError(f"{name} must be a mapping, got {type(value).__name__}")
    try:
        text = json.dumps(dict(value), allow_nan=False)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{name} must be JSON-serialisable (no NaN): {exc}") from None
    return MappingProxyType(json.loads(text))


@dataclass(frozen=True, eq=False)
class Scenario:
    """A taught step or a recovery: the rope state X_s (N, 3) metres and each arm's trajectory.

    name: unique within a planner. kind: 'step' (taught in order; ``index`` its position in the
    task) or 'recovery' (taught after a failure: ``failure`` is that failure's id; ``index`` its
    place among the task's recoveries). syncs: where one arm waits for the other
    (:class:`Sync`); none: each arm runs on its own time. time: when it was taught, seconds
    since the epoch (None: unknown). metadata is any JSON object (copied, read-only).
    """

    name: str
    state: np.ndarray
    trajectories: Mapping[str, Trajectory] = field(default_factory=dict)
    kind: str = "step"
    index: int | None = None
    metadata: Mapping[str, Any] = field(default_factory=dict)
    syncs: tuple[Sync, ...] = ()
    failure: str | None = None
    time: float | None = None

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name.strip():
            raise ValueError(f"scenario name must be a non-empty string, got {self.name!r}")
        object.__setattr__(self, "kind", _choice("kind", self.kind, KINDS))
        state = as_points("state", self.state, dims=(3,), min_points=2)
        object.__setattr__(self, "state", _frozen(state))
        if not isinstance(self.trajectories, Mapping):
            raise ValueError("trajectories must be a mapping arm -> Trajectory")
        trajs: dict[str, Trajectory] = {}
        for arm, tr in self.trajectories.items():
            _choice("trajectory arm", arm, ARMS)
            if not isinstance(tr, Trajectory):
                raise ValueError(f"trajectories[{arm!r}] is a {type(tr).__name__}, not a Trajectory")
            if tr.arm != arm:
                raise ValueError(f"trajectories[{arm!r}] holds waypoints of arm {tr.arm!r}")
            trajs[arm] = tr
        object.__setattr__(self, "trajectories", MappingProxyType(trajs))
        if self.index is not None:
            if isinstance(self.index, bool) or int(self.index) != self.index or int(self.index) < 0:
                raise ValueError(f"index must be an integer >= 0 or None, got {self.index!r}")
            object.__setattr__(self, "index", int(self.index))
        object.__setattr__(self, "metadata", _json_copy("metadata", self.metadata))
        counts = {arm: len(tr) for arm, tr in trajs.items()}
        object.__setattr__(self, "syncs", check_syncs(counts, self.syncs))
        if self.failure is not None and (not isinstance(self.failure, str) or not self.failure):
            raise ValueError(f"failure must be a failure id (a non-empty string), got {self.failure!r}")
        if self.time is not None:
            t = float(self.time)
            if not np.isfinite(t):
                raise ValueError(f"time must be finite or None, got {self.time!r}")
            object.__setattr__(self, "time", t)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Scenario):
            return NotImplemented
        return self.to_dict() == other.to_dict()

    __hash__ = None  # type: ignore[assignment]

    @property
    def n_nodes(self) -> int:
        return self.state.shape[0]

    def waypoint_counts(self) -> dict[str, int]:
        """{arm: waypoints} of the arms that have a trajectory."""
        return {arm: len(tr) for arm, tr in self.trajectories.items()}

    def to_dict(self) -> dict[str, Any]:
        """Plain-JSON form; rotations as scalar-last quaternions (``rotation_format``)."""
        return {
            "name": self.name,
            "kind": self.kind,
            "index": self.index,
            "state": [[float(v) for v in p] for p in self.state],
            "trajectories": {arm: tr.to_dict() for arm, tr in self.trajectories.items()},
            "metadata": json.loads(json.dumps(dict(self.metadata))),
            "syncs": [y.to_dict() for y in self.syncs],
            "failure": self.failure,
            "time": self.time,
            "rotation_format": ROTATION_FORMAT,
        }

    @staticmethod
    def from_dict(d: Mapping[str, Any]) -> Scenario:
        """From ``to_dict`` output (``rotation_format`` 'quaternion_xyzw' or 'matrix' if given)."""
        if not isinstance(d, Mapping):
            raise ValueError(f"a scenario must be an object, got {type(d).__name__}")
        fmt = d.get("rotation_format", ROTATION_FORMAT)
        if fmt not in (ROTATION_FORMAT, "matrix"):
            raise ValueError(f"rotation_format must be {ROTATION_FORMAT!r} or 'matrix', got {fmt!r}")
        for k in ("name", "state"):
            if k not in d:
                raise ValueError(f"scenario is missing {k!r}")
        trajs = d.get("trajectories", {})
        if not isinstance(trajs, Mapping):
            raise ValueError("trajectories must be an object arm -> trajectory")
        return Scenario(
            name=d["name"],
            state=d["state"],
            trajectories={arm: Trajectory.from_dict(t) for arm, t in trajs.items()},
            kind=d.get("kind", "step"),
            index=d.get("index"),
            metadata=d.get("metadata", {}),
            syncs=tuple(Sync.from_dict(y) for y in d.get("syncs", ())),
            failure=d.get("failure"),
            time=d.get("time"),
        )
