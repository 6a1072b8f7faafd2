"""Find a rope in one cloud: an ordered chain of evenly spaced nodes from one end to the other.

Steps (all O(M log M) in the number of points after downsampling):

1. Drop non-finite rows; voxel-downsample raw clouds to about ``target_points`` centroids.
2. Euclidean minimum spanning tree (EMST), taken from the Delaunay graph (the EMST is a subgraph
   of it, so gaps from occlusion are bridged by their shortest link).
3. Noise: cut tree edges longer than ``gap_factor`` times the median edge; components with fewer
   than ``min_component`` of the points are dropped as outliers, the rest are joined again by the
   EMST of what is kept.
4. The tree's diameter (two Dijkstra passes) runs from one rope end to the other; branches that the
   rope's thickness grows off it are ignored.
5. Every kept point takes the arclength of its nearest diameter vertex as its parameter t; a
   penalised B-spline c(t) (P-spline: least squares plus a second-difference penalty, so occlusion
   gaps stay well posed) gives the centreline, resampled at equal arclength.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.sparse
from scipy.interpolate import BSpline
from scipy.sparse.csgraph import connected_components, dijkstra, minimum_spanning_tree
from scipy.spatial import Delaunay, QhullError, cKDTree

from .checks import finite_rows, positive, positive_int
from .strands import least_bending_path

__all__ = ["ChainFit", "find_chain", "resample_chain"]


@dataclass(frozen=True)
class ChainFit:
    """A chain found in a cloud.

    nodes: (n_nodes, 3) metres, ordered end to end, equally spaced along the fitted centreline.
    length: polyline length of the nodes, metres. spacing: length / (n_nodes - 1), metres.
    used: (downsampled) points kept as rope; dropped: (downsampled) points taken as noise.
    residual: median distance of the kept points to the chain polyline, metres.
    crossed: the chain was found through the rope's crossings with itself (the least bending
    path of :mod:`ropecpd.strands`, not the tree's longest path); its length may then fall short
    of the rope's (an end lying on the other strand, tight lobes).
    """

    nodes: np.ndarray
    length: float
    spacing: float
    used: int
    dropped: int
    residual: float
    crossed: bool = False


def _finite_cloud(cloud: object) -> np.ndarray:
    return finite_rows(cloud)[0]


def _voxel_centroids(Y: np.ndarray, size: float, return_counts: bool = False):
    """Centroid of the points in each occupied cube of edge ``size`` (one 1-D unique on packed keys)."""
    k = np.floor((Y - Y.min(axis=0)) / size).astype(np.int64)
    span = k.max(axis=0) + 1
    key = (k[:, 0] * span[1] + k[:, 1]) * span[2] + k[:, 2]
    _, inv, counts = np.unique(key, return_inverse=True, return_counts=True)
    out = np.empty((len(counts), 3))
    for d in range(3):
        out[:, d] = np.bincount(inv, weights=Y[:, d]) / counts
    return (out, counts) if return_counts else out


def _downsample(Y: np.ndarray, target: int) -> np.ndarray:
    """Voxel centroids, about ``target`` of them on the rope; a rope is 1-D, so the count scales as
    1 / size. In dense clouds (voxels holding 3 or more points on median) voxels with a single
    point are isolated noise and dropped; they are not counted when sizing either.
    """
    if len(Y) <= target:
        return Y
    extent = float(np.linalg.norm(Y.max(axis=0) - Y.min(axis=0)))
    size = extent / target
    V, counts = Y, np.ones(len(Y), int)
    for _ in range(5):
        V, counts = _voxel_centroids(Y, size, return_counts=True)
        dense = np.median(counts) >= 3
        n = int((counts >= 2).sum()) if dense else len(V)
        if 0.6 * target <= n <= 1.5 * target:
            break
        size *= max(0.25, min(4.0, n / target))
    if np.median(counts) >= 3:
        V = V[counts >= 2]
    return V


def _emst(P: np.ndarray) -> scipy.sparse.csr_matrix:
    """Euclidean minimum spanning tree of P (K, 3) from its Delaunay edges, symmetric CSR."""
    K = len(P)
    if K <= 3:
        i, j = np.triu_indices(K, 1)
    else:
        try:
            tri = Delaunay(P, qhull_options="QJ Qbb")
            s = tri.simplices
        except QhullError:  # fully degenerate (all points on a line): chain them in order
            order = np.argsort(P @ (P[-1] - P[0]))
            s = np.stack([order[:-1], order[1:]], axis=1)
        pairs = [s[:, [a, b]] for a in range(s.shape[1]) for b in range(a + 1, s.shape[1])]
        e = np.concatenate(pairs, axis=0).astype(np.int64)
        key = np.unique(np.minimum(e[:, 0], e[:, 1]) * K + np.maximum(e[:, 0], e[:, 1]))
        i, j = key // K, key % K
    w = np.linalg.norm(P[i] - P[j], axis=1) + 1e-12  # zero weights would read as missing edges
    G = scipy.sparse.coo_matrix((w, (i, j)), shape=(K, K)).tocsr()
    T = minimum_spanning_tree(G)
    return (T + T.T).tocsr()


def _diameter(T: scipy.sparse.csr_matrix) -> np.ndarray:
    """Vertices of the longest path of a tree, in order (two Dijkstra passes)."""
    d0 = dijkstra(T, indices=0)
    a = int(np.argmax(np.where(np.isfinite(d0), d0, -1.0)))
    da, pred = dijkstra(T, indices=a, return_predecessors=True)
    b = int(np.argmax(np.where(np.isfinite(da), da, -1.0)))
    path = [b]
    while path[-1] != a:
        path.append(int(pred[path[-1]]))
    return np.asarray(path[::-1])


def resample_chain(curve: np.ndarray, n_nodes: int) -> np.ndarray:
    """(n_nodes, D) points at equal arclength along the polyline ``curve`` (K, D), ends kept."""
    seg = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    if s[-1] <= 0:
        return np.repeat(curve[:1], n_nodes, axis=0)
    q = np.linspace(0.0, s[-1], n_nodes)
    return np.stack([np.interp(q, s, curve[:, d]) for d in range(curve.shape[1])], axis=1)


def _pspline(t: np.ndarray, Y: np.ndarray, t_max: float, n_knots: int, smooth: float) -> BSpline:
    """Cubic B-spline c(t) minimising sum |y - c(t)|^2 + smooth * |second differences of coefs|^2."""
    k = 3
    inner = np.linspace(0.0, t_max, n_knots)
    knots = np.concatenate([[0.0] * k, inner, [t_max] * k])
    B = BSpline.design_matrix(np.clip(t, 0.0, t_max), knots, k).tocsr()
    nc = B.shape[1]
    # the normal matrix is symmetric and banded (k above the diagonal): a banded Cholesky solve,
    # which also stays clear of multithreaded BLAS (small dense solves there stall on a busy machine)
    BtB = (B.T @ B).tocsr()
    ab = np.zeros((k + 1, nc))
    for d in range(k + 1):
        ab[k - d, d:] = BtB.diagonal(d)
    # second differences: D^T D has the bands [1, -4, 6, -4, 1], lighter in the first and last rows
    ones = np.ones(nc - 2)
    dd0 = np.zeros(nc)
    dd0[:-2] += 1.0
    dd0[1:-1] += 4.0
    dd0[2:] += 1.0
    dd1 = np.zeros(nc - 1)
    dd1[:-1] -= 2.0 * ones
    dd1[1:] -= 2.0 * ones
    ab[k] += smooth * dd0 + 1e-9
    ab[k - 1, 1:] += smooth * dd1
    ab[k - 2, 2:] += smooth * ones
    C = scipy.linalg.solveh_banded(ab, np.asarray(B.T @ Y), check_finite=False)
    return BSpline(knots, C, k)


def find_chain(
    cloud: np.ndarray,
    n_nodes: int = 50,
    *,
    target_points: int = 600,
    gap_factor: float = 4.0,
    min_component: float = 0.05,
    knot_spacing: float | None = None,
) -> ChainFit:
    """Fit an ordered chain of ``n_nodes`` evenly spaced nodes to a rope seen in ``cloud`` (M, 3) metres.

    target_points: raw clouds are voxel-downsampled to about this many centroids.
    gap_factor: tree edges longer than this times the median edge separate noise from rope.
    min_component: components holding less than this share of the points are noise.
    knot_spacing: spline knot spacing along the rope, metres; default the larger of 4 median tree
        edges and 3 rope thicknesses (twice the median distance of the points to the diameter).

    Which end comes first is arbitrary (the diameter's). Raises ValueError when fewer than
    ``max(8, n_nodes // 5)`` finite points remain or no rope-like component is found.
    """
    n_nodes = positive_int("n_nodes", n_nodes)
    if n_nodes < 2:
        raise ValueError(f"n_nodes must be at least 2, got {n_nodes}")
    gap_factor = positive("gap_factor", gap_factor)
    Y = _finite_cloud(cloud)
    need = max(8, n_nodes // 5)
    if len(Y) < need:
        raise ValueError(f"cloud has {len(Y)} finite points; finding a rope needs at least {need}")
    P = _downsample(Y, positive_int("target_points", target_points))
    n_in = len(P)

    # noise: cut long tree edges, keep the large components, span them again
    T = _emst(P)
    Tu = scipy.sparse.triu(T).tocoo()
    med = float(np.median(Tu.data)) if Tu.nnz else 0.0
    short = Tu.data <= gap_factor * max(med, 1e-9)
    C = scipy.sparse.coo_matrix((Tu.data[short], (Tu.row[short], Tu.col[short])), shape=T.shape)
    _, lab = connected_components(C, directed=False)
    sizes = np.bincount(lab)
    keep = sizes[lab] >= max(3.0, min_component * n_in)
    if keep.sum() < max(4, need // 2):
        raise ValueError("no rope-like component found in the cloud (only scattered points)")
    if not keep.all():
        P = P[keep]
        T = _emst(P)

    path = _diameter(T)
    V = P[path]
    sv = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(V, axis=0), axis=1))])
    t_max = float(sv[-1])
    if t_max <= 0.0:
        raise ValueError("the cloud's rope component has no extent")
    dpath, near = cKDTree(V).query(P)
    t = sv[near]
    step = med if med > 0 else t_max / max(len(P), 1)
    # knots a few rope thicknesses apart, so the spline follows the rope, not the path's zigzag
    thick = 2.0 * float(np.median(dpath))
    through = _through_crossings(P, V, sv, dpath, thick, step)
    if through is not None:  # the rope crosses itself: the least bending path, not the tree's
        P, t, thick = through
        t_max = float(t.max())
    ks = max(4.0 * step, 3.0 * thick) if knot_spacing is None else positive("knot_spacing", knot_spacing)
    n_knots = int(min(max(4, math.ceil(t_max / ks) + 1), max(4, len(P) // 3)))
    # a penalty strong enough that the curve does not follow the points' scatter across the rope's
    # width (a depth camera's half tube): that zigzag made the chain 2-4 % longer than the rope
    spline = _pspline(t, P, t_max, n_knots, smooth=3e-2 * len(P) / n_knots)
    curve = spline(np.linspace(0.0, t_max, max(20 * n_nodes, 200)))
    nodes = resample_chain(curve, n_nodes)
    length = float(np.linalg.norm(np.diff(nodes, axis=0), axis=1).sum())  # the dense curve carries noise
    resid = polyline_distance(P, nodes)
    spacing = length / (n_nodes - 1)
    return ChainFit(
        nodes, length, spacing, int(len(P)), int(n_in - len(P)), float(np.median(resid)), through is not None
    )


COVER_LOSS = 0.01
"""The least bending path through crossings (:mod:`ropecpd.strands`) replaces the tree's longest
path unless it runs within ``COVER_WIDTHS`` rope widths of this share of the points fewer than
the tree's path does (it dropped a piece of rope)."""

COVER_WIDTHS = 1.5


def _through_crossings(
    P: np.ndarray, V: np.ndarray, sv: np.ndarray, dpath: np.ndarray, thick: float, step: float
) -> tuple[np.ndarray, np.ndarray, float] | None:
    """Where the rope in P (K, 3) crosses itself: (the points kept, their arclength t along the
    least bending path of :mod:`ropecpd.strands`, the rope's thickness off that path). None where
    that path runs along the tree's longest path V (J, 3) (arclength sv (J,); each point
    ``dpath`` (K,) from its nearest vertex) in its order, or covers fewer of the points.
    thick: the thickness read off the tree's path; step: the median tree edge."""
    width = max(thick, 3.0 * step)
    for _ in range(2):
        Vc = _contract(P, _voxel_centroids(P, width), width)
        if len(Vc) < 6:
            return None
        # short ends just past a crossing kept (a rope's end that has only just crossed a strand)
        W = least_bending_path(Vc, _emst(Vc), width, tails=True)
        if W is None:
            return None
        if _same_path(W, V, sv, width):
            return None
        t, keep, d = _along(P, W, width)
        if keep.sum() < 4:
            return None
        new_thick = 2.0 * float(np.median(d[keep]))
        # read off a path that missed part of the rope, the thickness was too large: once again
        if max(new_thick, 3.0 * step) >= 0.75 * width:
            break
        width = max(new_thick, 3.0 * step)
    reach = COVER_WIDTHS * width
    if (d <= reach).mean() < (dpath <= reach).mean() - COVER_LOSS:
        return None
    return P[keep], t[keep], new_thick


def _same_path(W: np.ndarray, V: np.ndarray, sv: np.ndarray, width: float) -> bool:
    """Whether the ordered polyline W (I, 3) runs along the path V (J, 3) (arclength sv (J,)):
    every vertex within ``COVER_WIDTHS`` widths of it, never going back along it by more than
    three widths (a path through a crossing passes the same place twice)."""
    d, near = cKDTree(V).query(W)
    if (d > COVER_WIDTHS * width).any():
        return False
    s = sv[near] if sv[near[-1]] >= sv[near[0]] else sv[-1] - sv[near]
    return bool((np.maximum.accumulate(s) - s).max() <= 3.0 * width)


def _contract(P: np.ndarray, S: np.ndarray, width: float, rounds: int = 2) -> np.ndarray:
    """Seeds S (J, 3) moved onto the rope's axis: each towards the mean of the points of P (K, 3)
    within ``width`` of it, across the points' principal direction there only (along the rope a
    mean would draw the seeds together)."""
    tree = cKDTree(P)
    S = S.copy()
    for _ in range(rounds):
        for j, nb in enumerate(tree.query_ball_point(S, width)):
            if len(nb) < 3:
                continue
            Q = P[nb]
            m = Q.mean(axis=0)
            _, _, vt = np.linalg.svd(Q - m, full_matrices=False)
            step = m - S[j]
            S[j] += step - float(step @ vt[0]) * vt[0]
    return S


def _along(P: np.ndarray, W: np.ndarray, width: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Each point of P (K, 3) placed along the ordered polyline W (J, 3): (t (K,) arclength, shifted
    to start at 0; keep (K,) bool, False for points nearly as near to a place of W more than three
    widths away along it, beside a crossing; d (K,) distance to W)."""
    sw = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(W, axis=0), axis=1))])
    k = min(6, len(W))
    dk, idx = cKDTree(W).query(P, k)
    i0 = idx[:, 0]
    keep = ~((np.abs(sw[idx] - sw[i0][:, None]) > 3.0 * width) & (dk < dk[:, :1] + 0.5 * width)).any(axis=1)
    Tw = np.gradient(W, axis=0)
    Tw /= np.maximum(np.linalg.norm(Tw, axis=1, keepdims=True), 1e-12)
    along = np.einsum("kd,kd->k", P - W[i0], Tw[i0])
    lo = np.where(i0 == 0, -2.0 * width, -0.5 * width)
    hi = np.where(i0 == len(W) - 1, 2.0 * width, 0.5 * width)
    t = sw[i0] + np.clip(along, lo, hi)
    t -= t[keep].min() if keep.any() else t.min()
    return np.maximum(t, 0.0), keep, polyline_distance(P, W)


def _segment_distances(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(K, N - 1) distance of each point of P (K, D) to each segment of the chain X (N, D)."""
    A, AB = X[:-1], np.diff(X, axis=0)
    L2 = np.maximum(np.einsum("sd,sd->s", AB, AB), 1e-18)
    u = np.clip(np.einsum("ksd,sd->ks", P[:, None, :] - A[None], AB) / L2, 0.0, 1.0)
    C = A[None] + u[..., None] * AB[None]
    return np.sqrt(((P[:, None, :] - C) ** 2).sum(-1))


def polyline_distance(P: np.ndarray, X: np.ndarray) -> np.ndarray:
    """(K,) distance of each point of P (K, D) to the polyline through X (N, D)."""
    best = np.empty(len(P))
    for lo in range(0, len(P), 4096):
        best[lo : lo + 4096] = _segment_distances(P[lo : lo + 4096], X).min(axis=1)
    return best


MEND_POINTS = 4000
"""Clouds larger than this are voxel-downsampled for :func:`mend_ends` (a quarter spacing, then
coarser until they fit): its distances are points by segments."""


def _without_ends(D: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """From D (M, N - 1), points by segments of a chain: (M, N - 1) each point's distance to
    segments 0 .. s, and to segments s .. N - 2 (the chain without its last, or first, nodes)."""
    return np.minimum.accumulate(D, axis=1), np.minimum.accumulate(D[:, ::-1], axis=1)[:, ::-1]


MEND_BIN = 0.5
"""Width of the bins, in node spacings, in which :func:`mend_ends` averages the points it lays
an end along (about a rope thickness: the points of one bin lie round one place on the rope)."""


def _regrow(
    anchor: np.ndarray, P: np.ndarray, spacing: float, k: int, hop: float, first: float
) -> np.ndarray | None:
    """(k, 3) nodes from ``anchor`` (3,) along the points P (K, 3) that it reaches by steps of at
    most ``hop`` (the first, from the anchor, up to ``first``; Dijkstra over the points), one
    spacing apart along that way: each the mean of the points about its distance along it,
    interpolated over bins the points leave empty (a stretch hidden under another strand). None
    where the points reached do not go on for k spacings (less half of one) or reach nothing."""
    if len(P) == 0:
        return None
    n = len(P)
    pairs = cKDTree(P).query_pairs(hop, output_type="ndarray")
    d0 = np.linalg.norm(P - anchor, axis=1)
    start = np.flatnonzero(d0 <= first)
    if len(start) == 0:
        return None
    i = np.concatenate([pairs[:, 0] + 1, np.zeros(len(start), int)])
    j = np.concatenate([pairs[:, 1] + 1, start + 1])
    Q = np.vstack([anchor[None], P])
    w = np.linalg.norm(Q[i] - Q[j], axis=1)
    G = scipy.sparse.coo_matrix((w, (i, j)), shape=(n + 1, n + 1)).tocsr()
    t = dijkstra(G, directed=False, indices=0)[1:]
    seen = np.isfinite(t)
    if float(t[seen].max()) < (k - 0.5) * spacing:
        return None
    t, R = t[seen], P[seen]
    width = MEND_BIN * spacing
    b = np.floor(t / width).astype(int)
    used = np.unique(b)
    centres = np.array([R[b == u].mean(axis=0) for u in used])
    at = np.concatenate([[0.0], [float(t[b == u].mean()) for u in used]])
    line = np.vstack([anchor[None], centres])
    want = spacing * np.arange(1, k + 1)
    return np.column_stack([np.interp(want, at, line[:, d]) for d in range(3)])


def mend_ends(
    nodes: np.ndarray,
    cloud: np.ndarray,
    spacing: float,
    far: float,
    most: int | None = None,
    gain: float | None = None,
) -> tuple[np.ndarray, int]:
    """The chain ``nodes`` (N, 3), metres, with an end that went astray laid along the rope the
    cloud (M, 3) shows past the rest of the chain, and how many of the cloud's points then lie
    more than ``far`` metres from it (the mended chain's; the chain as it was when no mend
    helps). Nodes and cloud in the same frame: the chain where its points lie.

    A tracked end can come away from its rope and stay away: a strand carried over it drags its
    nodes along, and CPD takes the points it left for outliers. The rest of the chain still
    follows the rope, and the end's points are the ones it leaves unexplained. So, for each end
    and each k up to ``most`` (default N // 5): drop the end's k nodes; take the points farther
    than ``far`` from the rest of the chain that its new last node reaches by steps of at most
    a spacing (the first step up to two: the end may pass under a strand there); lay the k
    nodes along them a ``spacing`` apart (:func:`_regrow`). The k that leaves the fewest points
    unexplained, the fewer nodes on a tie, is kept when it explains at least ``gain`` more points
    than before (default half a node's worth, M / 2N: a mend must take up rope, not a few stray
    points). The order along the rope and the spacing are kept; the nodes inside are not moved.
    Clouds of more than ``MEND_POINTS`` points are voxel-downsampled first (the count returned
    is then of voxels)."""
    X = np.asarray(nodes, dtype=np.float64)
    Y = _finite_cloud(cloud)
    N = len(X)
    most = max(1, N // 5) if most is None else int(most)
    spacing = positive("spacing", spacing)
    far = positive("far", far)
    if N < 4 or len(Y) == 0:
        return X.copy(), 0
    size = 0.25 * spacing
    while len(Y) > MEND_POINTS:
        Y = _voxel_centroids(Y, size)
        size *= 1.5
    gain = 0.5 * len(Y) / N if gain is None else float(gain)
    # distance to the chain without its last k nodes (to_head[:, N - 2 - k]) and without its
    # first k (to_tail[:, k])
    to_head, to_tail = _without_ends(_segment_distances(Y, X))
    whole = to_head[:, -1]
    best = X.copy()
    for end in ("tail", "head"):
        base = int(np.count_nonzero(whole > far))
        pick, pick_u = None, base - gain + 1e-9
        for k in range(1, min(most, N - 3) + 1):
            if end == "tail":
                kept_d, anchor, inner = to_head[:, N - 2 - k], best[N - 1 - k], best[: N - k]
            else:
                kept_d, anchor, inner = to_tail[:, k], best[k], best[k:]
            loose = kept_d > far
            grown = _regrow(anchor, Y[loose], spacing, k, spacing, 2.0 * spacing)
            if grown is None:
                continue
            Z = np.vstack([inner, grown]) if end == "tail" else np.vstack([grown[::-1], inner])
            to_grown = polyline_distance(Y, np.vstack([anchor[None], grown]))
            u = int(np.count_nonzero(np.minimum(kept_d, to_grown) > far))
            if u < pick_u:
                pick, pick_u = Z, u
        if pick is not None:
            best = pick
            to_head, to_tail = _without_ends(_segment_distances(Y, best))
            whole = to_head[:, -1]
    return best, int(np.count_nonzero(whole > far))
