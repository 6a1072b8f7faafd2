"""The one EM driver of RopeCPD, Section III of Tang, Wang & Tomizuka (RA-L 2018).

Registration, rigid registration, the planner's chain registration and the tracker are all EM on
the mixture of eqs. (2)-(4): N Gaussians of variance sigma2 centred on X_bar = X + G W (eq. 10),
plus a uniform component of weight mu. :func:`run` alternates

* the **E-step** (eqs. 3-4): a strategy ``estep(X_bar, sigma2) -> Posterior``; the exact
  reference is :func:`ropecpd.estep.estep_dense`, and the fast ones of :mod:`ropecpd.fast` state
  their errors (:class:`ropecpd.fast.AutoEStep` picks one per iteration where its bound holds);
* the **M-step** (eqs. 7-10), maximising Q~ of eq. (9) given the posteriors:
  :class:`NonrigidMStep` solves, in the stable form that stays finite when a node sees no points,

      (diag(P1 + w) G + lam sigma2 I + gamma sigma2 M G) W = P Y + w T - diag(P1 + w) X - gamma sigma2 M X,

  where w, T (:class:`NodeTerms`) are optional extra per-node terms, node n drawn towards T_n
  with the weight of w_n points (a node anchored to a gripper, the planner's chain-order prior),
  and the gamma term is the optional local structure (:class:`LocalStructure`, LLE); then
  X_bar = X + G W and

      sigma2 = (Pt1 . |y|^2 - 2 tr((P Y)^T X_bar) + P1 . |x_bar|^2) / (Np D);

  :class:`RigidMStep` is the closed-form weighted Procrustes step (Myronenko & Song 2010, Fig. 2);
* a **stopping rule** (:class:`LikelihoodStop`, :class:`RigidStop`, :class:`Sigma2Stop`, or the
  caller's own) that sees the posteriors and the fits before and after the M-step.

EM ends early when every point is taken as an outlier (Np <= ``min_share`` M: nothing to fit) or
when an M-step cannot be solved; the fit is then the last one reached.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Generic, Protocol, TypeVar

import numpy as np
import scipy.linalg
import scipy.linalg.lapack

from .estep import Posterior
from .fast import Method, low_rank_kernel

_AUTO_LOWRANK_N = 300


# --------------------------------------------------------------------------------------------
# The driver


class EStep(Protocol):
    """An E-step strategy over one target of M points."""

    M: int

    def __call__(self, Xbar: np.ndarray, sigma2: float, x2: np.ndarray | None = None) -> Posterior:
        """The posteriors for X_bar (N, D) at sigma2 (x2: |x_bar_n|^2 (N,) where known)."""
        ...

    @property
    def exact(self) -> bool:
        """Whether the last E-step was exact or within a checked bound (convergence may be declared)."""
        ...

    def settle(self, sigma2_old: float, sigma2_new: float) -> None:
        """Told each new sigma2 (approximate E-steps may stop once it settles)."""
        ...


class Fit(Protocol):
    Xbar: np.ndarray  # (N, D) the moved source, working units
    sigma2: float
    x2: np.ndarray | None  # (N,) |x_bar_n|^2 where the M-step formed it (an E-step may reuse it)


F = TypeVar("F", bound=Fit)


@dataclass(frozen=True, slots=True)
class EMRun(Generic[F]):
    """What :func:`run` ends with: the last fit, the posteriors of the last E-step (the one that
    led to that fit, or, where EM stopped on it, the one after), iterations run and whether the
    stopping rule was met."""

    fit: F
    posterior: Posterior
    iterations: int
    converged: bool


def run(
    estep: EStep,
    mstep: Callable[[Posterior, F], F | None],
    start: F,
    *,
    max_iter: int,
    stop: Callable[[Posterior, F, F, bool], bool],
    min_share: float = 1e-12,
) -> EMRun[F]:
    """EM from ``start`` for at most ``max_iter`` iterations: E-step, M-step, stopping rule."""
    fit = start
    post = None
    converged = False
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        post = estep(fit.Xbar, fit.sigma2, fit.x2)
        if post.Np <= min_share * estep.M:  # every point taken as an outlier: nothing to fit
            break
        new = mstep(post, fit)
        if new is None:  # the M-step could not be solved
            break
        estep.settle(fit.sigma2, new.sigma2)
        done = stop(post, fit, new, estep.exact)
        fit = new
        if done:
            converged = True
            break
    assert post is not None  # max_iter >= 1
    return EMRun(fit=fit, posterior=post, iterations=it, converged=converged)


# --------------------------------------------------------------------------------------------
# Nonrigid M-step


def gaussian_kernel(A: np.ndarray, B: np.ndarray, beta: float) -> np.ndarray:
    """g(a - b) = exp(-|a - b|^2 / (2 beta^2)) for A (K, D), B (N, D): (K, N)."""
    d2 = np.einsum("kd,kd->k", A, A)[:, None] + np.einsum("nd,nd->n", B, B)[None, :] - 2.0 * (A @ B.T)
    np.maximum(d2, 0.0, out=d2)
    d2 *= -1.0 / (2.0 * beta * beta)
    return np.exp(d2, out=d2)


@dataclass(frozen=True, slots=True)
class LocalStructure:
    """The local-structure term (gamma / 2) |(I - L) X_bar|^2 added to -Q~ (times sigma2 in the
    M-step): MG = M G and MX = M X, M = (I - L)^T (I - L) for LLE weights L (N, N)."""

    gamma: float
    MG: np.ndarray  # (N, N)
    MX: np.ndarray  # (N, D)


class Kernel:
    """G (N, N) and the M-step solve (diag(P1) G + reg I [+ LLE]) W = F, exact or low-rank.

    ``symmetric``: solve the same system as (G + reg diag(1 / P1)) W = diag(1 / P1) F (P1 floored
    at 1e-12: a node that sees no points gets a huge diagonal and W = 0 there, as in the stable
    form), one Cholesky solve, where no LLE term is given. ``lowrank``: (Q (N, K), lambda (K,),
    verified error) of :func:`ropecpd.fast.low_rank_kernel`; W is then kept in span(Q).
    """

    __slots__ = ("G", "symmetric", "_diag", "_A", "_A_diag", "Q", "evals", "error")

    def __init__(
        self,
        G: np.ndarray,
        lowrank: tuple[np.ndarray, np.ndarray, float] | None = None,
        symmetric: bool = False,
    ):
        self.G = G
        self.symmetric = symmetric
        self._diag: tuple[np.ndarray, np.ndarray] | None = None  # diagonal indices, on first use
        # the symmetric solve's matrix, reused, and a view of its diagonal
        self._A = np.empty_like(G) if symmetric else None
        self._A_diag = None if self._A is None else self._A.ravel()[:: G.shape[0] + 1]
        self.Q, self.evals, self.error = (None, None, 0.0) if lowrank is None else lowrank

    @staticmethod
    def of(X: np.ndarray, beta: float, method: Method) -> Kernel:
        """The kernel of X (N, D) with itself; low-rank where ``method`` asks for it and the
        verified bound (``KERNEL_TOL``) is reached (``auto``: only for N >= 300)."""
        G = gaussian_kernel(X, X, beta)
        lowrank = None
        if method == "fast" or (method == "auto" and X.shape[0] >= _AUTO_LOWRANK_N):
            lowrank = low_rank_kernel(G)
        return Kernel(G, lowrank)

    @property
    def rank(self) -> int:
        return self.G.shape[0] if self.Q is None else self.Q.shape[1]

    def solve(
        self, P1: np.ndarray, F: np.ndarray, reg: float, lle: tuple[float, LocalStructure] | None = None
    ) -> np.ndarray | None:
        """W, or None where the system is singular (cannot happen for reg > 0 in exact arithmetic).

        lle: (sigma2, term) adds gamma sigma2 M G to the matrix and subtracts gamma sigma2 M X
        from F (F is overwritten)."""
        if self.Q is not None:
            return self._solve_lowrank(P1, F, reg)
        if self.symmetric and lle is None:
            p = P1 + 1e-12
            A = self._A
            np.copyto(A, self.G)
            self._A_diag += reg / p
            F /= p[:, None]
            # A is symmetric: its transpose is the Fortran-ordered array LAPACK takes as is
            _, W, info = scipy.linalg.lapack.dposv(A.T, F, overwrite_a=True, overwrite_b=True)
            return W if info == 0 else None
        A = np.multiply(self.G, P1[:, None], order="F")  # LAPACK's layout: no copy in dgesv
        if self._diag is None:
            self._diag = np.diag_indices(A.shape[0])
        A[self._diag] += reg
        if lle is not None:
            sigma2, term = lle
            A += (term.gamma * sigma2) * term.MG
            F -= (term.gamma * sigma2) * term.MX
        _, _, W, info = scipy.linalg.lapack.dgesv(A, F, overwrite_a=True)
        return W if info == 0 else None

    def _solve_lowrank(self, P1: np.ndarray, F: np.ndarray, reg: float) -> np.ndarray:
        """Woodbury with G ~ Q Lambda Q^T:
        W = (F - diag(P1) Q (reg Lambda^-1 + Q^T diag(P1) Q)^-1 Q^T F) / reg."""
        Q, lam = self.Q, self.evals
        PQ = Q * P1[:, None]
        inner = Q.T @ PQ
        inner.flat[:: inner.shape[0] + 1] += reg / lam
        QtF = Q.T @ F
        W = (F - PQ @ scipy.linalg.solve(inner, QtF, assume_a="pos", check_finite=False)) / reg
        return Q @ (Q.T @ W)

    def apply(self, W: np.ndarray) -> np.ndarray:
        """G W, (N, D)."""
        if self.Q is None:
            return self.G @ W
        return self.Q @ (self.evals[:, None] * (self.Q.T @ W))


@dataclass(frozen=True, slots=True)
class NodeTerms:
    """Extra per-node terms of the M-step: node n drawn towards ``target`` n with the weight of
    ``weight`` n points, sum_n w_n |t_n - x_bar_n|^2 / (2 sigma2) added to -Q~ of eq. (9); the
    M-step adds w to P1 and w T to P Y. Weight 0: no term for that node."""

    weight: np.ndarray  # (N,) in units of posterior mass (points)
    target: np.ndarray  # (N, D) working units
    pull: np.ndarray = field(init=False, repr=False)  # (N, D) w T, what the M-step adds to P Y

    def __post_init__(self) -> None:
        object.__setattr__(self, "pull", self.weight[:, None] * self.target)

    @staticmethod
    def at(N: int, nodes: np.ndarray, targets: np.ndarray, weight: float) -> NodeTerms:
        """The same ``weight`` on the given node indices (K,), drawn towards targets (K, D)."""
        w = np.zeros(N)
        w[nodes] = weight
        T = np.zeros((N, targets.shape[1]))
        T[nodes] = targets
        return NodeTerms(w, T)

    def penalty(self, Xbar: np.ndarray, sigma2: float) -> float:
        """sum_n w_n |t_n - x_bar_n|^2 / (2 sigma2)."""
        d = self.target - Xbar
        return float(self.weight @ np.einsum("nd,nd->n", d, d)) / (2.0 * sigma2)


@dataclass(slots=True, eq=False)
class NonrigidFit:
    """Nonrigid parameters after an M-step, working units: X_bar = X + G W."""

    Xbar: np.ndarray  # (N, D)
    W: np.ndarray  # (N, D) kernel weights
    GW: np.ndarray  # (N, D) G W
    sigma2: float
    x2: np.ndarray | None = None  # (N,) |x_bar_n|^2, as the sigma2 update formed it


def weighted_sq(
    post: Posterior, y2: np.ndarray | None, Xbar: np.ndarray, x2: np.ndarray | None = None
) -> float:
    """sum_nm P[n, m] |y_m - x_bar_n|^2 = Pt1 . |y|^2 - 2 tr(PY^T X_bar) + P1 . |x_bar|^2.

    y2: |y|^2 (M,) (None where the E-step formed Pt1 . |y|^2); x2: |x_bar|^2 (N,), if formed."""
    yPy = post.Pt1 @ y2 if post.yPy is None else post.yPy
    x2 = (Xbar * Xbar).sum(axis=1) if x2 is None else x2
    return float(yPy - 2.0 * (post.PY.ravel() @ Xbar.ravel()) + post.P1 @ x2)


@dataclass(slots=True, eq=False)
class NonrigidMStep:
    """The M-step of eqs. (7)-(10) for the source X (N, D) with ``kernel`` G, lambda ``lam``.

    y2: |y|^2 (M,) of the target, for the sigma2 update (None where the E-step forms Pt1 . |y|^2).
    floor: the smallest sigma2. terms, lle: the optional extra terms (module docstring).
    anneal: where given, each iteration lowers sigma2 to at most this share of its value.
    """

    X: np.ndarray
    kernel: Kernel
    lam: float
    y2: np.ndarray | None
    floor: float
    terms: NodeTerms | None = None
    lle: LocalStructure | None = None
    anneal: float | None = None

    def start(self, sigma2: float, W: np.ndarray | None = None) -> NonrigidFit:
        """The fit at W (default 0: X_bar = X) and sigma2."""
        if W is None:
            zero = np.zeros_like(self.X)
            return NonrigidFit(Xbar=self.X, W=zero, GW=zero, sigma2=sigma2)
        Xbar = self.X + self.kernel.apply(W)
        return NonrigidFit(Xbar=Xbar, W=W, GW=Xbar - self.X, sigma2=sigma2)

    def penalty(self, fit: NonrigidFit) -> float:
        """(lam / 2) tr(W^T G W) of eq. (9), from the G W already formed for X_bar."""
        return 0.5 * self.lam * float(fit.W.ravel() @ fit.GW.ravel())

    def __call__(self, post: Posterior, fit: NonrigidFit) -> NonrigidFit | None:
        P1, PY = post.P1, post.PY
        if self.terms is not None:
            P1 = P1 + self.terms.weight
            PY = PY + self.terms.pull
        sig2 = fit.sigma2
        F = P1[:, None] * self.X
        np.subtract(PY, F, out=F)  # P Y - diag(P1) X
        W = self.kernel.solve(P1, F, self.lam * sig2, None if self.lle is None else (sig2, self.lle))
        if W is None:
            return None
        GW = self.kernel.apply(W)
        Xbar = self.X + GW
        x2 = (Xbar * Xbar).sum(axis=1)
        new = weighted_sq(post, self.y2, Xbar, x2) / (post.Np * Xbar.shape[1])
        if self.anneal is not None:
            new = min(new, self.anneal * sig2)
        return NonrigidFit(Xbar=Xbar, W=W, GW=GW, sigma2=max(new, self.floor), x2=x2)


# --------------------------------------------------------------------------------------------
# Rigid M-step


@dataclass(slots=True, eq=False)
class RigidFit:
    """The map x -> s R x + t after an M-step, and X_bar, the moved source."""

    Xbar: np.ndarray  # (N, D)
    R: np.ndarray  # (D, D) proper rotation
    s: float
    t: np.ndarray  # (D,)
    sigma2: float
    x2 = None  # the rigid M-step does not form |x_bar|^2


class RigidMStep:
    """Closed-form weighted Procrustes M-step (Myronenko & Song 2010, Fig. 2) of X (N, D) onto
    Y (M, D); ``scale``: similarity (s free), else rigid (s = 1). y2 = |y|^2 (M,)."""

    terms = None  # no extra per-node terms in the rigid M-step

    def __init__(self, X: np.ndarray, Y: np.ndarray, y2: np.ndarray, scale: bool, floor: float):
        self.X, self.Y, self.y2, self.scale, self.floor = X, Y, y2, scale, floor
        self.x2 = np.einsum("nd,nd->n", X, X)

    def start(self, sigma2: float) -> RigidFit:
        D = self.X.shape[1]
        return RigidFit(Xbar=self.X.copy(), R=np.eye(D), s=1.0, t=np.zeros(D), sigma2=sigma2)

    def penalty(self, fit: RigidFit) -> float:
        return 0.0

    def __call__(self, post: Posterior, fit: RigidFit) -> RigidFit:
        X, Y = self.X, self.Y
        D = X.shape[1]
        Np = post.Np
        mu_x = X.T @ post.P1 / Np
        mu_y = Y.T @ post.Pt1 / Np
        A = post.PY.T @ X - Np * np.outer(mu_y, mu_x)  # sum P (y - mu_y)(x - mu_x)^T
        U, S, Vt = np.linalg.svd(A)
        C = np.ones(D)
        C[-1] = np.sign(np.linalg.det(U @ Vt)) or 1.0
        R = (U * C) @ Vt
        trAR = float(np.sum(S * C))
        xPx = float(post.P1 @ self.x2) - Np * float(mu_x @ mu_x)
        yPy = float(post.Pt1 @ self.y2) - Np * float(mu_y @ mu_y)
        s = trAR / xPx if (self.scale and xPx > 0) else 1.0
        t = mu_y - s * R @ mu_x
        sig2 = max((yPy - 2.0 * s * trAR + s * s * xPx) / (Np * D), self.floor)
        return RigidFit(Xbar=s * X @ R.T + t, R=R, s=s, t=t, sigma2=sig2)


# --------------------------------------------------------------------------------------------
# Stopping rules


def neg_log_likelihood(post: Posterior, sigma2: float, D: int, penalty: float) -> float:
    """Myronenko's L = -sum_m log(sum_n K[n, m] + c) + (M D / 2) log sigma2 + penalty."""
    return -post.log_norm + 0.5 * len(post.Pt1) * D * math.log(sigma2) + penalty


