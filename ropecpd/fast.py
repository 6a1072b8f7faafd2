"""The fast paths of CPD, apart from the exact reference (:mod:`ropecpd.estep`) and chosen by
:class:`AutoEStep` (and, for the kernel, by :class:`ropecpd.em.Kernel`) only where their stated
error holds:

* **Low-rank kernel.** G is replaced by Q Lambda Q^T from a randomised eigensolver, with the
  error ||G - Q Lambda Q^T||_F computed and required to be <= ``KERNEL_TOL`` (1e-10) times
  lambda_1; the M-step is then solved with the Woodbury identity in O(N K^2). W is kept in
  span(Q), so the exact kernel evaluated anywhere (``transform``) reproduces the points the
  iteration used. If no rank <= ``MAX_RANK`` reaches the bound, the exact dense solve is used.
* **Grid E-step** (large targets, early iterations). While sigma is large, target points are
  pooled into cubic cells of side h <= sigma / (10 sqrt 2) and each cell enters the E-step once, at its
  centroid, weighted by its count. The first-order error cancels at the centroid; the second-order
  relative error of every Gaussian sum is about (h / sigma)^2 D (1 + d^2 / sigma^2) / 24, below
  1e-3 for the nodes within 3 sigma of a cell. It is used only while the cells are at most
  half the points and never on the last iterations: convergence is only declared after an
  exact or bound-checked E-step, and the returned statistics come from one.
* **Cell E-step.** Once sigma is small against the target's extent, the target points are
  sorted into cubic cells (side about r / 2, r below) and each cell meets only the nodes within
  r + its radius of its centre (``scipy.spatial.cKDTree``), one dense block product per cell. Every
  dropped node is farther than r from each point of the cell, so its term is below
  exp(-r^2 / 2 sigma2) and the error of every posterior, relative to its column's normaliser, is
  bounded by (N - k) exp(-r^2 / 2 sigma2) / (sum_k K + c). r is chosen so that the bound is
  ``ESTEP_TOL`` (1e-8) for any point whose normaliser is at least 1e-3; the bound is computed for
  every point at every iteration, and points above it (outliers far from every node) get their
  exact columns.
* **float32** (dense or cells) for the iterations in which sigma2 still falls by more than 10 % per
  iteration and only where eps32 |y|^2 / sigma2 is small: a relative error of about
  1e-7 |y - x|^2 / (2 sigma2) on each kernel value. Like the grid, never for the last E-steps.
* **The tracker's float32 E-step** (:class:`Float32EStep`): every iteration in float32, for the
  small clouds (a few hundred points) and the sigma2 the tracker works at, with a mixture weight
  per node (the visibility prior); its error is stated there.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from scipy.spatial import cKDTree

from .estep import DenseTarget, Posterior, _block_layout, _node_factor, _normalise, _Scale, estep_dense

Method = Literal["auto", "dense", "fast"]

KERNEL_TOL = 1e-10
"""Low-rank kernel: ||G - G_K||_F is at most this fraction of the largest eigenvalue."""
MAX_RANK = 400
"""Largest rank the low-rank kernel may use before the dense solve is preferred."""
ESTEP_TOL = 1e-8
"""Cell E-step: bound on each posterior's error relative to its column normaliser."""
GRID_RATIO = 10.0
"""Grid E-step: cell side at most sigma / GRID_RATIO."""
_GRID_MIN_M = 2000
_AUTO_FAST_NM = 1_000_000


def _cell_keys(Y: np.ndarray, h: float) -> np.ndarray:
    """An int64 key per point, equal for points in the same cubic cell of side h.

    Cell coordinates are exact while fewer than 2^52 cells span an axis (h is floored there); where
    the grid has more than 2^62 cells in all, the keys are the ranks of the coordinate rows.
    """
    lo = Y.min(axis=0)
    span = float((Y.max(axis=0) - lo).max())
    h = max(h, span * 2.0**-52, 1e-300)
    cells = np.floor((Y - lo) / h).astype(np.int64)
    dims = [int(c) + 1 for c in cells.max(axis=0)]
    if math.prod(dims) < 2**62:
        return np.ravel_multi_index(cells.T, dims)
    return np.unique(cells, axis=0, return_inverse=True)[1].ravel().astype(np.int64)


