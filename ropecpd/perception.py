"""From a depth camera to a rope cloud: back-projection, frames, colour segmentation, downsampling.

Pure numpy and scipy. Conventions:

- Camera frame: optical (OpenCV) convention, x right, y down, z forward along the optical axis,
  metres. A pixel (u, v) is column u, row v; its ray goes through (u - cx) / fx, (v - cy) / fy, 1.
- Depth images are metric: the distance along the optical axis (z), not along the ray.
- Extrinsics are 4x4 homogeneous matrices mapping camera-frame points to the world frame.
- Colours are uint8 RGB, shape (..., 3). Hue is in degrees [0, 360); saturation and value in [0, 1].

A typical pipeline, as the paper used with a red rope::

    points, colours = depth_to_points(depth, fx, fy, cx, cy, rgb=rgb)
    keep = hsv_mask(colours, hue=(340.0, 20.0), saturation=(0.5, 1.0), value=(0.2, 1.0))
    world = transform_points(points[keep], camera_to_world)
    cloud = voxel_downsample_to_count(world, 200)
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt
from scipy.spatial import cKDTree

__all__ = [
    "depth_buffer_to_metric",
    "depth_to_points",
    "transform_points",
    "rgb_to_hsv",
    "hsv_mask",
    "voxel_downsample",
    "voxel_downsample_to_count",
    "statistical_outlier_mask",
    "radius_outlier_mask",
    "cross_section_spread",
    "seen_radius",
    "view_scores",
    "seen_camera",
]

FloatArray = npt.NDArray[np.float64]
BoolArray = npt.NDArray[np.bool_]


def _as_points(points: npt.ArrayLike, name: str = "points", allow_empty: bool = False) -> FloatArray:
    """Check an (M, 3) finite array and return it as float64."""
    arr = np.asarray(points, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ValueError(f"{name} must have shape (M, 3), got {arr.shape}")
    if arr.shape[0] == 0 and not allow_empty:
        raise ValueError(f"{name} is empty")
    if not np.all(np.isfinite(arr)):
        raise ValueError(f"{name} contains NaN or inf")
    return arr


def _check_positive(value: float, name: str) -> float:
    v = float(value)
    if not np.isfinite(v) or v <= 0.0:
        raise ValueError(f"{name} must be a positive finite number, got {value!r}")
    return v


def depth_buffer_to_metric(buffer: npt.ArrayLike, near: float, far: float) -> FloatArray:
    """Convert an OpenGL-style non-linear depth buffer to metric depth.

    Args:
        buffer: (H, W) depth buffer values in [0, 1], as OpenGL (and pybullet) return them.
        near: near clipping plane, metres (> 0).
        far: far clipping plane, metres (> near).

    Returns:
        (H, W) float64 depth along the optical axis, metres; pixels at the far plane (buffer 1)
        come out as ``far``.
    """
    buf = np.asarray(buffer, dtype=np.float64)
    if buf.ndim != 2 or buf.size == 0:
        raise ValueError(f"buffer must be a non-empty (H, W) array, got {buf.shape}")
    if not np.all(np.isfinite(buf)):
        raise ValueError("buffer contains NaN or inf")
    near = _check_positive(near, "near")
    far = _check_positive(far, "far")
    if far <= near:
        raise ValueError(f"far ({far}) must exceed near ({near})")
    return far * near / (far - (far - near) * buf)


def depth_to_points(
    depth: npt.ArrayLike,
    fx: float,
    fy: float,
    cx: float,
    cy: float,
    *,
    rgb: npt.ArrayLike | None = None,
    min_depth: float = 1e-6,
    max_depth: float = np.inf,
) -> tuple[FloatArray, npt.NDArray[np.uint8] | None]:
    """Back-project a metric depth image through a pinhole model.

    Args:
        depth: (H, W) depth along the optical axis, metres. Pixels that are NaN, inf, or outside
            ``(min_depth, max_depth)`` are dropped (no return).
        fx, fy: focal lengths, pixels.
        cx, cy: principal point, pixels (column, row).
        rgb: optional (H, W, 3) uint8 colour image registered to the depth image.
        min_depth, max_depth: valid depth range, metres (exclusive).

    Returns:
        points: (M, 3) float64 camera-frame points (x right, y down, z forward), metres, in
            row-major pixel order.
        colours: (M, 3) uint8 colours of those pixels, or None when ``rgb`` is None.
    """
    d = np.asarray(depth, dtype=np.float64)
    if d.ndim != 2 or d.size == 0:
        raise ValueError(f"depth must be a non-empty (H, W) array, got {d.shape}")
    fx = _check_positive(fx, "fx")
    fy = _check_positive(fy, "fy")
    if not (np.isfinite(cx) and np.isfinite(cy)):
        raise ValueError("cx and cy must be finite")
    h, w = d.shape
    valid = np.isfinite(d) & (d > min_depth) & (d < max_depth)
    rows, cols = np.nonzero(valid)
    z = d[rows, cols]
    x = (cols - cx) * z / fx
    y = (rows - cy) * z / fy
    points = np.column_stack([x, y, z])
    colours = None
    if rgb is not None:
        c = np.asarray(rgb)
        if c.shape[:2] != (h, w) or c.ndim != 3 or c.shape[2] < 3:
            raise ValueError(f"rgb must have shape ({h}, {w}, 3), got {c.shape}")
        colours = np.ascontiguousarray(c[rows, cols, :3]).astype(np.uint8, copy=False)
    return points, colours


def transform_points(points: npt.ArrayLike, transform: npt.ArrayLike) -> FloatArray:
    """Apply a 4x4 homogeneous transform (for example camera-to-world extrinsics).

    Args:
        points: (M, 3) points, metres, in the source frame. M may be 0.
        transform: (4, 4) matrix whose last row is (0, 0, 0, 1).

    Returns:
        (M, 3) float64 points in the target frame, metres.
    """
    p = _as_points(points, allow_empty=True)
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4):
        raise ValueError(f"transform must have shape (4, 4), got {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("transform contains NaN or inf")
    if not np.allclose(t[3], [0.0, 0.0, 0.0, 1.0]):
        raise ValueError("transform's last row must be (0, 0, 0, 1)")
    return p @ t[:3, :3].T + t[:3, 3]


def rgb_to_hsv(rgb: npt.ArrayLike) -> FloatArray:
    """Convert RGB colours to HSV, vectorised over any leading shape.

    Args:
        rgb: (..., 3) colours; uint8 in [0, 255], or floats in [0, 1].

    Returns:
        (..., 3) float64: hue in degrees [0, 360), saturation and value in [0, 1]. Grey pixels
        (max == min) get hue 0 and saturation 0.
    """
    c = np.asarray(rgb)
    if c.ndim < 1 or c.shape[-1] != 3:
        raise ValueError(f"rgb must have shape (..., 3), got {c.shape}")
    if np.issubdtype(c.dtype, np.integer):
        c = c.astype(np.float64) / 255.0
    else:
        c = c.astype(np.float64)
        if not np.all(np.isfinite(c)):
            raise ValueError("rgb contains NaN or inf")
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    cmax = c.max(axis=-1)
    cmin = c.min(axis=-1)
    delta = cmax - cmin
    safe = np.where(delta > 0, delta, 1.0)
    hue = np.where(
        cmax == r,
        ((g - b) / safe) % 6.0,
        np.where(cmax == g, (b - r) / safe + 2.0, (r - g) / safe + 4.0),
    )
    hue = np.where(delta > 0, hue * 60.0, 0.0) % 360.0
    sat = np.where(cmax > 0, delta / np.where(cmax > 0, cmax, 1.0), 0.0)
    return np.stack([hue, sat, cmax], axis=-1)


def hsv_mask(
    rgb: npt.ArrayLike,
    hue: tuple[float, float],
    saturation: tuple[float, float] = (0.0, 1.0),
    value: tuple[float, float] = (0.0, 1.0),
) -> BoolArray:
    """Select colours inside an HSV box.

    Saturation and value are tested first on the whole image; the hue only on the pixels that
    pass, so a small object in a large image costs little.

    Args:
        rgb: (..., 3) colours (uint8, or floats in [0, 1]).
        hue: (low, high) in degrees within [0, 360]. When low > high the range wraps through 0,
            so (340, 20) selects reds on both sides of 0 degrees.
        saturation: (low, high), inclusive, in [0, 1].
        value: (low, high), inclusive, in [0, 1].

    Returns:
        (...,) boolean mask, True where the colour is inside the box.
    """
    c = np.asarray(rgb)
    if c.ndim < 1 or c.shape[-1] != 3:
        raise ValueError(f"rgb must have shape (..., 3), got {c.shape}")
    h_lo, h_hi = float(hue[0]), float(hue[1])
    if not (0.0 <= h_lo <= 360.0 and 0.0 <= h_hi <= 360.0):
        raise ValueError(f"hue bounds must lie in [0, 360] degrees, got {hue}")
    if np.issubdtype(c.dtype, np.integer):
        scale = 255.0
        c = c.astype(np.int16, copy=False)
    else:
        scale = 1.0
        c = c.astype(np.float64, copy=False)
        if not np.all(np.isfinite(c)):
            raise ValueError("rgb contains NaN or inf")
    r, g, b = c[..., 0], c[..., 1], c[..., 2]
    cmax = np.maximum(np.maximum(r, g), b)
    delta = cmax - np.minimum(np.minimum(r, g), b)
    keep = (cmax >= value[0] * scale) & (cmax <= value[1] * scale)
    keep &= (delta >= saturation[0] * cmax) & (delta <= saturation[1] * cmax)
    idx = np.nonzero(keep)
    if idx[0].size:
        h = rgb_to_hsv(c[idx] / scale)[..., 0]
        in_hue = (h >= h_lo) & (h <= h_hi) if h_lo <= h_hi else (h >= h_lo) | (h <= h_hi)
        keep[idx] = in_hue
    return keep


def _voxel_keys(p: FloatArray, size: float) -> npt.NDArray[np.int64]:
    """One int64 key per point naming its voxel (grid anchored at the origin)."""
    cells = np.floor(p / size)
    lo = cells.min(axis=0)
    dims = cells.max(axis=0) - lo + 1.0
    if float(np.prod(dims)) >= 2.0**62:
        raise ValueError(f"voxel_size {size} is too small for a cloud this large")
    k = (cells - lo).astype(np.int64)
    d1, d2 = int(dims[1]), int(dims[2])
    return (k[:, 0] * d1 + k[:, 1]) * d2 + k[:, 2]


def voxel_downsample(
    points: npt.ArrayLike,
    voxel_size: float,
    *,
    colours: npt.ArrayLike | None = None,
) -> tuple[FloatArray, npt.NDArray[np.uint8] | None]:
    """Replace the points in each occupied voxel by their centroid.

    Voxels are axis-aligned cubes of edge ``voxel_size`` on a grid anchored at the origin, so the
    result does not depend on the order of the input points.

    Args:
        points: (M, 3) points, metres, M >= 1.
        voxel_size: voxel edge, metres (> 0).
        colours: optional (M, 3) uint8 colours, averaged per voxel.

    Returns:
        centroids: (K, 3) float64, one per occupied voxel, sorted by voxel index, metres.
        colours: (K, 3) uint8 mean colours, or None.
    """
    p = _as_points(points)
    size = _check_positive(voxel_size, "voxel_size")
    _, inverse, counts = np.unique(_voxel_keys(p, size), return_inverse=True, return_counts=True)
    k = counts.shape[0]
    centroids = np.column_stack([np.bincount(inverse, weights=p[:, j], minlength=k) for j in range(3)])
    centroids /= counts[:, None]
    out_colours = None
    if colours is not None:
        c = np.asarray(colours)
        if c.shape != p.shape:
            raise ValueError(f"colours must have shape {p.shape}, got {c.shape}")
        csum = np.column_stack([np.bincount(inverse, weights=c[:, j], minlength=k) for j in range(3)])
        out_colours = np.clip(np.rint(csum / counts[:, None]), 0, 255).astype(np.uint8)
    return centroids, out_colours


def _count_voxels(p: FloatArray, size: float) -> int:
    return int(np.unique(_voxel_keys(p, size)).shape[0])


def voxel_downsample_to_count(
    points: npt.ArrayLike,
    target: int = 200,
    *,
    colours: npt.ArrayLike | None = None,
    max_iter: int = 40,
    rel_tol: float = 0.05,
) -> tuple[FloatArray, npt.NDArray[np.uint8] | None, float]:
    """Voxel-downsample to about ``target`` points, choosing the voxel size by bisection.

    The number of occupied voxels falls (not strictly) as the voxel size grows. The size is
    first bracketed by doubling or halving from a guess, then bisected on its logarithm. It
    stops when the count is within ``rel_tol`` of the target, or after ``max_iter`` counts in
    all, and returns the result whose count is nearest the target (ties: the count not above).

    Args:
        points: (M, 3) points, metres, M >= 1.
        target: desired number of points (>= 1). If M <= target the points are returned as they
            are (voxel size 0).
        colours: optional (M, 3) uint8 colours, averaged per voxel.
        max_iter: maximum voxel counts evaluated.
        rel_tol: accepted relative deviation from the target.

    Returns:
        centroids: (K, 3) float64, metres.
        colours: (K, 3) uint8 or None.
        voxel_size: the voxel edge used, metres (0.0 when no downsampling was needed).
    """
    p = _as_points(points)
    if int(target) < 1:
        raise ValueError(f"target must be >= 1, got {target}")
    target = int(target)
    if p.shape[0] <= target:
        c = None if colours is None else np.asarray(colours).astype(np.uint8)
        if c is not None and c.shape != p.shape:
            raise ValueError(f"colours must have shape {p.shape}, got {c.shape}")
        return p.copy(), c, 0.0
    extent = float(np.max(p.max(axis=0) - p.min(axis=0)))
    if extent == 0.0:
        centroids, out_colours = voxel_downsample(p, 1.0, colours=colours)
        return centroids, out_colours, 1.0
    best_size, best_err = extent * 2.0, np.inf
    evaluations = 0

    def count(size: float) -> int:
        nonlocal best_size, best_err, evaluations
        evaluations += 1
        n = _count_voxels(p, size)
        err = abs(n - target) + (0.5 if n > target else 0.0)
        if err < best_err:
            best_size, best_err = size, err
        return n

    def close_enough() -> bool:
        return best_err - 0.5 <= rel_tol * target

    # bracket: lo gives more than the target, hi at most the target
    size = extent / target
    n = count(size)
    lo = hi = np.log(size)
    if n > target:
        while n > target and evaluations < max_iter and not close_enough():
            hi += np.log(2.0)
            n = count(float(np.exp(hi)))
        lo = hi - np.log(2.0)
    else:
        while n <= target and evaluations < max_iter and not close_enough() and lo > np.log(extent * 1e-6):
            lo -= np.log(2.0)
            n = count(float(np.exp(lo)))
        hi = lo + np.log(2.0)
    while evaluations < max_iter and not close_enough():
        mid = 0.5 * (lo + hi)
        n = count(float(np.exp(mid)))
        if n > target:
            lo = mid
        else:
            hi = mid
    centroids, out_colours = voxel_downsample(p, best_size, colours=colours)
    return centroids, out_colours, best_size


def statistical_outlier_mask(points: npt.ArrayLike, k: int = 16, std_ratio: float = 2.0) -> BoolArray:
    """Flag points whose mean distance to their k nearest neighbours is unusually large.

    A point is kept when its mean distance to its ``k`` nearest neighbours (itself excluded) is
    at most ``mean + std_ratio * std`` of that statistic over the whole cloud.

    Args:
        points: (M, 3) points, metres, M >= 2.
        k: number of neighbours (>= 1); clipped to M - 1.
        std_ratio: threshold in standard deviations (>= 0).

    Returns:
        (M,) boolean mask, True for inliers.
    """
    p = _as_points(points)
    if p.shape[0] < 2:
        raise ValueError("statistical outlier removal needs at least 2 points")
    if int(k) < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    if not np.isfinite(std_ratio) or std_ratio < 0:
        raise ValueError(f"std_ratio must be >= 0, got {std_ratio}")
    kk = min(int(k), p.shape[0] - 1)
    dist, _ = cKDTree(p).query(p, k=kk + 1)
    mean_d = dist[:, 1:].mean(axis=1)
    return mean_d <= mean_d.mean() + std_ratio * mean_d.std()


def radius_outlier_mask(points: npt.ArrayLike, radius: float, min_neighbors: int = 4) -> BoolArray:
    """Flag points with too few neighbours within a radius.

    Args:
        points: (M, 3) points, metres, M >= 1.
        radius: neighbourhood radius, metres (> 0).
        min_neighbors: neighbours (the point itself excluded) needed to be kept (>= 0).

    Returns:
        (M,) boolean mask, True for inliers.
    """
    p = _as_points(points)
    r = _check_positive(radius, "radius")
    if int(min_neighbors) < 0:
        raise ValueError(f"min_neighbors must be >= 0, got {min_neighbors}")
    counts = cKDTree(p).query_ball_point(p, r, return_length=True)
    return np.asarray(counts) - 1 >= int(min_neighbors)


def _across(
    X: FloatArray, Y: FloatArray
) -> tuple[FloatArray, FloatArray, npt.NDArray[np.int64], npt.NDArray[np.bool_]]:
    """Each point of Y (M, 3) against the chain X (N, 3): its offset (M, 3) from the nearest point
    of the polyline, that segment's unit tangent (M, 3), the nearer of its two nodes (M,), and
    whether it lies across the chain (M,): its nearest point is not an end node (a point past
    an end of the chain is beside no part of it)."""
    A, B = X[:-1], X[1:]
    AB = B - A
    L2 = np.maximum(np.einsum("nd,nd->n", AB, AB), 1e-24)
    # the nearest segment of each point is among those of its few nearest nodes
    _, near = cKDTree(X).query(Y, k=min(3, len(X)))
    near = near.reshape(len(Y), -1)
    best = np.full(len(Y), np.inf)
    off = np.zeros_like(Y)
    seg_of = np.zeros(len(Y), dtype=np.int64)
    t_of = np.zeros(len(Y))
    for seg in np.concatenate([np.clip(near - 1, 0, len(A) - 1), np.clip(near, 0, len(A) - 1)], axis=1).T:
        t = np.clip(np.einsum("md,md->m", Y - A[seg], AB[seg]) / L2[seg], 0.0, 1.0)
        d = Y - (A[seg] + t[:, None] * AB[seg])
        d2 = np.einsum("md,md->m", d, d)
        better = d2 < best
        best[better], off[better] = d2[better], d[better]
        seg_of[better], t_of[better] = seg[better], t[better]
    T = AB[seg_of] / np.sqrt(L2[seg_of])[:, None]
    across = ~(((seg_of == 0) & (t_of <= 0.0)) | ((seg_of == len(A) - 1) & (t_of >= 1.0)))
    return off, T, seg_of + (t_of > 0.5), across


def _nearest_share(off: FloatArray, keep: float) -> npt.NDArray[np.bool_]:
    """The ``keep`` share of the offsets (M, 3) that are shortest (the rest taken for outliers)."""
    if not 0.0 < keep <= 1.0:
        raise ValueError(f"keep must lie in (0, 1], got {keep!r}")
    d2 = np.einsum("md,md->m", off, off)
    n = max(1, int(np.ceil(keep * len(d2))))
    return d2 <= np.partition(d2, n - 1)[n - 1]


def _beside(
    nodes: npt.ArrayLike, points: npt.ArrayLike, keep: float, need: int, why: str
) -> tuple[FloatArray, FloatArray, FloatArray, FloatArray, npt.NDArray[np.int64]]:
    """The chain X (N, 3) of ``nodes`` and, of the ``points`` beside it (not past its ends), the
    ``keep`` share nearest to it: (X, those points, their offsets from the chain, its unit
    tangents there, their nearest nodes). ValueError(``why``) with fewer than ``need`` beside it."""
    X = _as_points(nodes, "nodes")
    if len(X) < 2:
        raise ValueError(f"nodes must hold at least 2 points, got {len(X)}")
    Y = _as_points(points)
    off, T, node, across = _across(X, Y)
    if int(across.sum()) < need:
        raise ValueError(why)
    off, T, node, Y = off[across], T[across], node[across], Y[across]
    near = _nearest_share(off, keep)
    return X, Y[near], off[near], T[near], node[near]


def cross_section_spread(nodes: npt.ArrayLike, points: npt.ArrayLike, keep: float = 0.9) -> float:
    """How far a rope cloud spreads across the rope: the mean squared distance, m^2, of the points
    from the chain ``nodes`` (N, 3) (the polyline through them), per dimension (divided by 3), over
    the points beside it (not past its ends) and of those the ``keep`` share nearest to it (the
    rest taken for outliers, as a tracker with outlier weight mu = 1 - keep would).

    This is what no placement of the nodes can take away: the rope's thickness as the camera saw
    it (the seen side of the tube) and the sensor's noise. A registration's sigma^2 has no reason
    to fall below it, so a tracker that is not told the rope's radius takes it as its floor.
    """
    _, _, off, _, _ = _beside(nodes, points, keep, 1, "no point lies across the chain")
    return float(np.einsum("md,md->m", off, off).mean() / 3.0)


def seen_radius(
    nodes: npt.ArrayLike, points: npt.ArrayLike, camera: npt.ArrayLike, keep: float = 0.9
) -> float:
    """The rope's radius, m, from a cloud of the side of it a camera at ``camera`` (3,) saw, and
    the chain ``nodes`` (N, 3) fitted to it.

    Across the rope and across the line of sight, a depth camera samples the tube evenly in its
    projected width (one pixel after another), so the points' offsets that way spread evenly over
    (-r, r): their variance is r^2 / 3 whatever the depth noise, which lies along the line of
    sight. Offsets are taken about each node's own points (the fitted chain sits on the seen
    surface's centroid, not on the axis), over the ``keep`` share nearest to the chain.
    """
    eye = np.asarray(camera, dtype=np.float64)
    if eye.shape != (3,) or not np.isfinite(eye).all():
        raise ValueError(f"camera must be a finite (3,) position, got {camera!r}")
    too_few = "too few points across the rope to measure its radius"
    X, Y, off, T, node = _beside(nodes, points, keep, 2, too_few)
    view = eye - Y
    side = np.cross(T, view)
    norm = np.sqrt(np.einsum("md,md->m", side, side))
    ok = norm > 1e-9
    s = np.einsum("md,md->m", off[ok], side[ok]) / norm[ok]
    node = node[ok]
    if len(s) < 2:
        raise ValueError(too_few)
    count = np.bincount(node, minlength=len(X))
    mean = np.bincount(node, s, minlength=len(X)) / np.maximum(count, 1)
    s = s - mean[node]
    return float(np.sqrt(3.0 * np.mean(s * s)))


def _sphere_directions(n: int) -> FloatArray:
    """(n, 3) unit vectors spread evenly over the sphere (a Fibonacci lattice)."""
    i = np.arange(n) + 0.5
    polar = np.arccos(1.0 - 2.0 * i / n)
    azimuth = np.pi * (1.0 + np.sqrt(5.0)) * i
    s = np.sin(polar)
    return np.stack([np.cos(azimuth) * s, np.sin(azimuth) * s, np.cos(polar)], axis=1)


VIEW_DIRECTIONS = 2000
"""Directions :func:`seen_camera` tries (about 4.5 degrees apart)."""

VIEW_POINTS = 800
"""Points of a cloud :func:`view_scores` looks at, at most (every k-th beyond that)."""

VIEW_CONFIDENT = -0.1
""":func:`seen_camera` names a camera only where the best correlation is at most this (a
camera's side gives -0.2 to -0.6 on one frame of a depth camera's cloud; no side at all, 0)."""


def view_scores(
    nodes: npt.ArrayLike,
    points: npt.ArrayLike,
    directions: npt.ArrayLike | None = None,
    eyes: npt.ArrayLike | None = None,
    keep: float = 0.9,
) -> FloatArray:
    """(K,) how well each of K candidate cameras explains how a rope cloud lies on the tube: the
    correlation, over the points beside the chain ``nodes`` (N, 3) (the ``keep`` share nearest
    it), each taken about its own node's points, between a point's offset along the line of
    sight (across the rope) and its squared offset across both the rope and the line of sight.
    Candidates are ``directions`` (K, 3) towards a distant camera, or camera centres ``eyes``
    (K, 3).

    A camera sees the tube's near half: in the middle of its projected width the surface lies
    nearest the camera, at its sides up to a radius farther off, so the two offsets correlate
    negatively (about -0.97 with no noise) for the camera's side, positively for the side
    opposite, and not at all at right angles to it. Depth noise (along the line of sight) and
    voxels weaken the correlation but do not turn it. A camera looking along the rope's tangent
    says nothing there (weighted by how far it is not). Lower is better.
    """
    if (directions is None) == (eyes is None):
        raise ValueError("give either directions or eyes")
    return _view_scores(_view_geometry(nodes, points, keep), directions, eyes)


def _view_geometry(nodes: npt.ArrayLike, points: npt.ArrayLike, keep: float) -> tuple:
    """What :func:`view_scores` reads off one frame whatever the camera: (nodes (N, 3), points
    (M, 3) beside them, at most ``VIEW_POINTS``, their offsets from the chain, its tangents
    there, their nodes, offsets along the rope, squared offsets across it, the (N, M) one-hot
    of the points' nodes). ValueError where too few points lie across the rope."""
    X, Y, off, T, node = _beside(nodes, points, keep, 8, "too few points across the rope to see its side")
    if len(Y) > VIEW_POINTS:
        pick = np.linspace(0, len(Y) - 1, VIEW_POINTS).round().astype(np.int64)
        Y, off, T, node = Y[pick], off[pick], T[pick], node[pick]
    along = np.einsum("md,md->m", off, T)
    across2 = np.einsum("md,md->m", off, off) - along**2
    onehot = np.zeros((len(X), len(Y)))
    onehot[node, np.arange(len(Y))] = 1.0
    return X, Y, off, T, node, along, across2, onehot


def _view_scores(geometry: tuple, directions: npt.ArrayLike | None, eyes: npt.ArrayLike | None) -> FloatArray:
    """:func:`view_scores` of one frame's :func:`_view_geometry` for the candidate cameras."""
    _, Y, off, T, node, along, across2, onehot = geometry
    if directions is not None:
        D = _as_points(directions, "directions")
        D = D / np.maximum(np.linalg.norm(D, axis=1, keepdims=True), 1e-12)
        td = T @ D.T  # (M, K)
        od = off @ D.T
    else:
        E = _as_points(eyes, "eyes")
        V = E[None, :, :] - Y[:, None, :]  # (M, K, 3)
        V /= np.maximum(np.linalg.norm(V, axis=2, keepdims=True), 1e-12)
        td = np.einsum("md,mkd->mk", T, V)
        od = np.einsum("md,mkd->mk", off, V)
    w = np.sqrt(np.maximum(1.0 - td**2, 0.0))
    h = (od - td * along[:, None]) / np.maximum(w, 1e-6)
    x2 = np.maximum(across2[:, None] - h**2, 0.0)
    count = np.maximum(onehot @ w, 1e-12)

    def about_node(a: FloatArray) -> FloatArray:
        return a - ((onehot @ (w * a)) / count)[node]

    hc, xc = about_node(h), about_node(x2)
    num = (w * hc * xc).sum(axis=0)
    den = np.sqrt((w * hc * hc).sum(axis=0) * (w * xc * xc).sum(axis=0))
    return np.where(den > 0, num / np.maximum(den, 1e-300), 0.0)


VIEW_BENT = 0.1
"""The ropes' tangents spread this much (1 - the largest eigenvalue of their mean outer product:
0 for a straight rope, 0.5 for a half circle; 0.1 is about 18 degrees either way) or more before
:func:`seen_camera` says where along the rope the camera looks from."""


def seen_camera(
    frames: list[tuple[npt.ArrayLike, npt.ArrayLike]], keep: float = 0.9
) -> tuple[FloatArray, float, bool] | None:
    """Where the camera that saw a rope is, from how its clouds lie on the tube: ``frames`` are
    (nodes (N, 3), points (M, 3)) pairs, a chain fitted to each cloud (no bias removed). Returns
    (camera centre (3,), score, bent) or None when the clouds do not say (the best mean
    correlation of :func:`view_scores` above ``VIEW_CONFIDENT``, or no frame with points across
    the rope). ``bent``: the ropes bend enough (``VIEW_BENT``) for the clouds to say where along
    the rope the camera looks from; a straight rope's cloud says only the side it is seen from
    across the rope, and the camera is then put square to the rope on that side, 20 m away.

    The side comes first: the direction, of ``VIEW_DIRECTIONS`` over the sphere, whose distant
    camera explains the clouds best (the mean of :func:`view_scores` over the frames). Then the
    distance: centres within 15 degrees of that direction, 0.25 to 20 m from the ropes' centre,
    scored the same way (a near camera sees the rope's parts from different directions). What
    the clouds cannot tell (how far a camera looking square onto a straight rope is, or where
    along the rope's tangent it looks from) changes neither the seen side of the tube nor the
    radius read off it (:func:`seen_radius`), which is what a tracker needs the camera for.
    """
    coarse = _sphere_directions(VIEW_DIRECTIONS // 4)
    used = []  # each frame's _view_geometry, read once for all the candidates
    for nodes, points in frames:
        try:
            used.append(_view_geometry(nodes, points, keep))
        except ValueError:
            continue
    if not used:
        return None
    total = sum(_view_scores(g, coarse, None) for g in used)
    # then the finer directions about the coarse best
    D = _sphere_directions(VIEW_DIRECTIONS)
    D = D[D @ coarse[int(np.argmin(total))] >= np.cos(np.radians(12.0))]
    mean = sum(_view_scores(g, D, None) for g in used) / len(used)
    k = int(np.argmin(mean))
    if mean[k] > VIEW_CONFIDENT:
        return None
    d = D[k]
    centre = np.mean([g[0].mean(axis=0) for g in used], axis=0)
    tangents = np.concatenate([np.diff(g[0], axis=0) for g in used])
    tangents /= np.maximum(np.linalg.norm(tangents, axis=1, keepdims=True), 1e-12)
    spread, axes = np.linalg.eigh(tangents.T @ tangents / len(tangents))
    if 1.0 - spread[-1] < VIEW_BENT:  # along the rope the clouds say nothing: square to it
        square = d - (d @ axes[:, -1]) * axes[:, -1]
        return centre + 20.0 * square / max(float(np.linalg.norm(square)), 1e-12), float(mean[k]), False
    near = D[D @ d >= np.cos(np.radians(15.0))]
    eyes = (centre + np.geomspace(0.25, 20.0, 12)[:, None, None] * near[None]).reshape(-1, 3)
    score = np.zeros(len(eyes))
    for g in used:
        score += _view_scores(g, None, eyes)
    score /= len(used)
    best = int(np.argmin(score))
    if score[best] > mean[k]:
        return centre + 20.0 * d, float(mean[k]), True
    return eyes[best], float(score[best]), True
