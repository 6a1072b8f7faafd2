"""Coherent point drift, as Section III of Tang, Wang & Tomizuka (RA-L 2018) writes it.

Notation is the paper's: the source X (N, D) moves, the target Y (M, D) is observed. The mixture
has N Gaussians of variance sigma2 centred on X_bar = X + G W (eq. 10) plus a uniform component of
weight mu (eqs. 2-4). EM maximises Q~ of eq. (9):

* E-step: P[n, m] = p(n | y_m) = K[n, m] / (sum_k K[k, m] + c),
  K = exp(-|y_m - x_bar_n|^2 / (2 sigma2)), c = (2 pi sigma2)^(D/2) mu / (1 - mu) N / M.
  Evaluated in the log domain, so a node far from every point, a far outlier or a tiny sigma2
  underflows to an exact 0 posterior, never to 0 / 0.
* M-step (stable form): (diag(P1) G + lam sigma2 I) W = P Y - diag(P1) X, then
  sigma2 = (Pt1 . |y|^2 - 2 tr((P Y)^T X_bar) + P1 . |x_bar|^2) / (Np D).

Fast paths (``method="auto"`` picks them only where their stated error holds):

* **Low-rank kernel.** G is replaced by its top-K eigenpairs Q Lambda Q^T, K the smallest rank with
  lambda_{K+1} <= ``KERNEL_TOL`` * lambda_1 (spectral error of the kernel at most 1e-10 of its
  norm), and the M-step is solved with the Woodbury identity in O(N K^2). W is kept in span(Q), so
  the exact kernel evaluated anywhere (``transform``) reproduces the points the iteration used.
  If no such K <= ``MAX_RANK`` exists, the exact dense solve is used.
* **Truncated E-step.** Once sigma is small, each target point only sees its k nearest nodes
  (``scipy.spatial.cKDTree``). The dropped kernel terms are each at most exp(-r_k^2 / 2 sigma2),
  r_k the distance to the k-th neighbour, so the error of every posterior, relative to its
  column's normaliser, is bounded by (N - k) exp(-r_k^2 / 2 sigma2) / (sum_k K + c). That bound is
  computed for every point at every iteration; where it exceeds ``ESTEP_TOL`` (1e-8), k is doubled
  and, past N / 4, the exact chunked E-step runs instead.

The exact dense path never holds more than an N x 2^22/N block of K at once, so memory stays
O(N D + M D + 32 MB) whatever M is; there is no (M, N, D) temporary anywhere.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
from scipy.spatial import cKDTree

from .checks import as_points, positive, positive_int, unit_interval

Method = Literal["auto", "dense", "fast"]
Prealign = Literal["rigid", "similarity"] | None

KERNEL_TOL = 1e-10
"""Low-rank kernel: dropped eigenvalues are at most this fraction of the largest."""
MAX_RANK = 400
"""Largest rank the low-rank kernel may use before the dense solve is preferred."""
ESTEP_TOL = 1e-8
"""Truncated E-step: bound on each posterior's error relative to its column normaliser."""
_BLOCK = 1 << 22  # elements of one dense E-step block (32 MB of float64)
_AUTO_LOWRANK_N = 300
_AUTO_TRUNCATE_NM = 1_000_000


# --------------------------------------------------------------------------------------------
# E-step


@dataclass(frozen=True)
class Posterior:
    """Sufficient statistics of the E-step for X_bar (N, D) against Y (M, D)."""

    P1: np.ndarray  # (N,) sum over m of p(n | y_m)
    Pt1: np.ndarray  # (M,) sum over n of p(n | y_m): the share of y_m not taken as an outlier
    PY: np.ndarray  # (N, D) P @ Y
    log_norm: float  # sum over m of log(sum_n K[n, m] + c)
    max_error: float  # bound on each posterior's relative error (0 for the exact E-step)
    truncated_k: int  # neighbours per point used by the truncated E-step (0 when exact)

    @property
    def Np(self) -> float:
        return float(self.P1.sum())


