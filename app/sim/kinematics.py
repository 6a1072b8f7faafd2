"""Franka Panda kinematics with pinocchio: forward kinematics and damped least-squares IK.

The model (fixed description, built once) is kept apart from the scratch data, as pinocchio does.
The fingers are locked, so the reduced model has the 7 arm joints only. Poses are of the frame
``panda_grasptarget`` (between the fingertips) and are expressed in the world frame, given the
arm's base placement. Rotations are 3x3 matrices.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace

import numpy as np
import numpy.typing as npt
import pinocchio as pin
import pybullet_data
from scipy.linalg.lapack import dposv

FloatArray = npt.NDArray[np.float64]

PANDA_URDF = os.path.join(pybullet_data.getDataPath(), "franka_panda", "panda.urdf")
EE_FRAME = "panda_grasptarget"
ARM_JOINTS = tuple(f"panda_joint{i}" for i in range(1, 8))
FINGER_JOINTS = ("panda_finger_joint1", "panda_finger_joint2")
# A comfortable configuration: gripper pointing down in front of the base.
_EYE3 = np.eye(3)
_EYE6 = np.eye(6)
HOME = np.array([0.0, -0.785398, 0.0, -2.356194, 0.0, 1.570796, 0.785398])
"""The Panda's home posture: the arms start there (tool 0.31 m out from the base, 0.49 m up)."""
REST = HOME + np.array([0.0, -0.35, 0.0, -0.25, 0.0, 0.0, 0.0])
"""Where an arm waits between steps: the home posture folded a little back over its base (tool
0.23 m out, 0.46 m up), out of the camera's view of the rope as the home posture is (the same
cloud points on straight, bent and random ropes) and out of the other arm's way: at home, the
right arm lifting the rope's end 20 cm over its middle (the ``loop`` task's last step) passes
within 1.1-1.9 cm of the left hand, inside the 3 cm the arms keep apart (``app.sim.limits``;
seeds 4100 and 4102); from this posture it clears it. Folded further (tool 0.20 m out, 0.40 m
up) the way back to it from low poses near the base leaves the straight line IK can follow, and
an arm was seen stuck 16 cm above the table."""
PARK = REST + np.array([1.6, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0])
"""Where an arm is parked while the other works: the rest posture turned beside its base, the tool
0.5 m from the table's centre line and beyond the table's edge, out of the camera's view and of
the other arm's reach. Reached from the rest posture, and left for it, in joint space (a turn of
the first joint): a straight line of the tool between them would pass over the base, where IK
cannot follow it. From the rest posture, the right arm lifting the rope's end 20 cm over its
middle towards the left arm's side (the ``loop`` task's last step, seed 9016) came 0.7 cm from the
left hand."""


@dataclass(frozen=True)
class IKResult:
    """Outcome of one inverse-kinematics solve.

    q: (7,) joint angles, radians (the best found, even on failure).
    success: the pose error is within the requested tolerances.
    position_error: metres; rotation_error: radians (of the best q).
    iterations: total iterations over all restarts; restarts: restarts used (0 = first try).
    """

    q: FloatArray
    success: bool
    position_error: float
    rotation_error: float
    iterations: int
    restarts: int