class _Cells:
    """Target points sorted into cubic cells of side h, each cell one contiguous block.

    Per cell: the centre of its points' bounding box and ``radius``, the largest distance from that
    centre to one of its points. A node farther than r + radius from the centre is farther than r
    from every point of the cell.
    """

    def __init__(self, Y: np.ndarray, h: float):
        M, D = Y.shape
        keys = _cell_keys(Y, h)
        order = np.argsort(keys, kind="stable")
        sk = keys[order]
        starts = np.flatnonzero(np.r_[True, sk[1:] != sk[:-1]])
        Ys = Y[order]
        self.h = h
        self.order = order
        self.bounds = np.r_[starts, M]
        self.sizes = np.diff(self.bounds).astype(np.float64)
        lo = np.minimum.reduceat(Ys, starts, axis=0)
        hi = np.maximum.reduceat(Ys, starts, axis=0)
        self.centres = 0.5 * (lo + hi)
        own = np.repeat(np.arange(len(starts)), np.diff(self.bounds))
        off = Ys - self.centres[own]
        self.radius = np.sqrt(np.maximum.reduceat(np.einsum("md,md->m", off, off), starts))
        self.Ys = Ys
        self.y2max = float(np.einsum("md,md->m", Ys, Ys).max())
        self.layouts: dict[type, tuple[np.ndarray, np.ndarray]] = {}

    def __len__(self) -> int:
        return len(self.centres)

    def layout(self, dtype: type) -> tuple[np.ndarray, np.ndarray]:
        """[y, 1, |y|^2]^T (D + 2, M) in Fortran order and [y, 1] (M, D + 1) of the sorted points:
        a cell's columns (rows) are a contiguous slice of either."""
        L = self.layouts.get(dtype)
        if L is None:
            L = self.layouts[dtype] = _block_layout(self.Ys, dtype)
        return L

    def candidates(self, Xbar: np.ndarray, r: float) -> list:
        """Per cell, the nodes within r + radius of its centre (a superset of those within r of
        any of its points)."""
        return cKDTree(Xbar).query_ball_point(self.centres, r + self.radius)


def estep_cells(
    Xbar: np.ndarray,
    cells: _Cells,
    cand: list,
    r: float,
    sigma2: float,
    mu: float,
    tol: float = ESTEP_TOL,
    dtype: type = np.float64,
) -> Posterior | None:
    """E-step per cell of target points over that cell's candidate nodes, with its error bound.

    Every node not among a cell's candidates is farther than r from each of its points, so the
    N - k dropped terms of a point's normaliser are each below exp(-r^2 / 2 sigma2): the relative
    error of that point's posteriors is at most (N - k) exp(-r^2 / 2 sigma2) / (sum_k K + c). That
    bound is computed for every point; points above ``tol`` get their exact column; if more than
    a tenth of the points need it, returns None (the caller runs another E-step). Each cell is one
    dense block product, so the arithmetic is that of the exact E-step on k x m blocks.
    ``dtype=np.float32`` as in :func:`estep_dense`.
    """
    N, D = Xbar.shape
    M = len(cells.Ys)
    x2 = np.einsum("nd,nd->n", Xbar, Xbar)
    sc = _Scale.of(float(x2.max()), cells.y2max, sigma2, mu, N, M, D, dtype)
    XaT = _node_factor(Xbar, x2, sc.inv, dtype).T  # (D + 2, N), C order: columns gather cheaply
    stats = np.zeros((N, D + 1))
    Pt1s = np.empty(M)
    bad = np.zeros(M, dtype=bool)
    log_norm = 0.0
    max_error = 0.0
    max_bound = -math.inf
    log_tol = math.log(tol)
    log_drop = -r * r * sc.inv  # each dropped term is below exp(log_drop)
    b = cells.bounds
    Ya_all, Y1_all = cells.layout(dtype)
    for i in range(len(cells)):
        lo, hi = b[i], b[i + 1]
        Ya, Y1 = Ya_all[:, lo:hi], Y1_all[lo:hi]
        idx = np.asarray(cand[i], dtype=np.intp)
        k = len(idx)
        if k == 0:  # no node within reach: the bound is N exp(log_drop) / c
            bound = math.log(N) + log_drop - sc.logc
            if bound > log_tol:
                bad[lo:hi] = True
            else:
                Pt1s[lo:hi] = 0.0
                log_norm += (hi - lo) * sc.logc
                max_error = max(max_error, math.exp(bound))
            continue
        Xs = XaT[:, idx].T  # (k, D + 2), Fortran order
        A = np.matmul(Xs, Ya, out=np.empty((k, hi - lo), dtype=dtype, order="F"))
        A, f, lognorm, pt1 = _normalise(A, sc)
        Pt1s[lo:hi] = pt1
        if k < N:
            # log of the bound: (N - k) exp(log_drop) / normaliser, per point
            lead = math.log(N - k) + log_drop
            worst = lead - float(lognorm.min())
            if worst > log_tol:
                out = lognorm < lead - log_tol
                bad[lo:hi] = out
                f = np.where(out, 0.0, f)
                lognorm = lognorm[~out]
                worst = lead - float(lognorm.min()) if len(lognorm) else -math.inf
            max_bound = max(max_bound, worst)
        log_norm += float(lognorm.sum())
        stats[idx] += A @ (Y1 * f[:, None].astype(dtype, copy=False))
    max_error = max(max_error, math.exp(max_bound))
    n_bad = int(bad.sum())
    if n_bad > M // 10:
        return None
    if n_bad:
        exact = estep_dense(Xbar, cells.Ys[bad], sigma2, mu, n_target=M)
        stats[:, :D] += exact.PY
        stats[:, D] += exact.P1
        Pt1s[bad] = exact.Pt1
        log_norm += exact.log_norm
    Pt1 = np.empty(M)
    Pt1[cells.order] = Pt1s
    return Posterior(stats[:, D].copy(), Pt1, np.ascontiguousarray(stats[:, :D]), log_norm, max_error)


