"""The exact E-step of CPD, eqs. (2)-(4) of Tang, Wang & Tomizuka (RA-L 2018): the reference.

The mixture has N Gaussians of variance sigma2 centred on X_bar (N, D) plus a uniform component of
weight mu over the M target points Y (M, D). The posterior of node n for point y_m is

    P[n, m] = p(n | y_m) = K[n, m] / (sum_k K[k, m] + c),   K[n, m] = exp(-|y_m - x_bar_n|^2 / (2 sigma2)),
    c = (2 pi sigma2)^(D/2) mu / (1 - mu) N / M,

and EM needs only its sums (:class:`Posterior`): P1 = P 1 (N), Pt1 = P^T 1 (M), P Y (N, D) and
sum_m log(sum_n K[n, m] + c) (the likelihood of eq. (5) up to constants).

:func:`estep_dense` evaluates them exactly, in blocks of target points, so there is no (M, N, D)
temporary and never more than an N x 2^18/N block of K (2 MB) at once. Where the uniform term
normalises every column it runs directly; otherwise in the log domain, so a node far from every
point, a far outlier or a tiny sigma2 underflows to an exact 0 posterior, never to 0 / 0. Kernel
values below e^-40 c / N (all of them together under 1e-17 of any normaliser) are taken as 0, and
once they are most of the block (sigma small against the set), exp runs only on the others.

The fast E-steps, each with its stated error, live in :mod:`ropecpd.fast`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

_EPS = {"d": float(np.finfo(np.float64).eps), "f": float(np.finfo(np.float32).eps)}
_BLOCK = 1 << 18  # elements of one dense E-step block (2 MB of float64: stays in cache)


@dataclass(slots=True, eq=False)
class Posterior:
    """Sufficient statistics of the E-step for X_bar (N, D) against Y (M, D).

    Not frozen, as the fits of :mod:`ropecpd.em` are not: one is made every EM iteration, and a
    frozen dataclass's ``__init__`` (a guarded ``object.__setattr__`` per field) cost the
    tracker 2-3 % of its frame time. Nothing changes one after it is made."""

    P1: np.ndarray  # (N,) sum over m of p(n | y_m)
    Pt1: np.ndarray | None  # (M,) sum over n of p(n | y_m): the share of y_m not taken as an
    # outlier (None where the E-step does not form it; yPy is then given)
    PY: np.ndarray  # (N, D) P @ Y
    log_norm: float  # sum over m of log(sum_n K[n, m] + c); NaN where the E-step does not form it
    max_error: float  # bound on each posterior's relative error (0 for the exact E-step; NaN: not formed)
    yPy: float | None = None  # Pt1 . |y|^2, where the E-step forms it itself (else from Pt1)
    Np: float = math.nan  # sum_n P1: the points' total share not taken as outliers

    def __post_init__(self) -> None:
        if self.Np != self.Np:  # not given: formed here
            self.Np = float(self.P1.sum())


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
