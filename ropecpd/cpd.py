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

* **Low-rank kernel.** G is replaced by Q Lambda Q^T from a randomised eigensolver, with the
  error ||G - Q Lambda Q^T||_F computed and required to be <= ``KERNEL_TOL`` (1e-10) times
  lambda_1; the M-step is then solved with the Woodbury identity in O(N K^2). W is kept in
  span(Q), so the exact kernel evaluated anywhere (``transform``) reproduces the points the
  iteration used. If no rank <= ``MAX_RANK`` reaches the bound, the exact dense solve is used.
* **Grid E-step** (large targets, early iterations). While sigma is large, target points are
  pooled into cubic cells of side h <= sigma / 20 and each cell enters the E-step once, at its
  centroid, weighted by its count. The first-order error cancels at the centroid; the second-order
  relative error of every Gaussian sum is about (h / sigma)^2 D (1 + d^2 / sigma^2) / 24, below
  1e-3 for the nodes within 3 sigma of a cell. It is used only while the cells are at most a
  quarter of the points and never on the last iterations: convergence is only declared after an
  exact or bound-checked E-step, and the returned statistics come from one.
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
import scipy.sparse
from scipy.spatial import cKDTree

from .checks import as_points, positive, positive_int, unit_interval

Method = Literal["auto", "dense", "fast"]
Prealign = Literal["rigid", "similarity"] | None

KERNEL_TOL = 1e-10
"""Low-rank kernel: ||G - G_K||_F is at most this fraction of the largest eigenvalue."""
MAX_RANK = 400
"""Largest rank the low-rank kernel may use before the dense solve is preferred."""
ESTEP_TOL = 1e-8
"""Truncated E-step: bound on each posterior's error relative to its column normaliser."""
GRID_RATIO = 10.0
"""Grid E-step: cell side at most sigma / GRID_RATIO."""
_BLOCK = 1 << 18  # elements of one dense E-step block (2 MB of float64: stays in cache)
_GRID_MIN_M = 2000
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