class _Grid:
    """Target points pooled into cubic cells of side h: counts, centroids, sums of |y|^2."""

    def __init__(self, Y: np.ndarray, h: float):
        keys = _cell_keys(Y, h)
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


class AutoEStep:
    """The E-step strategy of :func:`ropecpd.register` and :func:`ropecpd.register_rigid`: chooses
    the E-step per iteration (see the module docstring), and remembers which ran.

    Y (M, D) the target (centred by the caller), N the nodes, mu the uniform weight of eq. (3).
    ``method="dense"`` (or "auto" on a small problem) runs the exact :func:`estep_dense` every
    time. Otherwise the candidates are the exact blocked E-step, the bound-checked cell E-step
    (each cell of target points against the nodes within reach of it), float32 variants of both
    while sigma2 still falls fast, and, while the cell side h <= sigma / ``GRID_RATIO`` and never
    for the last E-step of a run, the grid E-step on pooled points; the cheapest by a cost model
    is run. ``exact`` is False after an E-step whose error is not bound-checked (grid, float32):
    EM does not declare convergence on one.
    """

    _CELL_COST = 4000.0  # the fixed cost of one cell's block, in dense (node, point) entries
    _CELL_MIN_POINTS = 128  # cells are made coarser until they hold this many points on average

    def __init__(self, Y: np.ndarray, N: int, mu: float, method: Method = "dense"):
        self.Y = Y
        self.y2 = np.einsum("md,md->m", Y, Y)
        self.extent2 = float(self.y2.max())
        M = Y.shape[0]
        self.M = M
        self.N = N
        self.mu = mu
        self.targets: dict[type, DenseTarget] = {}
        self.enabled = method == "fast" or (method == "auto" and N >= 32 and N * M >= _AUTO_FAST_NM)
        self.grid_ok = self.enabled and M >= _GRID_MIN_M
        self.grid: _Grid | None = None
        self.used = {"dense": 0, "dense32": 0, "cells": 0, "cells32": 0, "grid": 0}
        # RMS radius about the origin (the target is centred by the caller): the cells' unit
        self.radius = max(math.sqrt(float(self.y2.sum()) / M), 1e-300) if self.enabled else 1.0
        self.cells: _Cells | None = None
        self._finest_j = -1100  # cells of side radius * 2^j with j below this hold too few points
        self._finest = 0.0
        self._cand: tuple[_Cells, float, list] | None = None
        self.settled = not self.enabled  # approximate E-steps only while sigma2 still falls fast
        self.last_was_grid = False
        self.max_error = 0.0

    def _grid_for(self, sigma2: float) -> _Grid:
        h = math.sqrt(sigma2) / GRID_RATIO
        if self.grid is None or self.grid.h > h or self.grid.h < h / 2:
            # cells a little finer than needed, so that they stay valid while sigma shrinks
            self.grid = _Grid(self.Y, h / math.sqrt(2.0))
        return self.grid

    @property
    def exact(self) -> bool:
        """Whether the last E-step was exact or bound-checked (not grid or float32)."""
        return not self.last_was_grid

    def __call__(
        self, Xbar: np.ndarray, sigma2: float, x2: np.ndarray | None = None, final: bool = False
    ) -> Posterior:
        """The posteriors for X_bar (N, D) at sigma2 (x2 is not used: each E-step forms its own)."""
        mu = self.mu
        self.last_was_grid = False
        self._cand = None
        if not self.enabled:
            self.used["dense"] += 1
            return estep_dense(Xbar, self._dense(np.float64), sigma2, mu)
        M, N = self.Y.shape[0], self.N
        options = [(float(N * M), "dense")]
        approx = not (final or self.settled)
        single_ok = sigma2 >= 1e-4 * self.extent2  # float32 round-off: eps |y|^2 / sigma2 small
        if approx and single_ok:
            options.append((0.5 * N * M, "dense32"))
        cells, r, cand = self._cand = self._cells_candidates(Xbar, sigma2)
        work = float(np.fromiter(map(len, cand), dtype=np.float64, count=len(cells)) @ cells.sizes)
        if work < N * M:
            work += self._CELL_COST * len(cells)
            options.append((work, "cells"))
            if approx and single_ok:
                options.append((0.5 * work, "cells32"))
        if self.grid_ok and approx:
            C = len(self._grid_for(sigma2))
            if 2 * C <= M:  # pooling must at least halve the targets to be worth its error
                options.append((float(N * C), "grid"))
        for _, kind in sorted(options):
            post = self._run(kind, Xbar, sigma2, mu)
            if post is not None:
                self.used[kind] += 1
                self.last_was_grid = kind in ("grid", "dense32", "cells32")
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

    def _cells_candidates(self, Xbar: np.ndarray, sigma2: float) -> tuple[_Cells, float, list]:
        """Cells for this sigma2 and each cell's candidate nodes.

        r is the radius at which N exp(-r^2 / 2 sigma2) = ESTEP_TOL * 1e-3, so points whose
        normaliser is at least 1e-3 are within the bound. Cell sides are powers of two times the
        target's radius, between r / 4 and r (candidates then reach at most about 1.9 r from a
        point), made coarser while the cells hold fewer than ``_CELL_MIN_POINTS`` points on average.
        """
        N, M = self.N, self.Y.shape[0]
        r = math.sqrt(2.0 * sigma2 * (math.log(N / ESTEP_TOL) + math.log(1e3)))
        c = self.cells
        if c is None or not (r / 4.0 <= c.h <= r or (c.h > r and c.h <= self._finest)):
            j = max(math.floor(math.log2(max(r / 2.0, 1e-300) / self.radius)), self._finest_j)
            while True:
                c = _Cells(self.Y, self.radius * 2.0**j)
                if len(c) * self._CELL_MIN_POINTS <= M or len(c) == 1:
                    break
                j += 1
                self._finest_j = j  # finer cells than these would hold too few points
            self._finest = self.radius * 2.0**self._finest_j
            self.cells = c
        return c, r, c.candidates(Xbar, r)

    def _run(self, kind: str, Xbar: np.ndarray, sigma2: float, mu: float) -> Posterior | None:
        M = self.Y.shape[0]
        if kind == "dense":
            return estep_dense(Xbar, self._dense(np.float64), sigma2, mu)
        if kind == "dense32":
            return estep_dense(Xbar, self._dense(np.float32), sigma2, mu)
        if kind in ("cells", "cells32"):
            assert self._cand is not None  # set by __call__ for this E-step
            cells, r, cand = self._cand
            dtype = np.float32 if kind == "cells32" else np.float64
            return estep_cells(Xbar, cells, cand, r, sigma2, mu, ESTEP_TOL, dtype)
        g = self.grid
        assert g is not None
        if g.dense is None:
            g.dense = DenseTarget(g.centroids, self.N, g.counts, M)
        post = estep_dense(Xbar, g.dense, sigma2, mu)
        return Posterior(post.P1, post.Pt1[g.inverse], post.PY, post.log_norm, post.max_error)

    def drop_approximations(self) -> None:
        """Forget what only the approximate E-steps use (the grid, float32 layouts): a final E-step
        is exact, and a result's lazy final statistics keep this object alive until read."""
        self.grid = None
        self._cand = None
        self.targets.pop(np.float32, None)

    def describe(self) -> list[str]:
        if not self.enabled:
            return []
        return [f"{kind}({n} E-steps)" for kind, n in self.used.items() if n]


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


