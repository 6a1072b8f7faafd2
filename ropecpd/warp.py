"""Trajectory warping, eqs. (13)-(14): p' = p + v(p), R' = orth(J(p) R).

Works with any registration that has ``transform(Z) -> (K, 3)`` and ``jacobian(Z) -> (K, 3, 3)``
of the whole map z -> z + v(z) in world units: ``ropecpd.Registration``,
``ropecpd.TableRegistration`` (what the planner returns), ``ropecpd.RigidRegistration``.
"""

from __future__ import annotations

from typing import Protocol

import numpy as np
import scipy.linalg

from .checks import as_points, positive
from .task import Trajectory, Waypoint


class Warp(Protocol):
    """A map of space in world units and its Jacobian."""

    def transform(self, Z: np.ndarray) -> np.ndarray: ...  # (K, 3) -> (K, 3)

    def jacobian(self, Z: np.ndarray) -> np.ndarray: ...  # (K, 3) -> (K, 3, 3)


def orth(M: np.ndarray) -> np.ndarray:
    """The rotation nearest to M (3, 3) or each of M (K, 3, 3) in the Frobenius norm; det +1.

    For det(M) > 0 this is the unitary factor U of the polar decomposition M = U P
    (``scipy.linalg.polar``); a batch computes the same factor as U_svd V^T. Where det(M) <= 0
    (a warp that folds space) the last singular direction is flipped, U diag(1, 1, -1) V^T, the
    nearest proper rotation. Raises ``ValueError`` on NaN / inf.
    """
    A = np.asarray(M, dtype=np.float64)
    single = A.ndim == 2
    if single:
        A = A[None]
    if A.ndim != 3 or A.shape[1:] != (3, 3):
        raise ValueError(f"orth needs a (3, 3) or (K, 3, 3) array, got shape {np.shape(M)}")
    if not np.all(np.isfinite(A)):
        raise ValueError("orth: matrix contains NaN or inf")
    if single and np.linalg.det(A[0]) > 0:
        U = scipy.linalg.polar(A[0])[0]
        return U
    U, _, Vt = np.linalg.svd(A)
    d = np.sign(np.linalg.det(U @ Vt))
    d[d == 0] = 1.0
    U[:, :, -1] *= d[:, None]
    out = U @ Vt
    return out[0] if single else out


