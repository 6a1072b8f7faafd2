"""Request values to arrays and arrays to answers, with the limits and the messages of the service.

Every refusal is an :class:`ApiError` whose ``detail`` names the argument and the problem.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, TypeVar

import numpy as np
from pydantic import BaseModel
from scipy.spatial.transform import Rotation

import ropecpd

from .models import ArmWaypoints, ArmWaypointsOut, SyncModel, WaypointOut

ARMS = ("left", "right")


class ApiError(Exception):
    """An answer other than 2xx: ``status`` and a ``detail`` naming the problem."""

    def __init__(self, status: int, detail: str):
        super().__init__(detail)
        self.status = status
        self.detail = detail


M = TypeVar("M", bound=BaseModel)


def model_of(model: type[M], source: object, **given: Any) -> M:
    """``model`` built from ``source``'s attributes of its fields' names, ``given`` taking the
    place of those it names (what the edge says of an object it does not copy field by field)."""
    return model(**{k: given[k] if k in given else getattr(source, k) for k in model.model_fields})


def points(
    name: str, value: Any, *, max_points: int, min_points: int = 1, rows: int | None = None
) -> np.ndarray:
    """``value`` as a finite float64 (K, 3) array, metres; 413 above ``max_points``, 422 otherwise."""
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        raise ApiError(422, f"{name} is empty: at least {min_points} point(s) of [x, y, z] are needed")
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ApiError(422, f"{name} must be a list of [x, y, z] points, got shape {arr.shape}")
    if len(arr) > max_points:
        raise ApiError(413, f"{name} has {len(arr)} points, above the limit of {max_points}")
    if len(arr) < min_points:
        raise ApiError(422, f"{name} has {len(arr)} point(s), at least {min_points} are needed")
    if rows is not None and len(arr) != rows:
        raise ApiError(422, f"{name} must have {rows} rows, got {len(arr)}")
    bad = ~np.isfinite(arr).all(axis=1)
    if bad.any():
        kind = "NaN" if np.isnan(arr).any() else "inf"
        first = int(np.nonzero(bad)[0][0])
        raise ApiError(422, f"{name} contains {kind} ({int(bad.sum())} rows, first at row {first})")
    return arr


def raw_points(body: bytes, count: int | None, *, max_points: int) -> np.ndarray:
    """A raw little-endian float32 body of ``count`` x 3 values as (count, 3) float64 metres.
    ``count`` None: inferred from the body's length."""
    if len(body) % 12:
        raise ApiError(
            422,
            f"a raw frame is little-endian float32 x, y, z per point (12 bytes each); got {len(body)} bytes",
        )
    n = len(body) // 12
    if count is not None and count != n:
        raise ApiError(
            422, f"the frame says {count} points but its body holds {len(body)} bytes ({n} points)"
        )
    if n > max_points:
        raise ApiError(413, f"the frame has {n} points, above the limit of {max_points}")
    return points("points", np.frombuffer(body, dtype="<f4").reshape(n, 3), max_points=max_points)


def trajectories(waypoints: ArmWaypoints, *, max_waypoints: int) -> dict[str, ropecpd.Trajectory]:
    """Per arm with waypoints: its ``ropecpd.Trajectory``. Rotations must be proper (orthonormal
    within 1e-3, determinant +1); they are re-orthonormalised."""
    out = {}
    for arm in ARMS:
        wps = getattr(waypoints, arm)
        if len(wps) > max_waypoints:
            raise ApiError(413, f"{arm} has {len(wps)} waypoints, above the limit of {max_waypoints}")
        if not wps:
            continue
        P = np.array([w.position for w in wps], dtype=np.float64).reshape(-1, 3)
        R = np.array([w.rotation for w in wps], dtype=np.float64).reshape(-1, 3, 3)
        for k, r in enumerate(R):
            with np.errstate(all="ignore"):
                err = float(np.abs(r @ r.T - np.eye(3)).max())
                det = float(np.linalg.det(r))
            if not err <= 1e-3 or det < 0:
                raise ApiError(
                    422,
                    f"waypoints.{arm}[{k}].rotation is not a rotation matrix "
                    f"(|R R^T - I| = {err:.2g}, det = {det:.3g})",
                )
        R = Rotation.from_matrix(R).as_matrix()
        out[arm] = ropecpd.Trajectory.from_poses(arm, P, R, [w.gripper for w in wps])
    return out


def syncs(models: list[SyncModel], trajs: Mapping[str, ropecpd.Trajectory]) -> tuple[ropecpd.Sync, ...]:
    """The request's syncs, checked against its waypoints (422 naming the sync at fault)."""
    try:
        found = [ropecpd.Sync(m.arm, m.waypoint, m.after_arm, m.after_waypoint) for m in models]
        return ropecpd.task.check_syncs({arm: len(tr) for arm, tr in trajs.items()}, found)
    except ValueError as exc:
        raise ApiError(422, f"syncs: {exc}") from None


def quaternions(R: np.ndarray) -> np.ndarray:
    """(K, 3, 3) rotation matrices to (K, 4) scalar-last quaternions."""
    if len(R) == 0:
        return np.zeros((0, 4))
    return Rotation.from_matrix(R).as_quat()


def waypoints_out(trajs: Mapping[str, ropecpd.Trajectory]) -> ArmWaypointsOut:
    """Each arm's waypoints as the service answers them (matrix and quaternion)."""

    def one(tr: ropecpd.Trajectory) -> list[WaypointOut]:
        R = tr.rotations
        return [
            WaypointOut(position=p.tolist(), rotation=r.tolist(), quaternion=q.tolist(), gripper=g)
            for p, r, q, g in zip(tr.positions, R, quaternions(R), tr.grippers, strict=True)
        ]

    return ArmWaypointsOut(**{arm: one(trajs[arm]) for arm in ARMS if arm in trajs})


def syncs_out(found: tuple[ropecpd.Sync, ...]) -> list[SyncModel]:
    return [SyncModel(**y.to_dict()) for y in found]
