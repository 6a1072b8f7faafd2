"""Ropes that cross themselves: the six shapes of the paper's Fig. 8, reached from a nearly straight rope.

A rope of length L lying on a table (z = 0 at the table top) is a planar heading function theta(s)
plus a height z(s). A target shape is a heading function theta_T (its curvature profile); the
motion interpolates theta(s, a) = (1 - a) theta_0(s) + a theta_T(s) from a nearly straight
theta_0 (a = 0) to the shape (a = 1), each frame rigidly aligned in the plane to the one before
(least node motion), in steps of a chosen so that no node moves more than ``speed`` a frame.

Strands pass over one another, never through: each point of the rope has a priority p(s), and
where two strands come within 4 r of each other in plan view the one of higher priority is lifted
above the other by up to 2 r + 1 mm (fully where they are 2 r apart or closer), the lift draped
along the rope over 4 cm. p(s) is built from the target's crossings (which strand is on top there:
alternating along the rope for the half knot and the knot, drawn for the circle) plus a drawn
tilt along the rope for crossings met on the way. A draw is refused, and another drawn, when a
crossing of the motion changes which strand is on top, when the final shape does not have the
shape's number of crossings, or when strands come closer than 2 r - 0.5 mm in 3D.

Shapes (Fig. 8 of the paper names them; the text does not draw them, so the reading is ours):
V one bend; N two opposite bends; M three; circle a loop closed by its tails (one crossing); half
knot a loop whose end is turned back across the standing part (two crossings, over then under: the
end passed through the loop once); knot the end turned on through the loop (three alternating
crossings: an overhand knot).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.ndimage
from scipy.spatial import cKDTree

SHAPES = ("V", "N", "M", "circle", "half knot", "knot")
CROSSINGS = {"V": 0, "N": 0, "M": 0, "circle": 1, "half knot": 2, "knot": 3}
FINE = 501  # samples along the rope


@dataclass(frozen=True)
class Sequence:
    """A drawn motion. centre: (T, FINE, 3) centreline per frame, metres (table top z = 0).
    s: (FINE,) arclength. radius: rope radius. shape: the target's name. crossings: per frame a
    list of (s_upper, s_lower) arclengths of the plan-view crossings."""

    centre: np.ndarray
    s: np.ndarray
    radius: float
    shape: str
    crossings: list[list[tuple[float, float]]]

    def nodes(self, n: int, inset: float = 0.0) -> np.ndarray:
        """(T, n, 3) nodes at equal arclength; the end nodes ``inset`` spacings inside the ends."""
        L = self.s[-1]
        q = (np.arange(n) + inset) * L / (n - 1 + 2 * inset)
        return np.stack(
            [np.stack([np.interp(q, self.s, c[:, d]) for d in range(3)], axis=1) for c in self.centre]
        )


def _curve(theta: np.ndarray, s: np.ndarray) -> np.ndarray:
    """(FINE, 2) plan positions of the heading function theta over arclengths s, centred."""
    ds = np.diff(s)
    mid = 0.5 * (theta[1:] + theta[:-1])
    xy = np.concatenate(
        [[[0.0, 0.0]], np.cumsum(np.stack([np.cos(mid), np.sin(mid)], axis=1) * ds[:, None], axis=0)]
    )
    return xy - xy.mean(axis=0)


def _bump(s: np.ndarray, c: float, w: float) -> np.ndarray:
    """Integral of a unit-area Gaussian of centre c and width w over s (a smooth step 0 -> 1)."""
    from scipy.special import ndtr

    return ndtr((s - c) / w)


def _plateau(s: np.ndarray, a: float, b: float, w: float) -> np.ndarray:
    """Heading rising linearly by 1 from s = a to s = b, corners rounded over w."""
    ramp = np.clip((s - a) / (b - a), 0.0, 1.0)
    k = np.exp(-0.5 * (np.arange(-4 * w, 4 * w + 1e-9, s[1] - s[0]) / w) ** 2)
    k /= k.sum()
    pad = len(k) // 2
    return np.convolve(np.pad(ramp, pad, mode="edge"), k, mode="valid")


def target_heading(shape: str, s: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """One draw of the shape's heading function over arclengths s (rope length s[-1])."""
    L = s[-1]
    sign = rng.choice([-1.0, 1.0])
    if shape == "V":
        return (
            sign
            * math.radians(rng.uniform(110, 150))
            * _bump(s, rng.uniform(0.4, 0.6) * L, rng.uniform(0.02, 0.06))
        )
    if shape == "N":
        t1 = math.radians(rng.uniform(120, 150))
        t2 = t1 * rng.uniform(0.9, 1.1)
        w = rng.uniform(0.02, 0.05)
        return sign * (
            t1 * _bump(s, rng.uniform(0.3, 0.38) * L, w) - t2 * _bump(s, rng.uniform(0.62, 0.7) * L, w)
        )
    if shape == "M":
        t1, t2, t3 = (math.radians(rng.uniform(lo, hi)) for lo, hi in ((135, 160), (100, 140), (135, 160)))
        w = rng.uniform(0.015, 0.04)
        cs = np.array([0.25, 0.5, 0.75]) + rng.uniform(-0.03, 0.03, 3)
        return sign * (
            -t1 * _bump(s, cs[0] * L, w) + t2 * _bump(s, cs[1] * L, w) - t3 * _bump(s, cs[2] * L, w)
        )
    if shape == "circle":
        turn = math.radians(rng.uniform(290, 340))
        length = rng.uniform(0.35, 0.5) * L
        c = rng.uniform(0.45, 0.55) * L
        return sign * turn * _plateau(s, c - 0.5 * length, c + 0.5 * length, 0.02)
    if shape in ("half knot", "knot"):
        # a loop, then the end turned back across it: over the standing part (half knot), or
        # on through the loop (knot)
        turn = math.radians(rng.uniform(290, 340))
        length = rng.uniform(0.3, 0.4) * L
        c = rng.uniform(0.35, 0.45) * L
        loop = turn * _plateau(s, c - 0.5 * length, c + 0.5 * length, 0.02)
        lo, hi = ((200, 260), (0.82, 0.9)) if shape == "half knot" else ((150, 210), (0.68, 0.78))
        back = math.radians(rng.uniform(*lo)) * _bump(s, rng.uniform(*hi) * L, rng.uniform(0.02, 0.04))
        return sign * (loop + rng.choice([-1.0, 1.0]) * back)
    raise ValueError(f"unknown shape {shape!r}; expected one of {SHAPES}")