# --------------------------------------------------------------------------------------------
# The tracker's E-step


def augmented(Y: np.ndarray, y2: np.ndarray | None = None) -> np.ndarray:
    """(D + 2, M) float32 [y, 1, -|y|^2 / 2]^T of points Y (M, D): one product with the node rows
    [x / s, -|x|^2 / (2 s), 1 / s] gives -|y - x|^2 / (2 s) for all pairs (s = 1: half the
    squared distances)."""
    M, D = Y.shape
    Ya = np.empty((D + 2, M), dtype=np.float32)
    Ya[:D] = Y.T
    Ya[D] = 1.0
    Ya[D + 1] = -0.5 * (np.einsum("md,md->m", Y, Y) if y2 is None else y2)
    return Ya


class Float32EStep:
    """The E-step for a small target (a tracker's cloud of a few hundred points) in float32, with
    an optional mixture weight per node.

    Y (M, D) the target in working units (centred, about unit size), y2 = |y|^2 (M,) and Ya its
    :func:`augmented` where the caller has them. prior (N,): mixture weights of the nodes relative
    to the uniform 1 / N of eq. (3) (they sum to N; 0: the node takes no points), added as
    log prior to every exponent of its row (floored at 1e-30: no share of any point).

    One float32 product gives every exponent -|y - x|^2 / (2 sigma2) and one more [P Y, P1] =
    K ([y, 1] / den); columns are never normalised in place. exp is the cost here; the
    posteriors' relative error, about 1e-7 (|x|^2 + |y|^2) / sigma2 in working units, stays
    below 1e-3 for the sigma2 a tracker uses (a thousandth of its unit and up), which moves no
    node measurably; it agrees with :func:`ropecpd.estep.estep_dense` to within 5e-4 of the
    largest value (tests/test_tracker.py). For speed (this runs a few times per camera frame)
    it forms only what the tracker's EM reads: P1, P Y and ``yPy`` (from the float32 |y|^2);
    ``Pt1`` is None, and ``log_norm`` and ``max_error`` are NaN (not formed per E-step).
    """

    exact = True  # within its stated error at every iteration: EM may stop on any
    __slots__ = ("M", "Ya", "Y1", "_Y1r", "sum_y2", "y2f", "mu", "logp", "_ones", "_Xa", "_cst")

    def __init__(
        self,
        Y: np.ndarray,
        mu: float,
        prior: np.ndarray | None = None,
        *,
        y2: np.ndarray | None = None,
        Ya: np.ndarray | None = None,
    ):
        M, D = Y.shape
        self.M = M
        y2 = np.einsum("md,md->m", Y, Y) if y2 is None else y2
        self.Ya = augmented(Y, y2) if Ya is None else Ya
        self.Y1 = np.empty((M, D + 1), dtype=np.float32)
        self.Y1[:, :D] = Y
        self.Y1[:, D] = 1.0
        self._Y1r = np.empty_like(self.Y1)  # [y, 1] / den, per E-step
        self.sum_y2 = float(y2.sum())
        self.y2f = y2.astype(np.float32)
        self.mu = mu
        self.logp = None if prior is None else np.log(np.maximum(prior, 1e-30))
        self._ones: np.ndarray | None = None
        self._Xa: np.ndarray | None = None

    def settle(self, sigma2_old: float, sigma2_new: float) -> None:
        pass

    def __call__(self, Xbar: np.ndarray, sigma2: float, x2: np.ndarray | None = None) -> Posterior:
        """The posteriors for X_bar (N, D) at sigma2; x2: |x_bar_n|^2 (N,) where known."""
        N, D = Xbar.shape
        Xa = self._Xa
        if Xa is None or Xa.shape[0] != N:
            Xa = self._Xa = np.empty((N, D + 2), dtype=np.float32)
            self._ones = np.ones(N, dtype=np.float32)
            self._cst = (2.0 * math.pi) ** (0.5 * D) * self.mu / (1.0 - self.mu) * N / self.M
        inv = 1.0 / sigma2
        # node rows [x / sigma2, -|x|^2 / (2 sigma2) + log prior, 1 / sigma2], formed in float64
        Xa[:, :D] = Xbar * inv
        Xa[:, D] = (np.einsum("nd,nd->n", Xbar, Xbar) if x2 is None else x2) * (-0.5 * inv)
        if self.logp is not None:
            Xa[:, D] += self.logp
        Xa[:, D + 1] = inv
        K = Xa @ self.Ya  # <= 0 up to round-off of about 1e-7 (|x|^2 + |y|^2) / (2 sigma2)
        np.exp(K, out=K)
        c = max(self._cst * sigma2 ** (0.5 * D), 1e-30)
        r = self._ones @ K
        r += c
        np.reciprocal(r, out=r)
        R = (K @ np.multiply(self.Y1, r[:, None], out=self._Y1r)).astype(np.float64)
        yPy = self.sum_y2 - c * float(r @ self.y2f)
        P1 = R[:, D]
        return Posterior(P1, None, R[:, :D], math.nan, math.nan, yPy, float(P1.sum()))
