"""Coherent point drift, as Section III of Tang, Wang & Tomizuka (RA-L 2018) writes it.

Notation is the paper's: the source X (N, D) moves, the target Y (M, D) is observed. The mixture
has N Gaussians of variance sigma2 centred on X_bar = X + G W (eq. 10) plus a uniform component of
weight mu (eqs. 2-4). EM maximises Q~ of eq. (9):

* E-step: P[n, m] = p(n | y_m) = K[n, m] / (sum_k K[k, m] + c),
  K = exp(-|y_m - x_bar_n|^2 / (2 sigma2)), c = (2 pi sigma2)^(D/2) mu / (1 - mu) N / M.
  Evaluated in the log domain, so a node far from every point, a far outlier or a tiny sigma2
  underflows to an exact 0 posterior, never to 0 / 0. Kernel values below e^-40 c / N (all of
  them together under 1e-17 of any normaliser) are taken as 0, and once they are most of the
  block (sigma small against the set), exp runs only on the others.
* M-step (stable form): (diag(P1) G + lam sigma2 I) W = P Y - diag(P1) X, then
  sigma2 = (Pt1 . |y|^2 - 2 tr((P Y)^T X_bar) + P1 . |x_bar|^2) / (Np D).

Fast paths (``method="auto"`` picks them only where their stated error holds):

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
"""Cell E-step: bound on each posterior's error relative to its column normaliser."""
GRID_RATIO = 10.0
"""Grid E-step: cell side at most sigma / GRID_RATIO."""
_EPS = {"d": float(np.finfo(np.float64).eps), "f": float(np.finfo(np.float32).eps)}
_BLOCK = 1 << 18  # elements of one dense E-step block (2 MB of float64: stays in cache)
_GRID_MIN_M = 2000
_AUTO_LOWRANK_N = 300
_AUTO_FAST_NM = 1_000_000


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
    product [2 x / (2 sigma2), -|x|^2 / (2 sigma2), -1 / (2 sigma2)] . [y, 1, |y|^2] per block,
    and the statistics [P Y, P1] one more, against [y, 1] (m, D + 1).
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
            wc = None if weights is None else weights[lo : lo + step]
            self.blocks.append((lo, *_block_layout(Yc, dtype), wc))


def _block_layout(Yc: np.ndarray, dtype: type) -> tuple[np.ndarray, np.ndarray]:
    """[y, 1, |y|^2]^T (D + 2, m) in Fortran order and [y, 1] (m, D + 1) for one block of points.

    Fortran order, so that the columns of any run of points (a cell of :class:`_Cells`) are a
    contiguous slice that the distance product takes without a copy.
    """
    m, D = Yc.shape
    Ya = np.empty((D + 2, m), dtype=dtype, order="F")
    Ya[:D] = Yc.T
    Ya[D] = 1.0
    Ya[D + 1] = np.einsum("md,md->m", Yc, Yc)
    Y1 = np.empty((m, D + 1), dtype=dtype)
    Y1[:, :D] = Yc
    Y1[:, D] = 1.0
    return Ya, Y1


@dataclass(frozen=True)
class _Scale:
    """The per-sigma2 constants of an E-step (module docstring, and :func:`estep_dense`)."""

    logc: float
    c: float
    inv: float  # 1 / (2 sigma2)
    direct: bool
    lo_clip: float

    @staticmethod
    def of(x2max: float, y2max: float, sigma2: float, mu: float, N: int, M: int, D: int, dtype) -> _Scale:
        logc = _log_c(sigma2, mu, N, M, D)
        inv = 1.0 / (2.0 * sigma2)
        eps = _EPS[np.dtype(dtype).char]
        direct = logc > -575.0 and eps * inv * (x2max + y2max) < 1.0
        c = math.exp(logc) if direct else 0.0
        # direct: terms below e^-40 c / N add < 1e-17 of c to any normaliser; clipping them there
        # keeps exp off its slow path near underflow
        lo_clip = max(-700.0, logc - math.log(N) - 40.0) if direct else -600.0
        return _Scale(logc, c, inv, direct, lo_clip)


def _node_factor(Xbar: np.ndarray, x2: np.ndarray, inv: float, dtype: type) -> np.ndarray:
    """[2 x / (2 sigma2), -|x|^2 / (2 sigma2), -1 / (2 sigma2)] (N, D + 2), Fortran order."""
    N, D = Xbar.shape
    Xa = np.empty((N, D + 2), dtype=dtype, order="F")
    np.multiply(Xbar, 2.0 * inv, out=Xa[:, :D], casting="unsafe")
    np.multiply(x2, -inv, out=Xa[:, D], casting="unsafe")
    Xa[:, D + 1] = -inv
    return Xa


_SPARSE_EXP = 0.6  # below this share of entries above the clip, exp runs on those entries only