class PandaKinematics:
    """FK and IK of one Panda arm placed at ``base`` (4x4 base-to-world transform)."""

    def __init__(self, base: npt.ArrayLike | None = None, urdf: str = PANDA_URDF) -> None:
        full = pin.buildModelFromUrdf(urdf)
        lock = [full.getJointId(name) for name in FINGER_JOINTS]
        self.model: pin.Model = pin.buildReducedModel(full, lock, pin.neutral(full))
        self.data: pin.Data = self.model.createData()
        self.frame_id: int = self.model.getFrameId(EE_FRAME)
        self.lower: FloatArray = np.array(self.model.lowerPositionLimit, dtype=np.float64)
        self.upper: FloatArray = np.array(self.model.upperPositionLimit, dtype=np.float64)
        self.velocity_limit: FloatArray = np.array(self.model.velocityLimit, dtype=np.float64)
        b = np.eye(4) if base is None else np.asarray(base, dtype=np.float64)
        if b.shape != (4, 4):
            raise ValueError(f"base must be a (4, 4) transform, got {b.shape}")
        self.base: FloatArray = b
        self._base_se3 = pin.SE3(b[:3, :3].copy(), b[:3, 3].copy())
        self._base_inv = self._base_se3.inverse()
        pin.framesForwardKinematics(self.model, self.data, HOME)
        self._home_rotation: FloatArray = np.array(self.data.oMf[self.frame_id].rotation)

    @property
    def nq(self) -> int:
        return int(self.model.nq)

    def fk(self, q: npt.ArrayLike) -> tuple[FloatArray, FloatArray]:
        """Grasp-target pose for joint angles q (7,) radians: position (3,) m, rotation (3, 3), world."""
        qq = np.asarray(q, dtype=np.float64)
        if qq.shape != (self.nq,):
            raise ValueError(f"q must have shape ({self.nq},), got {qq.shape}")
        pin.framesForwardKinematics(self.model, self.data, qq)
        m = self._base_se3 * self.data.oMf[self.frame_id]
        return np.array(m.translation), np.array(m.rotation)

    def ik(
        self,
        position: npt.ArrayLike,
        rotation: npt.ArrayLike,
        q0: npt.ArrayLike | None = None,
        *,
        pos_tol: float = 1e-4,
        rot_tol: float = 1e-3,
        max_iter: int = 60,
        restarts: int = 8,
        rng: np.random.Generator | None = None,
    ) -> IKResult:
        """Solve for joint angles reaching a grasp-target pose.

        Damped least squares on the SE(3) log error (``log6``) with the LOCAL frame Jacobian
        mapped through ``Jlog6``; joint limits enforced by clipping each step. When a start does
        not converge, it restarts from the home posture and then from random postures within
        the limits. Failure is reported, never hidden: check ``success``.

        Args:
            position: (3,) target position, metres, world frame.
            rotation: (3, 3) target rotation matrix, world frame.
            q0: (7,) start joint angles, radians (default: home posture).
            pos_tol: accepted position error, metres. rot_tol: accepted rotation error, radians.
            max_iter: iterations per start. restarts: extra starts after the first.
            rng: source of random restarts (default: a fixed seed, so results are repeatable).
        """
        p = np.asarray(position, dtype=np.float64)
        r = np.asarray(rotation, dtype=np.float64)
        if p.shape != (3,) or r.shape != (3, 3):
            raise ValueError(f"position must be (3,) and rotation (3, 3), got {p.shape} and {r.shape}")
        if not (np.isfinite(p.sum()) and np.isfinite(r.sum())):
            raise ValueError("target pose contains NaN or inf")
        if float(np.abs(r @ r.T - _EYE3).max()) > 1e-3 or np.linalg.det(r) < 0.0:
            raise ValueError("rotation must be a proper rotation matrix")
        target = self._base_inv * pin.SE3(r, p)
        best: tuple[float, IKResult] | None = None
        total = 0
        gen = rng
        for attempt in range(restarts + 1):
            q = self._start(attempt, target, q0)
            if q is None:
                if gen is None:
                    gen = np.random.default_rng(0)
                q = gen.uniform(self.lower, self.upper)
            sol = self._solve(target, q, pos_tol, rot_tol, max_iter)
            total += sol.iterations
            if sol.success:
                return replace(sol, iterations=total, restarts=attempt)
            score = sol.position_error / pos_tol + sol.rotation_error / rot_tol
            if best is None or score < best[0]:
                best = (score, sol)
        assert best is not None
        return replace(best[1], iterations=total, restarts=restarts)

    def _start(self, attempt: int, target: pin.SE3, q0: npt.ArrayLike | None) -> FloatArray | None:
        """Seeds, in order: the caller's q0, home turned towards the target (joint 1 at its
        azimuth, joint 7 matching its yaw about the tool axis), home itself; then None (random)."""
        if q0 is not None:
            if attempt == 0:
                q = np.asarray(q0, dtype=np.float64)
                if q.shape != (self.nq,):
                    raise ValueError(f"q0 must have shape ({self.nq},), got {q.shape}")
                return np.minimum(np.maximum(q, self.lower), self.upper)
            attempt -= 1
        if attempt == 0:
            aimed = HOME.copy()
            t = target.translation
            aimed[0] = np.arctan2(t[1], t[0])
            rel = self._home_rotation.T @ target.rotation
            yaw = np.arctan2(rel[1, 0], rel[0, 0])
            aimed[6] = (aimed[6] + yaw + aimed[0] + np.pi) % (2 * np.pi) - np.pi
            return np.minimum(np.maximum(aimed, self.lower), self.upper)
        if attempt == 1:
            return HOME.copy()
        return None

    def _solve(
        self, target: pin.SE3, q: FloatArray, pos_tol: float, rot_tol: float, max_iter: int
    ) -> IKResult:
        """One damped least-squares descent from q (its iterations, no restarts)."""
        model, data, fid = self.model, self.data, self.frame_id
        lower, upper = self.lower, self.upper
        eye6 = _EYE6
        pos_tol2, rot_tol2 = pos_tol * pos_tol * 0.25, rot_tol * rot_tol * 0.25
        checkpoint = np.inf
        it = 0
        while True:
            pin.framesForwardKinematics(model, data, q)
            err_se3 = target.actInv(data.oMf[fid])  # current pose seen from the target
            err = pin.log6(err_se3).vector
            sq = err * err
            lin2, ang2 = sq[0] + sq[1] + sq[2], sq[3] + sq[4] + sq[5]
            if (lin2 <= pos_tol2 and ang2 <= rot_tol2) or it == max_iter:
                break
            # give up early on a start that stalls (a local minimum or a joint limit)
            if it % 8 == 0:
                score = lin2 + 0.01 * ang2
                if score > 0.5 * checkpoint:
                    break
                checkpoint = score
            jac = pin.Jlog6(err_se3) @ pin.computeFrameJacobian(model, data, q, fid, pin.LOCAL)
            _, sol, info = dposv(jac @ jac.T + (1e-6 + 1e-3 * (lin2 + ang2)) * eye6, err)
            if info != 0:
                break
            dq = jac.T @ sol
            step = np.abs(dq).max()
            if step > 1.0:  # keep far-away steps within the linearisation's reach
                dq *= 1.0 / step
            q = np.minimum(np.maximum(pin.integrate(model, q, -dq), lower), upper)
            it += 1
        pe = float(np.linalg.norm(err_se3.translation))
        re = float(np.linalg.norm(pin.log3(err_se3.rotation)))
        return IKResult(
            q=q,
            success=pe <= pos_tol and re <= rot_tol,
            position_error=pe,
            rotation_error=re,
            iterations=it,
            restarts=0,
        )
