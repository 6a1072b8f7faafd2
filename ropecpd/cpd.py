"""Coherent point drift, as Section III of Tang, Wang & Tomizuka (RA-L 2018) writes it.

Notation is the paper's: the source X (N, D) moves, the target Y (M, D) is observed. The mixture
has N Gaussians of variance sigma2 centred on X_bar = X + G W (eq. 10) plus a uniform component of
weight mu (eqs. 2-4). EM maximises Q~ of eq. (9); this module states the problems and their
results, and :func:`ropecpd.em.run` (the one EM driver) solves them:

* E-step (eqs. 3-4): :func:`ropecpd.estep.estep_dense`, the exact reference, or a fast path of
  :mod:`ropecpd.fast` (low-rank kernel, grid, cell and float32 E-steps), which
  ``method="auto"`` picks only where its stated error holds (:class:`ropecpd.fast.AutoEStep`).
* M-step (stable form): (diag(P1) G + lam sigma2 I) W = P Y - diag(P1) X, then
  sigma2 = (Pt1 . |y|^2 - 2 tr((P Y)^T X_bar) + P1 . |x_bar|^2) / (Np D)
  (:class:`ropecpd.em.NonrigidMStep`); rigid and similarity CPD use the closed-form Procrustes
  M-step (:class:`ropecpd.em.RigidMStep`).

The exact dense path never holds more than an N x 2^18/N block of K (2 MB) at once, so memory stays
O(N D + M D + 32 MB) whatever M is; there is no (M, N, D) temporary anywhere.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from functools import cached_property
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from . import em
from .checks import as_points, positive, positive_int, unit_interval
from .em import FinalStats, Kernel, gaussian_kernel
from .estep import _BLOCK, DenseTarget, Posterior, estep_dense
from .fast import ESTEP_TOL, GRID_RATIO, KERNEL_TOL, MAX_RANK, AutoEStep, Method, estep_cells, low_rank_kernel

__all__ = [
    "ESTEP_TOL",
    "GRID_RATIO",
    "KERNEL_TOL",
    "MAX_RANK",
    "DenseTarget",
    "Method",
    "Posterior",
    "Prealign",
    "Registration",
    "RigidRegistration",
    "estep_cells",
    "estep_dense",
    "gaussian_kernel",
    "initial_sigma2",
    "low_rank_kernel",
    "register",
    "register_rigid",
]

Prealign = Literal["rigid", "similarity"] | None


# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class Frame:
    """World <-> working coordinates: working = (world - offset) / scale, per point set."""

    src_offset: np.ndarray
    src_scale: float
    dst_offset: np.ndarray
    dst_scale: float

    @staticmethod
    def of(X: np.ndarray, Y: np.ndarray, normalize: bool | Literal["shared"]) -> Frame:
        """The working frame of :func:`register`'s ``normalize`` for source X and target Y."""
        return _make_frame(X, Y, normalize)


def _rms_frame(P: np.ndarray) -> tuple[np.ndarray, float]:
    """(mean, RMS distance from it) of a point set."""
    n = P.shape[0]
    mean = P.sum(axis=0) / n
    C = P - mean
    return mean, math.sqrt(float(np.einsum("nd,nd->", C, C)) / n)


def _make_frame(X: np.ndarray, Y: np.ndarray, normalize: bool | Literal["shared"]) -> Frame:
    if normalize is False:
        # keep world units; only the target mean is removed, for round-off (distances are unchanged)
        off = Y.mean(axis=0)
        return Frame(off, 1.0, off, 1.0)
    if normalize == "shared":
        off, s = _rms_frame(Y)
        s = s if s > 0 else (_rms_frame(X)[1] or 1.0)
        return Frame(off, s, off, s)
    if normalize is not True:
        raise ValueError(f"normalize must be True, False or 'shared', got {normalize!r}")
    ox, sx = _rms_frame(X)
    oy, sy = _rms_frame(Y)
    if sx == 0 and sy == 0:
        sx = sy = 1.0
    sx = sx if sx > 0 else sy
    sy = sy if sy > 0 else sx
    return Frame(ox, sx, oy, sy)