def _log_c(sigma2: float, mu: float, N: int, M: int, D: int) -> float:
    if mu == 0.0:
        return -math.inf
    return 0.5 * D * math.log(2.0 * math.pi * sigma2) + math.log(mu / (1.0 - mu)) + math.log(N / M)


def estep_dense(Xbar: np.ndarray, Y: np.ndarray, sigma2: float, mu: float, y2: np.ndarray | None = None) -> Posterior:
    """Exact E-step, processed in blocks of target points; log-domain normalisation.

    -|y - x|^2 / (2 sigma2) is formed by one matrix product of augmented sets
    [x / sigma2, -|x|^2 / (2 sigma2), 1] . [y, 1, -|y|^2 / (2 sigma2)].
    """
    N, D = Xbar.shape
    M = Y.shape[0]
    logc = _log_c(sigma2, mu, N, M, D)
    if y2 is None:
        y2 = np.einsum("md,md->m", Y, Y)
    inv = 1.0 / (2.0 * sigma2)
    Xa = np.empty((N, D + 2))
    Xa[:, :D] = Xbar
    Xa[:, :D] *= 2.0 * inv
    Xa[:, D] = np.einsum("nd,nd->n", Xbar, Xbar)
    Xa[:, D] *= -inv
    Xa[:, D + 1] = 1.0
    P1 = np.zeros(N)
    Pt1 = np.empty(M)
    PY = np.zeros((N, D))
    log_norm = 0.0
    step = max(1, _BLOCK // max(N, 1))
    for lo in range(0, M, step):
        Yc = Y[lo : lo + step]
        Ya = np.empty((D + 2, len(Yc)))
        Ya[:D] = Yc.T
        Ya[D] = 1.0
        np.multiply(y2[lo : lo + step], -inv, out=Ya[D + 1])
        A = Xa @ Ya  # (N, m) = -|y - x|^2 / (2 sigma2), up to round-off
        amax = A.max(axis=0)
        A -= amax
        # terms below e^-600 of the column's largest are < 1e-260 of it; clipping them keeps exp
        # out of its (very slow) underflow path
        np.maximum(A, -600.0, out=A)
        np.exp(A, out=A)
        s = A.sum(axis=0)  # >= 1: the largest term is exp(0)
        lognorm = np.logaddexp(amax + np.log(s), logc)
        f = np.exp(amax - lognorm)
        A *= f
        P1 += A.sum(axis=1)
        Pt1[lo : lo + step] = s * f
        PY += A @ Yc
        log_norm += float(lognorm.sum())
    return Posterior(P1, Pt1, PY, log_norm, 0.0, 0)


def estep_truncated(
    Xbar: np.ndarray, Y: np.ndarray, sigma2: float, mu: float, k: int, tree: cKDTree | None = None
) -> Posterior:
    """E-step over the k nearest nodes of each target point, with its error bound (see module doc)."""
    N, D = Xbar.shape
    M = Y.shape[0]
    k = min(k, N)
    logc = _log_c(sigma2, mu, N, M, D)
    tree = cKDTree(Xbar) if tree is None else tree
    dist, idx = tree.query(Y, k=k, workers=-1)
    if k == 1:
        dist, idx = dist[:, None], idx[:, None]
    a = dist * dist
    a *= -1.0 / (2.0 * sigma2)
    amax = a[:, 0].copy()
    a -= amax[:, None]
    np.maximum(a, -600.0, out=a)
    np.exp(a, out=a)
    lognorm = np.logaddexp(amax + np.log(a.sum(axis=1)), logc)
    a *= np.exp(amax - lognorm)[:, None]
    if k < N:
        # every dropped term is <= exp(-r_k^2 / 2 sigma2); there are N - k of them per point
        bound = math.log(N - k) - dist[:, -1] ** 2 / (2.0 * sigma2) - lognorm
        max_error = float(np.exp(bound.max()))
    else:
        max_error = 0.0
    flat = idx.ravel()
    w = a.ravel()
    P1 = np.bincount(flat, weights=w, minlength=N)
    PY = np.empty((N, D))
    for d in range(D):
        PY[:, d] = np.bincount(flat, weights=(a * Y[:, d, None]).ravel(), minlength=N)
    return Posterior(P1, a.sum(axis=1), PY, float(lognorm.sum()), max_error, k)


class _EStep:
    """Chooses the E-step per iteration: truncated where its bound holds, otherwise exact."""

    def __init__(self, Y: np.ndarray, N: int, method: Method):
        self.Y = Y
        self.y2 = np.einsum("md,md->m", Y, Y)
        M = Y.shape[0]
        self.enabled = method == "fast" or (method == "auto" and N >= 32 and N * M >= _AUTO_TRUNCATE_NM)
        self.k = min(N, 16)
        self.kmax = max(1, N // 4)
        self.retry_below = math.inf  # after a failed attempt, wait until sigma2 has halved
        self.used_truncated = 0
        self.max_error = 0.0

    def __call__(self, Xbar: np.ndarray, sigma2: float, mu: float) -> Posterior:
        if self.enabled and sigma2 < self.retry_below:
            tree = cKDTree(Xbar)
            k = self.k
            while k <= self.kmax:
                post = estep_truncated(Xbar, self.Y, sigma2, mu, k, tree)
                if post.max_error <= ESTEP_TOL:
                    # keep k; try half as many next time when the bound had a wide margin
                    self.k = max(16, k // 2) if post.max_error < ESTEP_TOL * 1e-6 else k
                    self.used_truncated += 1
                    self.max_error = max(self.max_error, post.max_error)
                    return post
                k *= 2
            self.retry_below = sigma2 / 2.0
        return estep_dense(Xbar, self.Y, sigma2, mu, self.y2)


# --------------------------------------------------------------------------------------------
# Kernel and M-step


def gaussian_kernel(A: np.ndarray, B: np.ndarray, beta: float) -> np.ndarray:
    """g(a - b) = exp(-|a - b|^2 / (2 beta^2)) for A (K, D), B (N, D): (K, N)."""
    d2 = np.einsum("kd,kd->k", A, A)[:, None] + np.einsum("nd,nd->n", B, B)[None, :] - 2.0 * (A @ B.T)
    np.maximum(d2, 0.0, out=d2)
    d2 *= -1.0 / (2.0 * beta * beta)
    return np.exp(d2, out=d2)


class _Kernel:
    """G = g(x_i - x_j) and the M-step solve, exact or low-rank."""

    def __init__(self, X: np.ndarray, beta: float, method: Method):
        N = X.shape[0]
        self.G = gaussian_kernel(X, X, beta)
        self.Q: np.ndarray | None = None
        self.evals: np.ndarray | None = None
        if method == "fast" or (method == "auto" and N >= _AUTO_LOWRANK_N):
            kmax = min(N, MAX_RANK)
            evals, Q = scipy.linalg.eigh(self.G, subset_by_index=[N - kmax, N - 1], driver="evr")
            evals, Q = evals[::-1], Q[:, ::-1]
            keep = evals > KERNEL_TOL * evals[0]
            if kmax == N or not keep.all():  # the spectrum's tail was reached within MAX_RANK
                rank = int(keep.sum())
                self.Q, self.evals = np.ascontiguousarray(Q[:, :rank]), evals[:rank]

    @property
    def rank(self) -> int:
        return self.G.shape[0] if self.Q is None else self.Q.shape[1]

    def solve(self, P1: np.ndarray, F: np.ndarray, reg: float) -> np.ndarray:
        """W with (diag(P1) G + reg I) W = F (low-rank: G ~ Q Lambda Q^T, W in span(Q))."""
        if self.Q is None:
            A = self.G * P1[:, None]
            A.flat[:: A.shape[0] + 1] += reg
            _, _, W, info = scipy.linalg.lapack.dgesv(A, F)
            if info != 0:  # cannot happen for reg > 0 (the matrix is similar to an SPD one)
                raise np.linalg.LinAlgError(f"M-step solve failed (dgesv info={info})")
            return W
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

    def smoothness(self, W: np.ndarray) -> float:
        """tr(W^T G W), the regulariser of eq. (9)."""
        return float(np.sum(W * self.apply(W)))


# --------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class _Frame:
    """World <-> working coordinates: working = (world - offset) / scale, per point set."""

    src_offset: np.ndarray
    src_scale: float
    dst_offset: np.ndarray
    dst_scale: float

    @staticmethod
    def identity(D: int) -> _Frame:
        return _Frame(np.zeros(D), 1.0, np.zeros(D), 1.0)


def _rms_frame(P: np.ndarray) -> tuple[np.ndarray, float]:
    mean = P.mean(axis=0)
    r = math.sqrt(float(np.mean(np.einsum("nd,nd->n", P - mean, P - mean))))
    return mean, r


def _make_frame(X: np.ndarray, Y: np.ndarray, normalize: bool | Literal["shared"]) -> _Frame:
    D = X.shape[1]
    if normalize is False:
        # keep world units; only the target mean is removed, for round-off (distances are unchanged)
        off = Y.mean(axis=0)
        return _Frame(off, 1.0, off, 1.0)
    if normalize == "shared":
        off, s = _rms_frame(Y)
        s = s if s > 0 else (_rms_frame(X)[1] or 1.0)
        return _Frame(off, s, off, s)
    if normalize is not True:
        raise ValueError(f"normalize must be True, False or 'shared', got {normalize!r}")
    ox, sx = _rms_frame(X)
    oy, sy = _rms_frame(Y)
    if sx == 0 and sy == 0:
        sx = sy = 1.0
    sx = sx if sx > 0 else sy
    sy = sy if sy > 0 else sx
    del D
    return _Frame(ox, sx, oy, sy)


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
    log_likelihood: float  # Q of eq. (5) at the final parameters (working coordinates)
    objective: float  # Q~ of eq. (9)
    explained: float  # Np / M: the share of target points not taken as outliers
    P1: np.ndarray  # (N,) posterior mass per node at the final parameters
    Pt1: np.ndarray  # (M,) posterior inlier share per target point
    beta: float
    lam: float
    mu: float
    method: str  # which paths ran, e.g. "dense" or "lowrank(K=38)+truncated(31/45 iterations)"
    estep_error: float  # largest bound of the truncated E-step (0 when exact)
    prealign: RigidRegistration | None = None  # the rigid / similarity stage, world units
    _frame: _Frame = field(default=None, repr=False)  # type: ignore[assignment]
    _centers: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    _pre: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)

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


def _check_common(source, target, mu, max_iter, tol, sigma2):
    X = as_points("source", source)
    Y = as_points("target", target, dims=(X.shape[1],))
    mu = unit_interval("mu", mu)
    max_iter = positive_int("max_iter", max_iter)
    tol = float(tol)
    if not np.isfinite(tol) or tol < 0:
        raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
    if sigma2 is not None:
        sigma2 = positive("sigma2", sigma2)
    return X, Y, mu, max_iter, tol, sigma2


def initial_sigma2(X: np.ndarray, Y: np.ndarray) -> float:
    """sum over all pairs |y_m - x_n|^2 / (D N M), in O((N + M) D)."""
    N, D = X.shape
    M = Y.shape[0]
    mx, my = X.mean(axis=0), Y.mean(axis=0)
    vx = float(np.sum((X - mx) ** 2)) / N
    vy = float(np.sum((Y - my) ** 2)) / M
    return (vx + vy + float(np.sum((mx - my) ** 2))) / D


def _sigma2_floor(Y: np.ndarray) -> float:
    _, r = _rms_frame(Y)
    return 1e-12 * max(r * r, 1e-12)


def _converged(L: float, L_old: float | None, sig2: float, sig2_old: float | None, tol: float, r2: float) -> bool:
    """Stop when |(L - L_old) / L| <= tol (Myronenko's rule) or |sigma2 - sigma2_old| <= tol * r2.

    r2 is the target's mean squared radius, so the second test is the sigma^2 rule of pycpd and
    probreg made independent of units: with normalize=True it is exactly theirs.
    """
    if tol <= 0 or L_old is None:
        return False
    return abs(L - L_old) <= tol * max(abs(L), 1e-300) or abs(sig2 - sig2_old) <= tol * r2


def _log_likelihood(post: Posterior, sig2: float, mu: float, N: int, M: int, D: int, wsum: float) -> float:
    """Q of eq. (5) given the posteriors and sum_nm P |y - x_bar|^2 (``wsum``)."""
    Np = post.Np
    q = Np * math.log((1.0 - mu) / (N * (2.0 * math.pi * sig2) ** (0.5 * D))) - wsum / (2.0 * sig2)
    if mu > 0:
        q += (M - Np) * math.log(mu / M)
    return q


def _weighted_sq(post: Posterior, Y2: np.ndarray, Xbar: np.ndarray) -> float:
    """sum_nm P[n, m] |y_m - x_bar_n|^2 = Pt1 . |y|^2 - 2 tr(PY^T X_bar) + P1 . |x_bar|^2."""
    return float(
        post.Pt1 @ Y2 - 2.0 * np.sum(post.PY * Xbar) + post.P1 @ np.einsum("nd,nd->n", Xbar, Xbar)
    )


# --------------------------------------------------------------------------------------------
# Rigid / similarity CPD (Myronenko & Song 2010, Fig. 2), used as a pre-alignment stage


def _rigid_em(X, Y, sig2, mu, max_iter, tol, scale, estep, floor):
    N, D = X.shape
    M = Y.shape[0]
    y2 = estep.y2
    R, s, t = np.eye(D), 1.0, np.zeros(D)
    TX = X.copy()
    r2 = _rms_frame(Y)[1] ** 2
    L_old = sig2_old = None
    converged = False
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        post = estep(TX, sig2, mu)
        L = -post.log_norm + 0.5 * M * D * math.log(sig2)
        Np = post.Np
        if Np <= 1e-12 * M:
            break
        mu_x = X.T @ post.P1 / Np
        mu_y = Y.T @ post.Pt1 / Np
        A = post.PY.T @ X - Np * np.outer(mu_y, mu_x)  # sum P (y - mu_y)(x - mu_x)^T
        U, S, Vt = np.linalg.svd(A)
        C = np.ones(D)
        C[-1] = np.sign(np.linalg.det(U @ Vt)) or 1.0
        R = (U * C) @ Vt
        trAR = float(np.sum(S * C))
        xPx = float(post.P1 @ np.einsum("nd,nd->n", X, X)) - Np * float(mu_x @ mu_x)
        yPy = float(post.Pt1 @ y2) - Np * float(mu_y @ mu_y)
        s = trAR / xPx if (scale and xPx > 0) else 1.0
        t = mu_y - s * R @ mu_x
        sig2 = max((yPy - 2.0 * s * trAR + s * s * xPx) / (Np * D), floor)
        TX = s * X @ R.T + t
        if _converged(L, L_old, sig2, sig2_old, tol, r2):
            converged = True
            break
        L_old, sig2_old = L, sig2
    post = estep(TX, sig2, mu)
    q = _log_likelihood(post, sig2, mu, N, M, D, _weighted_sq(post, y2, TX))
    return R, s, t, TX, sig2, it, converged, q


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
    X, Y, mu, max_iter, tol, sigma2 = _check_common(source, target, mu, max_iter, tol, sigma2)
    off = Y.mean(axis=0)
    Xw, Yw = X - off, Y - off
    sig2 = initial_sigma2(Xw, Yw) if sigma2 is None else sigma2
    estep = _EStep(Yw, X.shape[0], method)
    R, s, t, TX, sig2, it, conv, q = _rigid_em(Xw, Yw, sig2, mu, max_iter, tol, scale, estep, _sigma2_floor(Yw))
    t_world = t + off - s * R @ off
    return RigidRegistration(R, t_world, s, TX + off, sig2, it, conv, q)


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
    method: "dense" is the exact reference; "fast" uses the low-rank kernel and the truncated
        E-step; "auto" uses them only where their error bound holds (see the module docstring).
    prealign: "rigid" or "similarity" runs rigid CPD first and starts the nonrigid stage from the
        sigma^2 it ends at; transform and jacobian are of the composed map.
    w0: optional initial kernel weights W (N, D) in working coordinates (warm start).
    """
    X, Y, mu, max_iter, tol, sigma2 = _check_common(source, target, mu, max_iter, tol, sigma2)
    beta = positive("beta", beta)
    lam = positive("lam", lam)
    if method not in ("auto", "dense", "fast"):
        raise ValueError(f"method must be 'auto', 'dense' or 'fast', got {method!r}")
    if prealign not in (None, "rigid", "similarity"):
        raise ValueError(f"prealign must be None, 'rigid' or 'similarity', got {prealign!r}")
    N, D = X.shape
    M = Y.shape[0]
    frame = _make_frame(X, Y, normalize)
    Xw = (X - frame.src_offset) / frame.src_scale
    Yw = (Y - frame.dst_offset) / frame.dst_scale
    sig2 = initial_sigma2(Xw, Yw) if sigma2 is None else sigma2 / frame.dst_scale**2
    floor = _sigma2_floor(Yw)
    estep = _EStep(Yw, N, method)

    pre = None
    pre_result = None
    if prealign is not None:
        R, s, t, Xw, sig2, it_r, conv_r, q_r = _rigid_em(
            Xw, Yw, sig2, mu, max_iter, tol, prealign == "similarity", estep, floor
        )
        pre = (s * R, t)
        # the same stage in world units: z -> dst_scale * (s R (z - src_off) / src_scale + t) + dst_off
        sw = s * frame.dst_scale / frame.src_scale
        tw = frame.dst_scale * t + frame.dst_offset - sw * R @ frame.src_offset
        pre_result = RigidRegistration(
            R, tw, sw, Xw * frame.dst_scale + frame.dst_offset, sig2 * frame.dst_scale**2, it_r, conv_r, q_r
        )

    kernel = _Kernel(Xw, beta, method)
    if w0 is not None:
        W = as_points("w0", w0, dims=(D,))
        if W.shape != (N, D):
            raise ValueError(f"w0 must have shape {(N, D)}, got {W.shape}")
        if kernel.Q is not None:
            W = kernel.Q @ (kernel.Q.T @ W)
    else:
        W = np.zeros((N, D))
    Xbar = Xw + kernel.apply(W)
    y2 = estep.y2
    r2 = _rms_frame(Yw)[1] ** 2
    L_old = sig2_old = None
    converged = False
    it = 0
    for it in range(1, max_iter + 1):  # noqa: B007
        post = estep(Xbar, sig2, mu)
        L = -post.log_norm + 0.5 * M * D * math.log(sig2) + 0.5 * lam * kernel.smoothness(W)
        Np = post.Np
        if Np <= 1e-12 * M:  # every point taken as an outlier: nothing to fit
            break
        W = kernel.solve(post.P1, post.PY - post.P1[:, None] * Xw, lam * sig2)
        Xbar = Xw + kernel.apply(W)
        sig2 = max(_weighted_sq(post, y2, Xbar) / (Np * D), floor)
        if _converged(L, L_old, sig2, sig2_old, tol, r2):
            converged = True
            break
        L_old, sig2_old = L, sig2

    post = estep(Xbar, sig2, mu)
    q = _log_likelihood(post, sig2, mu, N, M, D, _weighted_sq(post, y2, Xbar))
    objective = q - 0.5 * lam * kernel.smoothness(W)
    parts = ["dense" if kernel.Q is None else f"lowrank(K={kernel.rank})"]
    if estep.used_truncated:
        parts.append(f"truncated({estep.used_truncated} E-steps)")
    return Registration(
        points=Xbar * frame.dst_scale + frame.dst_offset,
        W=W,
        sigma2=sig2 * frame.dst_scale**2,
        iterations=it,
        converged=converged,
        log_likelihood=q,
        objective=objective,
        explained=post.Np / M,
        P1=post.P1,
        Pt1=post.Pt1,
        beta=beta,
        lam=lam,
        mu=mu,
        method="+".join(parts),
        estep_error=estep.max_error,
        prealign=pre_result,
        _frame=frame,
        _centers=Xw,
        _pre=pre,
    )