class DenseTarget:
    """A target set laid out for the blocked E-step: per block, [y, 1, |y|^2] as a (D + 2, m) array.

    Built once per registration (it does not change with sigma2), so an E-step is one matrix
    product [2 x / (2 sigma2), -|x|^2 / (2 sigma2), -1 / (2 sigma2)] . [y, 1, |y|^2] per block.
    ``weights`` (M,) counts each point that many times and ``n_target`` is then the M of the
    mixture (the grid E-step, where Y holds cell centroids).
    """

    def __init__(
        self,
        Y: np.ndarray,
        N: int,
        weights: np.ndarray | None = None,
        n_target: int | None = None,
        dtype: type = np.float64,
    ):
        M, D = Y.shape
        self.M = M
        self.n_target = M if n_target is None else n_target
        self.dtype = dtype
        self.y2max = float(np.einsum("md,md->m", Y, Y).max()) if M else 0.0
        step = max(1, _BLOCK // max(N, 1))
        self.blocks = []
        for lo in range(0, M, step):
            Yc = Y[lo : lo + step]
            Ya = np.empty((D + 2, len(Yc)), dtype=dtype)
            Ya[:D] = Yc.T
            Ya[D] = 1.0
            Ya[D + 1] = np.einsum("md,md->m", Yc, Yc)
            wc = None if weights is None else weights[lo : lo + step]
            self.blocks.append((lo, Ya, np.ascontiguousarray(Yc, dtype=dtype), wc))


def estep_dense(
    Xbar: np.ndarray,
    Y: np.ndarray | DenseTarget,
    sigma2: float,
    mu: float,
    weights: np.ndarray | None = None,
    n_target: int | None = None,
    dtype: type = np.float64,
) -> Posterior:
    """Exact E-step, processed in blocks of target points.

    ``Y`` is the (M, D) target or a prepared :class:`DenseTarget` (then ``weights``, ``n_target``
    and ``dtype`` are its own). ``Pt1`` is per target point. The normalisation runs without a
    column max where the uniform term c >= e^-575 normalises every column (terms are clipped at
    e^-40 c / N, below 1e-17 of it) and the round-off of the expanded square cannot overflow exp;
    otherwise in the log domain with the column max taken out, so nothing underflows to 0 / 0.
    ``dtype=np.float32`` halves the block arithmetic at a relative error of about 1e-7 |exponent|
    on each kernel value (used only for iterations that are not the last ones).
    """
    N, D = Xbar.shape
    T = Y if isinstance(Y, DenseTarget) else DenseTarget(Y, N, weights, n_target, dtype)
    dtype = T.dtype
    logc = _log_c(sigma2, mu, N, T.n_target, D)
    inv = 1.0 / (2.0 * sigma2)
    x2 = np.einsum("nd,nd->n", Xbar, Xbar)
    eps = float(np.finfo(dtype).eps)
    direct = logc > -575.0 and eps * inv * (float(x2.max()) + T.y2max) < 1.0
    c = math.exp(logc) if direct else 0.0
    # direct: terms below e^-40 c / N add < 1e-17 of c to any normaliser; clipping them there
    # keeps exp off its slow path near underflow
    lo_clip = max(-700.0, logc - math.log(N) - 40.0) if direct else -600.0
    Xa = np.empty((N, D + 2), dtype=dtype)
    np.multiply(Xbar, 2.0 * inv, out=Xa[:, :D], casting="unsafe")
    np.multiply(x2, -inv, out=Xa[:, D], casting="unsafe")
    Xa[:, D + 1] = -inv
    P1 = np.zeros(N)
    Pt1 = np.empty(T.M)
    PY = np.zeros((N, D))
    log_norm = 0.0
    for lo, Ya, Yc, wc in T.blocks:
        A = Xa @ Ya  # (N, m) = -|y - x|^2 / (2 sigma2), up to round-off
        if direct:
            np.maximum(A, lo_clip, out=A)
            np.exp(A, out=A)
            den = A.sum(axis=0, dtype=np.float64)
            den += c
            lognorm = np.log(den)
            f = 1.0 / den
            Pt1[lo : lo + len(f)] = 1.0 - c * f
        else:
            amax = A.max(axis=0)
            A -= amax
            np.maximum(A, lo_clip, out=A)  # < 1e-260 of the column's largest; keeps exp fast
            np.exp(A, out=A)
            s = A.sum(axis=0, dtype=np.float64)  # >= 1: the largest term is exp(0)
            lognorm = np.logaddexp(amax + np.log(s), logc)
            f = np.exp(amax - lognorm)
            Pt1[lo : lo + len(f)] = s * f
        if wc is not None:
            f = f * wc
            lognorm = lognorm * wc
        A *= f.astype(dtype, copy=False)
        P1 += A.sum(axis=1, dtype=np.float64)
        PY += A @ Yc
        log_norm += float(lognorm.sum())
    return Posterior(P1, Pt1, PY, log_norm, 0.0, 0)


def estep_truncated(
    Xbar: np.ndarray,
    Y: np.ndarray,
    sigma2: float,
    mu: float,
    idx: np.ndarray,
    excluded: np.ndarray,
    tol: float = ESTEP_TOL,
    weights: np.ndarray | None = None,
    n_target: int | None = None,
) -> Posterior | None:
    """E-step over candidate nodes ``idx`` (M, k) of each target point, with its error bound.

    ``weights`` and ``n_target`` as in :func:`estep_dense`.

    ``excluded`` (M,) is a lower bound on the distance from each point to every node not in its
    row of ``idx``. The N - k dropped terms are then each <= exp(-excluded^2 / 2 sigma2), which
    bounds the relative error of that point's posteriors (module doc). Points whose bound exceeds
    ``tol`` get their exact column from :func:`estep_dense`; if more than a tenth of the points
    need it, returns None so that the caller refreshes the candidates or runs the exact E-step.
    """
    N, D = Xbar.shape
    M, k = idx.shape
    logc = _log_c(sigma2, mu, N, M if n_target is None else n_target, D)
    a = np.zeros((M, k))
    for d in range(D):
        t = Xbar[:, d][idx]
        t -= Y[:, d, None]
        t *= t
        a += t
    a *= -1.0 / (2.0 * sigma2)
    amax = a.max(axis=1)
    a -= amax[:, None]
    np.maximum(a, -600.0, out=a)
    np.exp(a, out=a)
    lognorm = np.logaddexp(amax + np.log(a.sum(axis=1)), logc)
    if k < N:
        bound = math.log(N - k) - excluded**2 / (2.0 * sigma2) - lognorm
        bad = bound > math.log(tol)
        n_bad = int(bad.sum())
        max_error = float(np.exp(bound[~bad].max())) if n_bad < M else 0.0
    else:
        bad, n_bad, max_error = None, 0, 0.0
    if n_bad > M // 10:
        return None
    f = np.exp(amax - lognorm)
    if n_bad:
        f[bad] = 0.0
    a *= f[:, None]
    Pt1 = a.sum(axis=1)
    if weights is not None:
        a *= weights[:, None]
        lognorm = lognorm * weights
    P = scipy.sparse.csr_matrix((a.ravel(), idx.ravel(), np.arange(0, M * k + 1, k)), shape=(M, N))
    stats = P.T @ np.column_stack([Y, np.ones(M)])  # (N, D + 1): P Y and P1
    PY, P1 = np.ascontiguousarray(stats[:, :D]), stats[:, D].copy()
    log_norm = float(lognorm.sum())
    if n_bad:
        log_norm -= float(lognorm[bad].sum())
        exact = estep_dense(
            Xbar,
            Y[bad],
            sigma2,
            mu,
            weights=None if weights is None else weights[bad],
            n_target=M if n_target is None else n_target,
        )
        P1 += exact.P1
        PY += exact.PY
        Pt1[bad] = exact.Pt1
        log_norm += exact.log_norm
    return Posterior(P1, Pt1, PY, log_norm, max_error, k)


class _Candidates:
    """k nearest nodes of every target point, found at reference node positions and reused.

    While the nodes have moved by at most delta since the query, every node outside a point's
    list is at least (r_k - delta) away, r_k that point's k-th distance at query time.
    """

    def __init__(self, Xbar: np.ndarray, Y: np.ndarray, k: int):
        tree = cKDTree(Xbar)
        dist, idx = tree.query(Y, k=k, workers=-1 if len(Y) >= 20000 else 1)
        if k == 1:
            dist, idx = dist[:, None], idx[:, None]
        self.ref = Xbar.copy()
        self.idx = np.ascontiguousarray(idx)
        self.rk = dist[:, -1].copy()

    @property
    def k(self) -> int:
        return self.idx.shape[1]

    def excluded(self, Xbar: np.ndarray) -> np.ndarray:
        delta = float(np.sqrt(np.einsum("nd,nd->n", Xbar - self.ref, Xbar - self.ref).max()))
        return np.maximum(self.rk - delta, 0.0)


class _Grid:
    """Target points pooled into cubic cells of side h: counts, centroids, sums of |y|^2."""

    def __init__(self, Y: np.ndarray, h: float):
        cells = np.floor((Y - Y.min(axis=0)) / h).astype(np.int64)
        keys = np.ravel_multi_index(cells.T, tuple(int(c) + 1 for c in cells.max(axis=0)))
        _, inverse, counts = np.unique(keys, return_inverse=True, return_counts=True)
        inverse = inverse.ravel()
        self.h = h
        self.inverse = inverse
        self.counts = counts.astype(np.float64)
        D = Y.shape[1]
        sums = np.empty((len(counts), D))
        for d in range(D):
            sums[:, d] = np.bincount(inverse, weights=Y[:, d], minlength=len(counts))
        self.centroids = sums / self.counts[:, None]
        self.dense: DenseTarget | None = None

    def __len__(self) -> int:
        return len(self.counts)


class _EStep:
    """Chooses the E-step per iteration (see the module docstring), and remembers which ran.

    The candidates are the exact blocked E-step and the bound-checked truncated one, each on the
    target points or (while the cell side h <= sigma / ``GRID_RATIO``, and never for the last
    E-step of a run) on grid cells; the cheapest by a flop-count model is run.
    """

    # relative cost per (target, node) entry, measured on numpy 2.4: dense 1, truncated 3.5
    _TRUNC_COST = 3.5
    _QUERY_COST = 7.0

    def __init__(self, Y: np.ndarray, N: int, method: Method):
        self.Y = Y
        self.y2 = np.einsum("md,md->m", Y, Y)
        self.extent2 = float(self.y2.max())
        M = Y.shape[0]
        self.N = N
        self.targets: dict[type, DenseTarget] = {}
        self.enabled = method == "fast" or (method == "auto" and N >= 32 and N * M >= _AUTO_TRUNCATE_NM)
        self.grid_ok = self.enabled and M >= _GRID_MIN_M
        self.cand: dict[str, _Candidates | None] = {"points": None, "grid": None}
        step = max(1, M // 256)
        self.sample = Y[::step]
        self.grid: _Grid | None = None
        self.used = {"dense": 0, "dense32": 0, "truncated": 0, "grid": 0, "grid+truncated": 0}
        self.settled = not self.enabled  # approximate E-steps only while sigma2 still falls fast
        self.last_was_grid = False
        self.max_error = 0.0

    def _grid_for(self, sigma2: float) -> _Grid:
        h = math.sqrt(sigma2) / GRID_RATIO
        if self.grid is None or self.grid.h > h or self.grid.h < h / 2:
            # cells a little finer than needed, so that they stay valid while sigma shrinks
            self.grid = _Grid(self.Y, h / math.sqrt(2.0))
            self.cand["grid"] = None
        return self.grid

    def __call__(self, Xbar: np.ndarray, sigma2: float, mu: float, final: bool = False) -> Posterior:
        self.last_was_grid = False
        if not self.enabled:
            self.used["dense"] += 1
            return estep_dense(Xbar, self._dense(np.float64), sigma2, mu)
        M, N = self.Y.shape[0], self.N
        k = self._neighbours(cKDTree(Xbar), sigma2)
        options = [(float(N * M), "dense")]
        approx = not (final or self.settled)
        if approx and sigma2 >= 1e-4 * self.extent2:  # float32 round-off: eps |y|^2 / sigma2 small
            options.append((0.5 * N * M, "dense32"))
        if k < N:
            options.append((self._trunc_cost("points", M, k), "truncated"))
        if self.grid_ok and approx:
            C = len(self._grid_for(sigma2))
            if 2 * C <= M:  # pooling must at least halve the targets to be worth its error
                options.append((float(N * C), "grid"))
                if k < N:
                    options.append((self._trunc_cost("grid", C, k), "grid+truncated"))
        for _, kind in sorted(options):
            post = self._run(kind, Xbar, sigma2, mu, k)
            if post is not None:
                self.used[kind] += 1
                self.last_was_grid = kind.startswith("grid") or kind == "dense32"
                self.max_error = max(self.max_error, post.max_error)
                return post
        raise AssertionError("the exact E-step always succeeds")  # pragma: no cover

    def _dense(self, dtype: type) -> DenseTarget:
        T = self.targets.get(dtype)
        if T is None:
            T = self.targets[dtype] = DenseTarget(self.Y, self.N, dtype=dtype)
        return T

    def settle(self, sig2_old: float, sig2_new: float) -> None:
        """Turn the approximate E-steps off for good once sigma2 falls by less than 10 %."""
        if sig2_new > 0.9 * sig2_old:
            self.settled = True

    def _trunc_cost(self, which: str, C: int, k: int) -> float:
        cand = self.cand[which]
        fresh = cand is None or cand.k < k or cand.k > 1.6 * k
        return self._TRUNC_COST * C * k + (self._QUERY_COST * C * k if fresh else 0.0)

    def _run(self, kind: str, Xbar: np.ndarray, sigma2: float, mu: float, k: int) -> Posterior | None:
        M = self.Y.shape[0]
        if kind == "dense":
            return estep_dense(Xbar, self._dense(np.float64), sigma2, mu)
        if kind == "dense32":
            return estep_dense(Xbar, self._dense(np.float32), sigma2, mu)
        if kind == "truncated":
            return self._truncated("points", self.Y, None, Xbar, sigma2, mu, k)
        g = self.grid
        assert g is not None
        if kind == "grid":
            if g.dense is None:
                g.dense = DenseTarget(g.centroids, self.N, g.counts, M)
            post = estep_dense(Xbar, g.dense, sigma2, mu)
        else:
            post = self._truncated("grid", g.centroids, g.counts, Xbar, sigma2, mu, k)
            if post is None:
                return None
        Pt1 = post.Pt1[g.inverse]
        return Posterior(post.P1, Pt1, post.PY, post.log_norm, post.max_error, post.truncated_k)

    def _truncated(self, which, T, weights, Xbar, sigma2, mu, k) -> Posterior | None:
        n_target = self.Y.shape[0]
        for fresh in (False, True):
            cand = self.cand[which]
            if fresh or cand is None or cand.k < k or cand.k > 1.6 * k:
                cand = self.cand[which] = _Candidates(Xbar, T, k)
            post = estep_truncated(
                Xbar, T, sigma2, mu, cand.idx, cand.excluded(Xbar), ESTEP_TOL, weights, n_target
            )
            if post is not None:
                return post
        return None

    def _neighbours(self, tree: cKDTree, sigma2: float) -> int:
        """k so that a sample of target points has all nodes within the bound's radius.

        Radius r with N exp(-r^2 / 2 sigma2) = ESTEP_TOL * 1e-3, widened by 15 % for the nodes'
        motion over the next iterations: points whose normaliser is at least 1e-3 are then within
        the bound with their candidates reused; the others get exact columns.
        """
        N = tree.n
        r = 1.15 * math.sqrt(2.0 * sigma2 * (math.log(N / ESTEP_TOL) + math.log(1e3)))
        counts = tree.query_ball_point(self.sample, r, return_length=True)
        return min(N, int(1.1 * counts.max()) + 4)

    def describe(self) -> list[str]:
        if not self.enabled:
            return []
        return [f"{kind}({n} E-steps)" for kind, n in self.used.items() if n]


# --------------------------------------------------------------------------------------------
# Kernel and M-step


def gaussian_kernel(A: np.ndarray, B: np.ndarray, beta: float) -> np.ndarray:
    """g(a - b) = exp(-|a - b|^2 / (2 beta^2)) for A (K, D), B (N, D): (K, N)."""
    d2 = np.einsum("kd,kd->k", A, A)[:, None] + np.einsum("nd,nd->n", B, B)[None, :] - 2.0 * (A @ B.T)
    np.maximum(d2, 0.0, out=d2)
    d2 *= -1.0 / (2.0 * beta * beta)
    return np.exp(d2, out=d2)


def low_rank_kernel(
    G: np.ndarray, tol: float = KERNEL_TOL, max_rank: int = MAX_RANK, seed: int = 0
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Top eigenpairs (Q (N, K), lambda (K,)) of the symmetric PSD G with a verified error.

    Randomised range finder with two power iterations and Rayleigh-Ritz (Halko, Martinsson &
    Tropp 2011), the sketch doubled until ||G - Q diag(lambda) Q^T||_F <= tol * lambda_1; that
    Frobenius norm is computed exactly, so the bound is checked, not assumed. None when no rank
    up to ``max_rank`` reaches it (the caller then keeps the dense kernel).
    """
    N = G.shape[0]
    rng = np.random.default_rng(seed)
    ell = min(N, 32)
    while True:
        Yr = G @ rng.standard_normal((N, ell))
        for _ in range(2):
            Yr = G @ np.linalg.qr(Yr)[0]
        Q = np.linalg.qr(Yr)[0]
        evals, U = np.linalg.eigh(Q.T @ G @ Q)
        evals, U = evals[::-1], U[:, ::-1]
        keep = evals > tol * evals[0]
        Qk = Q @ U[:, keep]
        E = G - (Qk * evals[keep]) @ Qk.T
        err = float(np.sqrt(np.einsum("ij,ij->", E, E)))
        if err <= tol * evals[0]:
            return np.ascontiguousarray(Qk), evals[keep].copy(), err
        if ell >= min(N, max_rank):
            return None
        ell = min(2 * ell, N, max_rank)


class _Kernel:
    """G = g(x_i - x_j) and the M-step solve, exact or low-rank."""

    def __init__(self, X: np.ndarray, beta: float, method: Method):
        N = X.shape[0]
        self.G = gaussian_kernel(X, X, beta)
        self._diag = np.diag_indices(N)
        self.Q: np.ndarray | None = None
        self.evals: np.ndarray | None = None
        self.error = 0.0  # verified ||G - Q Lambda Q^T||_F (an upper bound of the spectral error)
        if method == "fast" or (method == "auto" and N >= _AUTO_LOWRANK_N):
            found = low_rank_kernel(self.G)
            if found is not None:
                self.Q, self.evals, self.error = found

    @property
    def rank(self) -> int:
        return self.G.shape[0] if self.Q is None else self.Q.shape[1]

    def solve(self, P1: np.ndarray, F: np.ndarray, reg: float) -> np.ndarray:
        """W with (diag(P1) G + reg I) W = F (low-rank: G ~ Q Lambda Q^T, W in span(Q))."""
        if self.Q is None:
            A = np.multiply(self.G, P1[:, None], order="F")  # LAPACK's layout: no copy in dgesv
            A[self._diag] += reg
            _, _, W, info = scipy.linalg.lapack.dgesv(A, F, overwrite_a=True)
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


def _rms_frame(P: np.ndarray) -> tuple[np.ndarray, float]:
    mean = P.mean(axis=0)
    r = math.sqrt(float(np.mean(np.einsum("nd,nd->n", P - mean, P - mean))))
    return mean, r


def _make_frame(X: np.ndarray, Y: np.ndarray, normalize: bool | Literal["shared"]) -> _Frame:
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


def _converged(
    L: float, L_old: float | None, sig2: float, sig2_old: float | None, tol: float, r2: float
) -> bool:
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
    xb = Xbar.ravel()
    return float(post.Pt1 @ Y2 - 2.0 * (post.PY.ravel() @ xb) + post.P1 @ (Xbar * Xbar).sum(axis=1))


# --------------------------------------------------------------------------------------------
# Rigid / similarity CPD (Myronenko & Song 2010, Fig. 2), used as a pre-alignment stage


def _rigid_em(X, Y, sig2, mu, max_iter, tol, scale, estep, floor):
    N, D = X.shape
    M = Y.shape[0]
    y2 = estep.y2
    R, s, t = np.eye(D), 1.0, np.zeros(D)
    TX = X.copy()
    r2 = max(_rms_frame(Y)[1] ** 2, 1e-300)
    L_old = None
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
        R_new = (U * C) @ Vt
        trAR = float(np.sum(S * C))
        xPx = float(post.P1 @ np.einsum("nd,nd->n", X, X)) - Np * float(mu_x @ mu_x)
        yPy = float(post.Pt1 @ y2) - Np * float(mu_y @ mu_y)
        s_new = trAR / xPx if (scale and xPx > 0) else 1.0
        t_new = mu_y - s_new * R_new @ mu_x
        sig2_prev, sig2 = sig2, max((yPy - 2.0 * s_new * trAR + s_new * s_new * xPx) / (Np * D), floor)
        estep.settle(sig2_prev, sig2)
        # pose change: rotation angle, translation (relative to the set radius), scale
        dang = math.acos(min(1.0, max(-1.0, (float(np.trace(R_new @ R.T)) - (D - 2)) / 2.0)))
        dpose = max(dang, float(np.linalg.norm(t_new - t)) / math.sqrt(r2), abs(s_new - s))
        R, s, t = R_new, s_new, t_new
        TX = s * X @ R.T + t
        if L_old is not None and tol > 0 and (abs(L - L_old) <= tol * max(abs(L), 1e-300) or dpose <= tol):
            converged = True
            break
        L_old = L
    post = estep(TX, sig2, mu, final=True)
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
    floor = _sigma2_floor(Yw)
    sig2 = max(initial_sigma2(Xw, Yw) if sigma2 is None else sigma2, floor)
    estep = _EStep(Yw, X.shape[0], method)
    R, s, t, TX, sig2, it, conv, q = _rigid_em(Xw, Yw, sig2, mu, max_iter, tol, scale, estep, floor)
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
    sig2 = max(sig2, floor)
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
        # The nonrigid stage starts from the sigma2 the rigid one ends at, but never below the
        # mean squared distance from the target to its nearest aligned node (/ D): a rigid fit that
        # locked onto part of the target, calling the rest outliers, ends at a tiny sigma2 from
        # which the nonrigid stage could not reach the rest.
        d_near = cKDTree(Xw).query(Yw)[0]
        sig2 = max(sig2, float(np.mean(d_near**2)) / D)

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
    GW = Xbar - Xw
    for it in range(1, max_iter + 1):  # noqa: B007
        post = estep(Xbar, sig2, mu)
        # tr(W^T G W) of eq. (9) from the G W already formed for X_bar
        L = -post.log_norm + 0.5 * M * D * math.log(sig2) + 0.5 * lam * float(W.ravel() @ GW.ravel())
        Np = post.Np
        if Np <= 1e-12 * M:  # every point taken as an outlier: nothing to fit
            break
        W = kernel.solve(post.P1, post.PY - post.P1[:, None] * Xw, lam * sig2)
        GW = kernel.apply(W)
        Xbar = Xw + GW
        sig2_prev, sig2 = sig2, max(_weighted_sq(post, y2, Xbar) / (Np * D), floor)
        estep.settle(sig2_prev, sig2)
        if not estep.last_was_grid and _converged(L, L_old, sig2, sig2_old, tol, r2):
            converged = True
            break
        L_old, sig2_old = L, sig2

    post = estep(Xbar, sig2, mu, final=True)
    q = _log_likelihood(post, sig2, mu, N, M, D, _weighted_sq(post, y2, Xbar))
    objective = q - 0.5 * lam * kernel.smoothness(W)
    parts = ["dense" if kernel.Q is None else f"lowrank(K={kernel.rank})", *estep.describe()]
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