def warp_poses(
    registration: Warp, positions: np.ndarray, rotations: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """Carry poses through a registration: positions (K, 3) metres, rotations (K, 3, 3).

    Returns (p + v(p) (K, 3), orth(J(p) R) (K, 3, 3)). A single pose, (3,) and (3, 3), is also
    accepted and returned in that shape. For a rigid registration z -> A z + b this is exactly
    (A p + b, A R).
    """
    P_in = np.asarray(positions, dtype=np.float64)
    R = np.asarray(rotations, dtype=np.float64)
    single = P_in.ndim == 1
    P = as_points("positions", P_in[None] if single else P_in, dims=(3,), min_points=0)
    if single:
        R = R[None]
    if R.shape != (len(P), 3, 3):
        raise ValueError(
            f"rotations must have shape {(len(P), 3, 3)} to match positions, got {np.shape(rotations)}"
        )
    if not np.all(np.isfinite(R)):
        raise ValueError("rotations contain NaN or inf")
    if len(P) == 0:
        return P.copy(), R.copy()
    Pw = registration.transform(P)
    Rw = orth(registration.jacobian(P) @ R)
    return (Pw[0], Rw[0]) if single else (Pw, Rw)


def warp_trajectory(registration: Warp, trajectory: Trajectory, spacing: float | None = None) -> Trajectory:
    """The trajectory carried through ``registration``, gripper commands kept.

    spacing None warps the waypoints only (the result is again interpolated linearly between them);
    a spacing (metres) first samples the taught trajectory that densely, so the warped path follows
    v between waypoints too. Every taught waypoint stays a waypoint of the result.
    """
    if spacing is None:
        P, R, g = trajectory.positions, trajectory.rotations, trajectory.grippers
    else:
        s = trajectory.sample(spacing=positive("spacing", spacing))
        P, R, g = s.positions, s.rotations, s.grippers
    Pw, Rw = warp_poses(registration, P, R)
    return Trajectory(Waypoint(trajectory.arm, Pw[k], Rw[k], g[k]) for k in range(len(Pw)))


def grid_lines(bounds: np.ndarray, spacing: float, samples_per_cell: int = 4) -> list[np.ndarray]:
    """Lines of a regular grid in the box ``bounds`` ((2, 3): lower and upper corner, metres).

    Lines run along each axis of positive extent through every grid node, ``spacing`` metres apart,
    each sampled ``samples_per_cell`` times per cell. Returns a list of (P, 3) polylines.
    """
    B = as_points("bounds", bounds, dims=(3,), min_points=2)
    if B.shape != (2, 3):
        raise ValueError(f"bounds must be (2, 3): lower and upper corner, got {B.shape}")
    lo, hi = B
    if np.any(hi < lo):
        raise ValueError(f"bounds: upper corner {hi.tolist()} is below lower corner {lo.tolist()}")
    spacing = positive("spacing", spacing)
    if not isinstance(samples_per_cell, int) or samples_per_cell < 1:
        raise ValueError(f"samples_per_cell must be an integer >= 1, got {samples_per_cell!r}")
    n = np.floor((hi - lo) / spacing + 1e-9).astype(int) + 1  # nodes per axis
    if int(np.prod(n)) * 3 * samples_per_cell > 2_000_000:
        raise ValueError(f"grid too fine: {n.tolist()} nodes at spacing {spacing} m")
    ticks = [lo[a] + spacing * np.arange(n[a]) for a in range(3)]
    lines: list[np.ndarray] = []
    for a in range(3):
        if n[a] < 2:
            continue
        u = np.linspace(ticks[a][0], ticks[a][-1], (n[a] - 1) * samples_per_cell + 1)
        b, c = [x for x in range(3) if x != a]
        for vb in ticks[b]:
            for vc in ticks[c]:
                line = np.empty((len(u), 3))
                line[:, a] = u
                line[:, b] = vb
                line[:, c] = vc
                lines.append(line)
    return lines


def warped_grid(
    registration: Warp, bounds: np.ndarray, spacing: float, samples_per_cell: int = 4
) -> list[np.ndarray]:
    """The grid of :func:`grid_lines` pushed through the registration's transform, as in Fig. 10.

    bounds (2, 3) metres (give equal z for a flat grid over the table); returns (P, 3) polylines.
    """
    lines = grid_lines(bounds, spacing, samples_per_cell)
    if not lines:
        return []
    sizes = [len(x) for x in lines]
    out = registration.transform(np.concatenate(lines))
    return np.split(out, np.cumsum(sizes)[:-1])


def grasps_on_rope(
    warped: Trajectory,
    taught: Trajectory,
    template: np.ndarray,
    current: np.ndarray,
    reversed: bool,
    transform: np.ndarray,
) -> Trajectory:
    """``warped`` with each grasp moved onto the rope where the taught grasp held it.

    The warp of eq. (13) is smooth: where the current rope lies with two strands close together
    (a loop just closed, an end tucked beside a strand), the warped grasp can come nearer the
    other strand than the one taught, and the gripper closes on the wrong part of the rope. The
    chains know better: template node k and current node k (N - 1 - k when ``reversed``: the
    registration matched the template the other way round, ``ChainRegistration.reversed``) are
    the same place along the rope.

    A grasp is a waypoint where the taught gripper closes (``closed`` after ``open``, or first);
    k is the template node nearest the taught grasp, when it lies within two node spacings of it
    (a grasp of the rope, not of the air); ``transform`` (N, 3) is the template's nodes carried
    through the registration. The grasp moves in the table plane by current[k'] - transform[k]
    (the taught grasp's offset from its node is warped with it; its height stays the warp's);
    so do the waypoints that bring the open gripper to it since the last release, and the
    waypoints that carry the rope from it to the release, by a share falling linearly along the
    carried path to none where the gripper opens (the rope is laid where the warp says).
    Rotations and gripper commands are kept."""
    X = as_points("template", template, dims=(3,), min_points=2)
    Y = as_points("current", current, dims=(3,), min_points=2)
    TX = as_points("transform", transform, dims=(3,), min_points=2)
    if X.shape != Y.shape or TX.shape != X.shape:
        raise ValueError(f"template {X.shape}, current {Y.shape} and transform {TX.shape} must match")
    if len(warped) != len(taught):
        raise ValueError(f"warped has {len(warped)} waypoints, taught {len(taught)}")
    P = warped.positions.copy()
    Pt = taught.positions
    g = taught.grippers
    N = X.shape[0]
    reach = 2.0 * float(np.linalg.norm(np.diff(X, axis=0), axis=1).mean())
    K = len(P)
    shift = np.zeros((K, 3))
    start = 0  # first waypoint since the last release
    for i in range(K):
        if g[i] == "open":
            if i > 0 and g[i - 1] == "closed":
                start = i + 1  # the release itself ends the carry before
            continue
        if i > 0 and g[i - 1] == "closed":
            continue
        d = np.linalg.norm(X - Pt[i], axis=1)
        k = int(np.argmin(d))
        if d[k] > reach:
            continue
        j = N - 1 - k if reversed else k
        move = np.zeros(3)
        move[:2] = Y[j, :2] - TX[k, :2]
        shift[start : i + 1] = move
        end = next((r for r in range(i + 1, K) if g[r] == "open"), None)
        if end is None:  # never let go: the rope goes where the grasp went
            shift[i:] = move
            continue
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P[i : end + 1], axis=0), axis=1))])
        share = 1.0 - along / along[-1] if along[-1] > 0 else np.ones_like(along)
        shift[i : end + 1] = share[:, None] * move
    P += shift
    return Trajectory(
        Waypoint(warped.arm, P[k], w.rotation, w.gripper) for k, w in enumerate(warped.waypoints)
    )