def _normalise(A: np.ndarray, sc: _Scale) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Exponentiate a block of exponents A (k, m) and normalise its columns.

    Returns (K, f, lognorm, pt1): K holds the kernel values (A itself, overwritten, or a new
    array), the posteriors are K * f per column, lognorm = log(sum_k K + c) and pt1 the column's
    inlier share. Direct where ``sc.direct``: entries below the clip (each under e^-40 c / N, so
    all of them together under 1e-17 of any normaliser) are raised to it, or, where they are most
    of the block, taken as 0 and skipped by exp. Otherwise in the log domain with the column max
    taken out, so nothing underflows to 0 / 0.
    """
    if sc.direct:
        keep = np.greater(A, sc.lo_clip)
        if np.count_nonzero(keep) < _SPARSE_EXP * keep.size:
            K = np.zeros(A.shape, dtype=A.dtype, order="F")
            np.exp(A, out=K, where=keep)
        else:
            K = A
            np.maximum(A, sc.lo_clip, out=A)  # keeps exp off its slow path near underflow
            np.exp(A, out=A)
        den = K.sum(axis=0, dtype=np.float64)
        den += sc.c
        f = 1.0 / den
        return K, f, np.log(den), 1.0 - sc.c * f
    amax = A.max(axis=0)
    A -= amax
    np.maximum(A, sc.lo_clip, out=A)  # < 1e-260 of the column's largest; keeps exp fast
    np.exp(A, out=A)
    s = A.sum(axis=0, dtype=np.float64)  # >= 1: the largest term is exp(0)
    lognorm = np.logaddexp(amax + np.log(s), sc.logc)
    f = np.exp(amax - lognorm)
    return A, f, lognorm, s * f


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
    x2 = np.einsum("nd,nd->n", Xbar, Xbar)
    sc = _Scale.of(float(x2.max()), T.y2max, sigma2, mu, N, T.n_target, D, dtype)
    Xa = _node_factor(Xbar, x2, sc.inv, dtype)
    stats = np.zeros((N, D + 1))
    Pt1 = np.empty(T.M)
    log_norm = 0.0
    for lo, Ya, Y1, wc in T.blocks:
        A = np.matmul(Xa, Ya, out=np.empty((N, Ya.shape[1]), dtype=dtype, order="F"))
        # A (N, m) = -|y - x|^2 / (2 sigma2), up to round-off
        K, f, lognorm, pt1 = _normalise(A, sc)
        Pt1[lo : lo + len(f)] = pt1
        if wc is not None:
            f = f * wc
            lognorm = lognorm * wc
        stats += K @ (Y1 * f[:, None].astype(dtype, copy=False))
        log_norm += float(lognorm.sum())
    return Posterior(stats[:, D].copy(), Pt1, np.ascontiguousarray(stats[:, :D]), log_norm, 0.0)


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


class _EStep:
    """Chooses the E-step per iteration (see the module docstring), and remembers which ran.

    The candidates are the exact blocked E-step, the bound-checked cell E-step (each cell of
    target points against the nodes within reach of it), float32 variants of both while sigma2
    still falls fast, and, while the cell side h <= sigma / ``GRID_RATIO`` and never for the last
    E-step of a run, the grid E-step on pooled points; the cheapest by a cost model is run.
    """

    _CELL_COST = 4000.0  # the fixed cost of one cell's block, in dense (node, point) entries
    _CELL_MIN_POINTS = 128  # cells are made coarser until they hold this many points on average

    def __init__(self, Y: np.ndarray, N: int, method: Method):
        self.Y = Y
        self.y2 = np.einsum("md,md->m", Y, Y)
        self.extent2 = float(self.y2.max())
        M = Y.shape[0]
        self.N = N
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

    def __call__(self, Xbar: np.ndarray, sigma2: float, mu: float, final: bool = False) -> Posterior:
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
    """(mean, RMS distance from it) of a point set."""
    n = P.shape[0]
    mean = P.sum(axis=0) / n
    C = P - mean
    return mean, math.sqrt(float(np.einsum("nd,nd->", C, C)) / n)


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


@dataclass(frozen=True)
class _FinalStats:
    log_likelihood: float
    objective: float
    explained: float
    P1: np.ndarray
    Pt1: np.ndarray
    estep_error: float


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
    _frame: _Frame = field(default=None, repr=False)  # type: ignore[assignment]
    _centers: np.ndarray = field(default=None, repr=False)  # type: ignore[assignment]
    _pre: tuple[np.ndarray, np.ndarray] | None = field(default=None, repr=False)
    _final: Callable[[], _FinalStats] | None = field(default=None, repr=False)

    # The statistics at the final parameters take one more E-step, run on first access of any of
    # them (most callers want only the points, the transform and sigma^2).
    @cached_property
    def _stats(self) -> _FinalStats:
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
    D = X.shape[1]
    mx, rx = _rms_frame(X)
    my, ry = _rms_frame(Y)
    return (rx * rx + ry * ry + float((mx - my) @ (mx - my))) / D


def _sigma2_floor(Y: np.ndarray, r: float | None = None) -> float:
    """The smallest sigma2 EM may reach: 1e-12 of the squared RMS radius r of Y."""
    r = _rms_frame(Y)[1] if r is None else r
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
    method: "dense" is the exact reference; "fast" uses the low-rank kernel and the cell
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
    r2 = _rms_frame(Yw)[1] ** 2
    floor = _sigma2_floor(Yw, math.sqrt(r2))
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

    parts = ["dense" if kernel.Q is None else f"lowrank(K={kernel.rank})", *estep.describe()]
    estep.drop_approximations()

    def final() -> _FinalStats:
        post = estep(Xbar, sig2, mu, final=True)
        q = _log_likelihood(post, sig2, mu, N, M, D, _weighted_sq(post, y2, Xbar))
        objective = q - 0.5 * lam * float(W.ravel() @ GW.ravel())  # tr(W^T G W)
        return _FinalStats(q, objective, post.Np / M, post.P1, post.Pt1, estep.max_error)

    return Registration(
        points=Xbar * frame.dst_scale + frame.dst_offset,
        W=W,
        sigma2=sig2 * frame.dst_scale**2,
        iterations=it,
        converged=converged,
        beta=beta,
        lam=lam,
        mu=mu,
        method="+".join(parts),
        prealign=pre_result,
        _frame=frame,
        _centers=Xw,
        _pre=pre,
        _final=final,
    )