class LikelihoodStop:
    """Stop when |(L - L_old) / L| <= tol (Myronenko's rule) or |sigma2 - sigma2_old| <= tol r2,
    only after an exact (or bound-checked) E-step. r2 is the target's mean squared radius, so the
    second test is the sigma^2 rule of pycpd and probreg made independent of units."""

    def __init__(self, mstep: NonrigidMStep, tol: float, r2: float):
        self.mstep, self.tol, self.r2 = mstep, tol, r2
        self.L_old: float | None = None

    def __call__(self, post: Posterior, before: NonrigidFit, after: NonrigidFit, exact: bool) -> bool:
        L = neg_log_likelihood(post, before.sigma2, before.Xbar.shape[1], self.mstep.penalty(before))
        L_old, self.L_old = self.L_old, L
        if not exact or self.tol <= 0 or L_old is None:
            return False
        tol = self.tol
        return (
            abs(L - L_old) <= tol * max(abs(L), 1e-300) or abs(after.sigma2 - before.sigma2) <= tol * self.r2
        )


class RigidStop:
    """Stop when |(L - L_old) / L| <= tol or the pose changed by at most tol (rotation angle,
    translation relative to the target's RMS radius sqrt(r2), scale)."""

    def __init__(self, tol: float, r2: float):
        self.tol, self.r2 = tol, r2
        self.L_old: float | None = None

    def __call__(self, post: Posterior, before: RigidFit, after: RigidFit, exact: bool) -> bool:
        L = neg_log_likelihood(post, before.sigma2, before.R.shape[0], 0.0)
        L_old, self.L_old = self.L_old, L
        if L_old is None or self.tol <= 0:
            return False
        D = before.R.shape[0]
        cos = (float(np.trace(after.R @ before.R.T)) - (D - 2)) / 2.0
        dang = math.acos(min(1.0, max(-1.0, cos)))
        dt = float(np.linalg.norm(after.t - before.t)) / math.sqrt(self.r2)
        dpose = max(dang, dt, abs(after.s - before.s))
        return abs(L - L_old) <= self.tol * max(abs(L), 1e-300) or dpose <= self.tol


