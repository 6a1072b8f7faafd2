"""Workspace limits of a two-arm motion, checked over its whole sweep before anything moves.

A motion is checked as the cell would run it: both arms' joint targets at every control step,
the two arms together in time (syncs included), against the cell's own collision shapes, in a
pybullet client of its own that holds only the two arms and the table (kinematic: joints are set,
nothing is simulated). Three limits (:class:`Limits`):

* **table**: no part of a gripper comes within ``table`` of the table top, except its fingertips,
  which go down to the rope to grasp it (a rope lies on the table: its centre is a radius above
  the top) and may come down to ``fingertips`` above the top, never into it;
* **arms**: no link of one arm comes within ``arms`` of a link of the other;
* **reach**: every pose has an IK solution within the joint speed limits (the cell's planner
  refuses it before this check runs).

A refusal says which limit, by how much, at which waypoint of which arm, and when.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pybullet as pb
from scipy.spatial.transform import Rotation

from app.cell import ArmMotion, Refusal, Table

FloatArray = npt.NDArray[np.float64]

HAND_LINK = 8
FINGER_LINKS = (9, 10)
ARM_JOINTS = tuple(range(7))


@dataclass(frozen=True)
class Limits:
    """Clearances, metres: ``table`` between a gripper's hand and the table top; ``fingertips``
    the least its fingers keep above the top; ``arms`` between the arms. ``every``: check every
    this many control steps (1: all of them)."""

    table: float = 0.005
    fingertips: float = 0.0005
    arms: float = 0.03
    every: int = 1


class MotionChecker:
    """The two arms and the table in a pybullet client of their own, posed step by step."""

    def __init__(self, urdf: str, bases: Mapping[str, FloatArray], table: Table, limits: Limits = Limits()):
        self.limits = limits
        self.table = table
        self._client = pb.connect(pb.DIRECT)
        c = self._client
        self._arms: dict[str, int] = {}
        for arm, base in bases.items():
            quat = Rotation.from_matrix(np.asarray(base)[:3, :3]).as_quat()
            at = np.asarray(base)[:3, 3].tolist()
            self._arms[arm] = pb.loadURDF(urdf, at, quat.tolist(), useFixedBase=True, physicsClientId=c)
        half = [*table.half, 0.5 * table.thickness]
        shape = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=c)
        self._table = pb.createMultiBody(0.0, shape, -1, [0.0, 0.0, table.top - half[2]], physicsClientId=c)

    def close(self) -> None:
        if self._client is not None and pb.isConnected(self._client):
            pb.disconnect(self._client)
        self._client = None

    def _pose(self, arm: str, q: FloatArray, opening: float) -> None:
        c, body = self._client, self._arms[arm]
        for j, v in zip(ARM_JOINTS, q, strict=True):
            pb.resetJointState(body, j, float(v), physicsClientId=c)
        for j in FINGER_LINKS:
            pb.resetJointState(body, j, 0.5 * float(opening), physicsClientId=c)

    def _clearance(self, body_a: int, body_b: int, reach: float, link: int | None = None) -> float:
        """Least distance between the two bodies (or one link of the first) if below ``reach``."""
        kw = {} if link is None else {"linkIndexA": link}
        pts = pb.getClosestPoints(body_a, body_b, reach, physicsClientId=self._client, **kw)
        return min((p[8] for p in pts), default=np.inf)

    def check(self, sweeps: Mapping[str, ArmMotion], dt: float) -> Refusal | None:
        """The worst break of a limit over the whole motion, the arms posed as ``sweeps`` say at
        every step (each arm's last pose held once its motion ends); None when there is none.
        ``dt``: seconds per step."""
        lim = self.limits
        steps = max(len(s.joints) for s in sweeps.values())
        names = list(sweeps)
        worst: Refusal | None = None
        for t in range(0, steps, max(1, lim.every)):
            at = {arm: min(t, len(s.joints) - 1) for arm, s in sweeps.items()}
            for arm, s in sweeps.items():
                self._pose(arm, s.joints[at[arm]], s.fingers[at[arm]])
            pb.performCollisionDetection(physicsClientId=self._client)
            for arm, s in sweeps.items():
                k = at[arm]
                need = {HAND_LINK: lim.table, **{link: lim.fingertips for link in FINGER_LINKS}}
                for link, margin in need.items():
                    d = self._clearance(self._arms[arm], self._table, margin, link)
                    if d < margin and (worst is None or margin - d > worst.by):
                        part = "hand" if link == HAND_LINK else "fingertips"
                        wp = int(s.waypoint[k])
                        worst = Refusal(
                            limit="table",
                            by=float(margin - d),
                            arm=arm,
                            waypoint=wp,
                            time=t * dt,
                            detail=(
                                f"{arm} arm, on the way to waypoint {wp}: its {part} would reach "
                                f"{d * 1000:+.1f} mm from the table top, {(margin - d) * 1000:.1f} mm past "
                                f"the {margin * 1000:.1f} mm limit ({t * dt:.1f} s in)"
                            ),
                        )
            if len(names) == 2:
                a, b = names
                d = self._clearance(self._arms[a], self._arms[b], lim.arms)
                if d < lim.arms and (worst is None or lim.arms - d > worst.by):
                    wp = int(sweeps[a].waypoint[at[a]])
                    worst = Refusal(
                        limit="arms",
                        by=float(lim.arms - d),
                        arm=a,
                        waypoint=wp,
                        time=t * dt,
                        detail=(
                            f"the arms would come {max(d, 0.0) * 100:.1f} cm apart, "
                            f"{(lim.arms - d) * 100:.1f} cm inside the {lim.arms * 100:.0f} cm limit "
                            f"({a} arm on the way to waypoint {wp}, {t * dt:.1f} s in)"
                        ),
                    )
        return worst


def stack(rows: Sequence[FloatArray], length: int) -> FloatArray:
    """Rows (each (7,)) as a (length, 7) array, the last one held to the end."""
    A = np.asarray(rows, dtype=np.float64)
    if len(A) >= length:
        return A[:length]
    return np.vstack([A, np.repeat(A[-1:], length - len(A), axis=0)])