def plan_crossings(xy: np.ndarray, s: np.ndarray) -> list[tuple[int, int, float, float]]:
    """Plan-view crossings of the polyline xy (K, 2): (segment i, segment j > i + 1, fraction
    along i, fraction along j), found by segment intersection."""
    A, B = xy[:-1], xy[1:]
    lo, hi = np.minimum(A, B), np.maximum(A, B)
    tree = cKDTree(0.5 * (A + B))
    reach = float(np.linalg.norm(B - A, axis=1).max())
    out = []
    for i, j in sorted(tree.query_pairs(reach * 1.01)):
        if j <= i + 1 or (hi[i] < lo[j]).any() or (hi[j] < lo[i]).any():
            continue
        d1, d2 = B[i] - A[i], B[j] - A[j]
        den = d1[0] * d2[1] - d1[1] * d2[0]
        if abs(den) < 1e-15:
            continue
        e = A[j] - A[i]
        u = (e[0] * d2[1] - e[1] * d2[0]) / den
        v = (e[0] * d1[1] - e[1] * d1[0]) / den
        if 0 <= u < 1 and 0 <= v < 1:
            out.append((i, j, u, v))
    return out


def _crossing_s(c: tuple[int, int, float, float], s: np.ndarray) -> tuple[float, float]:
    i, j, u, v = c
    return s[i] + u * (s[i + 1] - s[i]), s[j] + v * (s[j + 1] - s[j])