class Sigma2Stop:
    """Stop when sigma2 changed by at most ``tol`` (working units squared)."""

    def __init__(self, tol: float):
        self.tol = tol

    def __call__(self, post: Posterior, before: Fit, after: Fit, exact: bool) -> bool:
        return abs(after.sigma2 - before.sigma2) <= self.tol


# --------------------------------------------------------------------------------------------
# Statistics at the final parameters


@dataclass(frozen=True, slots=True)
class FinalStats:
    """Likelihoods and posteriors at a run's final parameters, from one more (exact) E-step."""

    log_likelihood: float  # Q of eq. (5), working units
    objective: float  # Q~ of eq. (9), with any extra terms
    explained: float  # Np / M
    P1: np.ndarray  # (N,)
    Pt1: np.ndarray  # (M,)
    estep_error: float  # largest bound of a bound-checked E-step over the run (0 when exact)


def log_likelihood(post: Posterior, sig2: float, mu: float, N: int, M: int, D: int, wsum: float) -> float:
    """Q of eq. (5) given the posteriors and sum_nm P |y - x_bar|^2 (``wsum``)."""
    Np = post.Np
    q = Np * math.log((1.0 - mu) / (N * (2.0 * math.pi * sig2) ** (0.5 * D))) - wsum / (2.0 * sig2)
    if mu > 0:
        q += (M - Np) * math.log(mu / M)
    return q


def final_stats(
    post: Posterior,
    mstep: NonrigidMStep | RigidMStep,
    fit: Fit,
    mu: float,
    y2: np.ndarray,
    estep_error: float,
) -> FinalStats:
    """:class:`FinalStats` of ``fit`` from the E-step ``post`` at it (estep_error: the run's)."""
    N, D = fit.Xbar.shape
    M = len(post.Pt1)
    q = log_likelihood(post, fit.sigma2, mu, N, M, D, weighted_sq(post, y2, fit.Xbar))
    objective = q - mstep.penalty(fit)
    if mstep.terms is not None:
        objective -= mstep.terms.penalty(fit.Xbar, fit.sigma2)
    return FinalStats(
        log_likelihood=q,
        objective=objective,
        explained=post.Np / M,
        P1=post.P1,
        Pt1=post.Pt1,
        estep_error=estep_error,
    )