@dataclass(frozen=True, eq=False)
class RigidRegistration:
    """Rigid (or similarity) CPD: the map z -> s R z + t, world units."""

    R: np.ndarray  # (D, D) proper rotation
    t: np.ndarray  # (D,) metres
    s: float  # scale (1 for rigid)
    points: np.ndarray  # (N, D) the transformed source
    sigma2: float
    iterations: int
    converged: bool
    log_likelihood: float

    def transform(self, Z: np.ndarray) -> np.ndarray:
        """(K, D): s R z + t."""
        Z = as_points("Z", Z, dims=(self.R.shape[0],), min_points=0)
        return self.s * Z @ self.R.T + self.t

    def jacobian(self, Z: np.ndarray) -> np.ndarray:
        """(K, D, D): s R at every point."""
        Z = as_points("Z", Z, dims=(self.R.shape[0],), min_points=0)
        return np.broadcast_to(self.s * self.R, (Z.shape[0], *self.R.shape)).copy()


@dataclass(frozen=True, eq=False)
class Registration:
    """Result of nonrigid CPD; ``transform`` and ``jacobian`` evaluate z -> z + v(z) anywhere.

    With ``normalize=True`` the registration ran on each set centred and scaled to unit RMS radius;
    ``points``, ``sigma2``, ``transform`` and ``jacobian`` are in world units, while ``W`` (the
    kernel weights of eq. 8), ``log_likelihood`` and ``objective`` are in those working coordinates.
    """

    points: np.ndarray  # (N, D) X_bar = X + G W, world units
    W: np.ndarray  # (N, D) kernel weights, working coordinates
    sigma2: float  # final sigma^2, world units squared
    iterations: int
    converged: bool
    beta: float
    lam: float
    mu: float
    method: str  # which paths the iterations ran, e.g. "lowrank(K=11)+cells(5 E-steps)+grid(3 E-steps)"
    prealign: RigidRegistration | None = None  # the rigid / similarity stage, world units
    _frame: Frame = field(default=None, repr=False)  # type: ignore[assignment]
    _centers: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    _pre: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _final: Callable[[], FinalStats] | None = field(default=None, repr=False)

    @staticmethod
    def from_run(
        run: em.EMRun[em.NonrigidFit],
        estep: AutoEStep,
        mstep: em.NonrigidMStep,
        frame: Frame,
        *,
        beta: float,
        mu: float,
        method: str,
        prealign: RigidRegistration | None = None,
        pre: tuple[np.ndarray, np.ndarray] | None = None,
    ) -> Registration:
        """The result of nonrigid EM ``run`` (:func:`ropecpd.em.run`) in the working ``frame``;
        its final statistics come from one more exact E-step of ``estep``, run on first use.
        pre: (A, t) of a linear stage x -> A x + t before the nonrigid one, working units."""
        fit = run.fit
        estep.drop_approximations()

        def final() -> FinalStats:
            post = estep(fit.Xbar, fit.sigma2, final=True)
            return em.final_stats(post, mstep, fit, mu, estep.y2, estep.max_error)

        return Registration(
            points=fit.Xbar * frame.dst_scale + frame.dst_offset,
            W=fit.W,
            sigma2=fit.sigma2 * frame.dst_scale**2,
            iterations=run.iterations,
            converged=run.converged,
            beta=beta,
            lam=mstep.lam,
            mu=mu,
            method=method,
            prealign=prealign,
            _frame=frame,
            _centers=mstep.X,
            _pre=pre,
            _final=final,
        )

    # The statistics at the final parameters take one more E-step, run on first access of any of
    # them (most callers want only the points, the transform and sigma^2).
    @cached_property
    def _stats(self) -> FinalStats:
        assert self._final is not None
        return self._final()

    @property
    def log_likelihood(self) -> float:
        """Q of eq. (5) at the final parameters (working coordinates)."""
        return self._stats.log_likelihood

    @property
    def objective(self) -> float:
        """Q~ of eq. (9) at the final parameters."""
        return self._stats.objective

    @property
    def explained(self) -> float:
        """Np / M: the share of target points not taken as outliers."""
        return self._stats.explained

    @property
    def P1(self) -> np.ndarray:
        """(N,) posterior mass per node at the final parameters."""
        return self._stats.P1

    @property
    def Pt1(self) -> np.ndarray:
        """(M,) posterior inlier share per target point."""
        return self._stats.Pt1

    @property
    def estep_error(self) -> float:
        """Largest bound of the cell E-step over the run and the final statistics (0 when exact)."""
        return self._stats.estep_error

    @property
    def dim(self) -> int:
        return self.points.shape[1]

    def _to_work(self, Z: np.ndarray) -> np.ndarray:
        f = self._frame
        U = (Z - f.src_offset) / f.src_scale
        if self._pre is not None:
            A, t = self._pre
            U = U @ A.T + t
        return U

    def transform(self, Z: np.ndarray) -> np.ndarray:
        """(K, D) world points z + v(z) for Z (K, D) world points (any points, not only the source)."""
        Z = as_points("Z", Z, dims=(self.dim,), min_points=0)
        U = self._to_work(Z)
        out = np.empty_like(U)
        step = max(1, _BLOCK // max(len(self._centers), 1))
        for lo in range(0, len(U), step):
            Uc = U[lo : lo + step]
            out[lo : lo + step] = Uc + gaussian_kernel(Uc, self._centers, self.beta) @ self.W
        f = self._frame
        return out * f.dst_scale + f.dst_offset

    def jacobian(self, Z: np.ndarray) -> np.ndarray:
        """(K, D, D) Jacobian of the whole world map z -> z + v(z) at Z (K, D)."""
        Z = as_points("Z", Z, dims=(self.dim,), min_points=0)
        U = self._to_work(Z)
        D = self.dim
        X, W = self._centers, self.W
        WX = (W[:, :, None] * X[:, None, :]).reshape(len(X), D * D)
        J = np.empty((len(U), D, D))
        step = max(1, _BLOCK // max(len(X), 1))
        for lo in range(0, len(U), step):
            Uc = U[lo : lo + step]
            g = gaussian_kernel(Uc, X, self.beta)
            gw = g @ W  # (k, D)
            gwx = (g @ WX).reshape(len(Uc), D, D)
            J[lo : lo + step] = -(gw[:, :, None] * Uc[:, None, :] - gwx) / (self.beta**2)
        J += np.eye(D)
        f = self._frame
        lin = np.eye(D) if self._pre is None else self._pre[0]
        return (f.dst_scale / f.src_scale) * (J @ lin)


# --------------------------------------------------------------------------------------------
# Shared checks


@dataclass(frozen=True)
class _Inputs:
    """The checked arguments common to :func:`register` and :func:`register_rigid`."""

    X: np.ndarray
    Y: np.ndarray
    mu: float
    max_iter: int
    tol: float
    sigma2: float | None

    @staticmethod
    def check(source, target, mu, max_iter, tol, sigma2) -> _Inputs:
        X = as_points("source", source)
        Y = as_points("target", target, dims=(X.shape[1],))
        tol = float(tol)
        if not np.isfinite(tol) or tol < 0:
            raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
        return _Inputs(
            X=X,
            Y=Y,
            mu=unit_interval("mu", mu),
            max_iter=positive_int("max_iter", max_iter),
            tol=tol,
            sigma2=None if sigma2 is None else positive("sigma2", sigma2),
        )


def initial_sigma2(X: np.ndarray, Y: np.ndarray) -> float:
    """sum over all pairs |y_m - x_n|^2 / (D N M), in O((N + M) D)."""
    D = X.shape[1]
    mx, rx = _rms_frame(X)
    my, ry = _rms_frame(Y)
    return (rx * rx + ry * ry + float((mx - my) @ (mx - my))) / D


def _sigma2_floor(Y: np.ndarray, r: float | None = None) -> float:
    """The smallest sigma2 EM may reach: 1e-12 of the squared RMS radius r of Y."""
    r = _rms_frame(Y)[1] if r is None else r
    return 1e-12 * max(r * r, 1e-12)


# --------------------------------------------------------------------------------------------
# Rigid / similarity CPD (Myronenko & Song 2010, Fig. 2), used as a pre-alignment stage


def _rigid_em(X, Y, sig2, max_iter, tol, scale, estep, floor) -> tuple[em.EMRun[em.RigidFit], float]:
    """Rigid EM of X onto Y (working units, Y centred) from sigma2 ``sig2``: the run and Q of
    eq. (5) at its final pose."""
    mstep = em.RigidMStep(X, Y, estep.y2, scale, floor)
    r2 = max(_rms_frame(Y)[1] ** 2, 1e-300)
    run = em.run(estep, mstep, mstep.start(sig2), max_iter=max_iter, stop=em.RigidStop(tol, r2))
    post = estep(run.fit.Xbar, run.fit.sigma2, final=True)
    return run, em.final_stats(post, mstep, run.fit, estep.mu, estep.y2, 0.0).log_likelihood


def register_rigid(
    source: np.ndarray,
    target: np.ndarray,
    *,
    scale: bool = False,
    mu: float = 0.1,
    max_iter: int = 150,
    tol: float = 1e-5,
    sigma2: float | None = None,
    method: Method = "auto",
) -> RigidRegistration:
    """Rigid CPD (``scale=True``: similarity) of source X (N, D) onto target Y (M, D), world units.

    Same mixture model and E-step as :func:`register`; the M-step is the closed-form weighted
    Procrustes solution. Runs in world units about the target's mean (no rescaling needed: the
    result does not depend on the working scale).
    """
    a = _Inputs.check(source, target, mu, max_iter, tol, sigma2)
    off = a.Y.mean(axis=0)
    Xw, Yw = a.X - off, a.Y - off
    floor = _sigma2_floor(Yw)
    sig2 = max(initial_sigma2(Xw, Yw) if a.sigma2 is None else a.sigma2, floor)
    estep = AutoEStep(Yw, a.X.shape[0], a.mu, method)
    run, q = _rigid_em(Xw, Yw, sig2, a.max_iter, a.tol, scale, estep, floor)
    f = run.fit
    return RigidRegistration(
        R=f.R,
        t=f.t + off - f.s * f.R @ off,
        s=f.s,
        points=f.Xbar + off,
        sigma2=f.sigma2,
        iterations=run.iterations,
        converged=run.converged,
        log_likelihood=q,
    )


# --------------------------------------------------------------------------------------------
# Nonrigid CPD


def register(
    source: np.ndarray,
    target: np.ndarray,
    *,
    beta: float = 2.0,
    lam: float = 3.0,
    mu: float = 0.1,
    max_iter: int = 150,
    tol: float = 1e-5,
    normalize: bool | Literal["shared"] = True,
    sigma2: float | None = None,
    method: Method = "auto",
    prealign: Prealign = None,
    w0: np.ndarray | None = None,
) -> Registration:
    """Nonrigid CPD of source X (N, D) onto target Y (M, D), D = 2 or 3, as eqs. (1)-(10).

    beta: width of the Gaussian kernel g of eq. (8), in working units (not squared).
    lam: lambda of eq. (7), weight of the smoothness term. mu: uniform weight of eq. (3), in [0, 1).
    max_iter, tol: stop when |(L - L_old) / L| <= tol (Myronenko's rule, L the negative
        log-likelihood plus the regulariser), or when sigma^2 changed by at most tol times the
        target's mean squared radius (the rule of pycpd and probreg, made unit-free), or after
        max_iter EM iterations; tol=0 runs exactly max_iter.
    normalize: True centres each set on its own mean and scales it to unit RMS radius (as the paper
        and Myronenko do); "shared" applies the target's centring and scale to both sets (no
        implicit scaling between them); False works in world units.
    sigma2: initial sigma^2 in world units squared; default sum_nm |y_m - x_n|^2 / (D N M) of the
        working sets.
    method: "dense" is the exact reference; "fast" uses the low-rank kernel and the cell
        E-step; "auto" uses them only where their error bound holds (see :mod:`ropecpd.fast`).
    prealign: "rigid" or "similarity" runs rigid CPD first and starts the nonrigid stage from the
        sigma^2 it ends at; transform and jacobian are of the composed map.
    w0: optional initial kernel weights W (N, D) in working coordinates (warm start).
    """
    a = _Inputs.check(source, target, mu, max_iter, tol, sigma2)
    X, Y, mu = a.X, a.Y, a.mu
    beta = positive("beta", beta)
    lam = positive("lam", lam)
    if method not in ("auto", "dense", "fast"):
        raise ValueError(f"method must be 'auto', 'dense' or 'fast', got {method!r}")
    if prealign not in (None, "rigid", "similarity"):
        raise ValueError(f"prealign must be None, 'rigid' or 'similarity', got {prealign!r}")
    N, D = X.shape
    frame = _make_frame(X, Y, normalize)
    Xw = (X - frame.src_offset) / frame.src_scale
    Yw = (Y - frame.dst_offset) / frame.dst_scale
    sig2 = initial_sigma2(Xw, Yw) if a.sigma2 is None else a.sigma2 / frame.dst_scale**2
    r2 = _rms_frame(Yw)[1] ** 2
    floor = _sigma2_floor(Yw, math.sqrt(r2))
    sig2 = max(sig2, floor)
    estep = AutoEStep(Yw, N, mu, method)

    pre = None
    pre_result = None
    if prealign is not None:
        rigid, q_r = _rigid_em(Xw, Yw, sig2, a.max_iter, a.tol, prealign == "similarity", estep, floor)
        f = rigid.fit
        R, s, t, Xw, sig2 = f.R, f.s, f.t, f.Xbar, f.sigma2
        pre = (s * R, t)
        # the same stage in world units: z -> dst_scale * (s R (z - src_off) / src_scale + t) + dst_off
        sw = s * frame.dst_scale / frame.src_scale
        pre_result = RigidRegistration(
            R=R,
            t=frame.dst_scale * t + frame.dst_offset - sw * R @ frame.src_offset,
            s=sw,
            points=Xw * frame.dst_scale + frame.dst_offset,
            sigma2=sig2 * frame.dst_scale**2,
            iterations=rigid.iterations,
            converged=rigid.converged,
            log_likelihood=q_r,
        )
        # The nonrigid stage starts from the sigma2 the rigid one ends at, but never below the
        # mean squared distance from the target to its nearest aligned node (/ D): a rigid fit that
        # locked onto part of the target, calling the rest outliers, ends at a tiny sigma2 from
        # which the nonrigid stage could not reach the rest.
        d_near = cKDTree(Xw).query(Yw)[0]
        sig2 = max(sig2, float(np.mean(d_near**2)) / D)

    kernel = Kernel.of(Xw, beta, method)
    W = None
    if w0 is not None:
        W = as_points("w0", w0, dims=(D,))
        if W.shape != (N, D):
            raise ValueError(f"w0 must have shape {(N, D)}, got {W.shape}")
        if kernel.Q is not None:
            W = kernel.Q @ (kernel.Q.T @ W)
    mstep = em.NonrigidMStep(Xw, kernel, lam, estep.y2, floor)
    stop = em.LikelihoodStop(mstep, a.tol, r2)
    run = em.run(estep, mstep, mstep.start(sig2, W), max_iter=a.max_iter, stop=stop)
    parts = ["dense" if kernel.Q is None else f"lowrank(K={kernel.rank})", *estep.describe()]
    return Registration.from_run(
        run, estep, mstep, frame, beta=beta, mu=mu, method="+".join(parts), prealign=pre_result, pre=pre
    )