def lift(xy: np.ndarray, s: np.ndarray, p: np.ndarray, r: float) -> np.ndarray:
    """(K,) centreline heights above the table for plan positions xy (K, 2) and priorities p (K,):
    r on the table; where strands come within 4 r in plan view the one of higher priority rises
    above the other by up to 2 r + 1 mm, draped along the rope over 4 cm."""
    z = np.full(len(xy), r)
    tree = cKDTree(xy)
    pairs = np.array(sorted(tree.query_pairs(4 * r)), dtype=np.int64).reshape(-1, 2)
    if len(pairs):
        far = np.abs(s[pairs[:, 0]] - s[pairs[:, 1]]) > 6 * r
        pairs = pairs[far]
    if len(pairs) == 0:
        return z
    d = np.linalg.norm(xy[pairs[:, 0]] - xy[pairs[:, 1]], axis=1)
    u = np.clip((4 * r - d) / (2 * r), 0.0, 1.0)
    h = (2 * r + 0.001) * u * u * (3 - 2 * u)
    # one decision per place where two strands meet (pairs connected in (i, j)), not per pair:
    # the strand of higher mean priority there goes on top
    i, j = np.minimum(pairs[:, 0], pairs[:, 1]), np.maximum(pairs[:, 0], pairs[:, 1])
    cell = 4
    grid = np.zeros((len(xy) // cell + 1, len(xy) // cell + 1), dtype=bool)
    grid[i // cell, j // cell] = True
    labels, n = scipy.ndimage.label(grid, structure=np.ones((3, 3)))
    lab = labels[i // cell, j // cell]
    first = np.bincount(lab, weights=p[i], minlength=n + 1) >= np.bincount(lab, weights=p[j], minlength=n + 1)
    up = np.where(first[lab], i, j)
    low = np.where(first[lab], j, i)
    drape = 0.04
    for _ in range(4):  # stacked crossings: the upper strand clears the lower one's own lift
        need = np.full(len(xy), r)
        np.maximum.at(need, up, z[low] + h)
        k = np.nonzero(need > r + 1e-9)[0]
        if len(k) == 0:
            break
        ramp = np.clip(1 - np.abs(s[None, :] - s[k, None]) / drape, 0.0, 1.0)
        ramp = 0.5 - 0.5 * np.cos(np.pi * ramp)
        z_new = np.maximum(z, r + ((need[k] - r)[:, None] * ramp).max(axis=0))
        if np.allclose(z_new, z):
            break
        z = z_new
    return z


def _align(prev: np.ndarray, cur: np.ndarray) -> np.ndarray:
    """cur (K, 2) moved rigidly in the plane onto prev (K, 2) (least squares)."""
    mp, mc = prev.mean(axis=0), cur.mean(axis=0)
    H = (cur - mc).T @ (prev - mp)
    U, _, Vt = np.linalg.svd(H)
    R = (U @ Vt).T
    if np.linalg.det(R) < 0:
        Vt[-1] *= -1
        R = (U @ Vt).T
    return (cur - mc) @ R.T + mp


def min_clearance(C: np.ndarray, s: np.ndarray, r: float) -> float:
    """Least 3D distance between points of the centreline C (K, 3) more than 6 r apart along it."""
    tree = cKDTree(C)
    pairs = np.array(sorted(tree.query_pairs(2.5 * r)), dtype=np.int64).reshape(-1, 2)
    if len(pairs):
        pairs = pairs[np.abs(s[pairs[:, 0]] - s[pairs[:, 1]]) > 6 * r]
    if len(pairs) == 0:
        return math.inf
    return float(np.linalg.norm(C[pairs[:, 0]] - C[pairs[:, 1]], axis=1).min())


def draw_sequence(
    shape: str,
    rng: np.random.Generator,
    *,
    length: float = 1.0,
    radius: float | None = None,
    speed: float | None = None,
    hold: int = 15,
    tries: int = 200,
) -> tuple[Sequence, int]:
    """A motion from nearly straight into ``shape``, and how many draws were refused before it.

    radius: drawn in 4-10 mm when None. speed: the most any node moves a frame, drawn in 1.5-3 cm
    when None. hold: frames the final shape is held."""
    s = np.linspace(0.0, length, FINE)
    for attempt in range(tries):
        r = rng.uniform(0.004, 0.010) if radius is None else radius
        v = rng.uniform(0.015, 0.03) if speed is None else speed
        th0 = math.radians(rng.uniform(-15, 15)) * np.sin(np.pi * s / length + rng.uniform(0, 2 * np.pi))
        thT = target_heading(shape, s, rng)
        final = _curve(thT, s)
        cr = plan_crossings(final, s)
        if len(cr) != CROSSINGS[shape]:
            continue
        ss = [_crossing_s(c, s) for c in cr]
        if any(abs(a - b) < 0.08 for a, b in ss):
            continue
        allpos = sorted(x for ab in ss for x in ab)
        if len(allpos) > 1 and np.diff(allpos).min() < 0.05:
            continue
        # which strand is on top at each crossing of the target
        if shape == "circle":
            over_first = [bool(rng.integers(2))]
        else:
            order = sorted((x, k, side) for k, ab in enumerate(ss) for side, x in enumerate(ab))
            start = bool(rng.integers(2))
            over_first = [None] * len(ss)
            for n, (_, k, side) in enumerate(order):
                if side == 0:
                    over_first[k] = (n % 2 == 0) == start
        p = rng.choice([-1.0, 1.0]) * 0.1 * s / length
        for (a, b), of in zip(ss, over_first, strict=True):
            hi_s, lo_s = (a, b) if of else (b, a)
            p = p + np.exp(-0.5 * ((s - hi_s) / 0.04) ** 2) - np.exp(-0.5 * ((s - lo_s) / 0.04) ** 2)
        frames, crossings = _morph(th0, thT, s, p, r, v)
        if frames is None:
            continue
        frames += [frames[-1]] * hold
        crossings += [crossings[-1]] * hold
        return Sequence(np.stack(frames), s, r, shape, crossings), attempt
    raise RuntimeError(f"no valid draw of {shape!r} in {tries} tries")


def _morph(th0, thT, s, p, r, v, max_frames: int = 2000):
    """Frames (list of (FINE, 3)) and their crossings (s_upper, s_lower), or (None, None) when a
    crossing changes which strand is on top, or strands come closer than 2 r - 0.5 mm."""

    def frame(a: float, prev_xy: np.ndarray | None):
        xy = _curve((1 - a) * th0 + a * thT, s)
        if prev_xy is not None:
            xy = _align(prev_xy, xy)
        z = lift(xy, s, p, r)
        return xy, np.column_stack([xy, z])

    xy, C = frame(0.0, None)
    frames, crossings, prev_cr = [C], [[]], []
    a, da = 0.0, 0.01
    nodes_prev = C[:: (FINE - 1) // 49]
    while a < 1.0 and len(frames) < max_frames:
        step = min(da, 1.0 - a)
        xy_n, C_n = frame(a + step, xy)
        move = np.linalg.norm(C_n[:: (FINE - 1) // 49] - nodes_prev, axis=1).max()
        move = max(move, np.linalg.norm(C_n - C, axis=1).max())
        if move > v and step > 1e-5:
            da = step * 0.5
            continue
        a += step
        if move < 0.5 * v:
            da = step * 1.5
        xy, C = xy_n, C_n
        nodes_prev = C[:: (FINE - 1) // 49]
        cr = []
        for c in plan_crossings(xy, s):
            sa, sb = _crossing_s(c, s)
            za, zb = np.interp(sa, s, C[:, 2]), np.interp(sb, s, C[:, 2])
            cr.append((sa, sb) if za > zb else (sb, sa))
        for su, sl in cr:  # the same crossing a frame earlier must have had the same strand on top
            for pu, pl in prev_cr:
                if abs(su - pl) < 0.04 and abs(sl - pu) < 0.04:
                    return None, None
        if min_clearance(C, s, r) < 2 * r - 0.0005:
            return None, None
        prev_cr = cr
        frames.append(C)
        crossings.append(cr)
    if a < 1.0:
        return None, None
    return frames, crossings
