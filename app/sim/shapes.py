"""Initial rope shapes on the table: straight, bent, S-shaped and random smooth curves.

A shape is drawn as a curvature profile kappa(s) over arclength, integrated to a planar curve of
the rope's length, then turned and placed at random until it fits the workspace without crossing
itself. Everything comes from the given numpy Generator, so a seed fixes the shape.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
import numpy.typing as npt

Shape = Literal["straight", "bent", "s", "random"]
SHAPES: tuple[Shape, ...] = ("straight", "bent", "s", "random")
FloatArray = npt.NDArray[np.float64]


def _curvature(shape: Shape, s: FloatArray, length: float, rng: np.random.Generator) -> FloatArray:
    """Curvature (1/m) at arclengths s (metres) for one draw of the given shape family."""
    u = s / length
    if shape == "straight":
        return np.zeros_like(s)
    if shape == "bent":
        # one smooth bend of 60-150 degrees somewhere in the middle half
        turn = np.deg2rad(rng.uniform(60.0, 150.0)) * rng.choice([-1.0, 1.0])
        centre, width = rng.uniform(0.3, 0.7), rng.uniform(0.06, 0.15)
        bump = np.exp(-0.5 * ((u - centre) / width) ** 2)
        return turn * bump / np.trapezoid(bump, s)
    if shape == "s":
        # two opposite bends: one period of a sine in curvature
        amp = np.deg2rad(rng.uniform(70.0, 130.0)) * np.pi / length * rng.choice([-1.0, 1.0])
        return amp * np.sin(2.0 * np.pi * u)
    if shape == "random":
        k = np.zeros_like(s)
        for n in range(1, 4):
            a = rng.normal(0.0, 3.0 / n)
            k += a * np.sin(n * np.pi * u + rng.uniform(0.0, 2.0 * np.pi))
        return k
    raise ValueError(f"unknown shape {shape!r}; expected one of {SHAPES}")


def rope_centreline(
    shape: Shape,
    rng: np.random.Generator,
    *,
    n_nodes: int = 50,
    length: float = 1.0,
    workspace: tuple[tuple[float, float], tuple[float, float]] = ((-0.45, 0.45), (-0.27, 0.27)),
    clearance: float = 0.03,
    max_tries: int = 500,
) -> FloatArray:
    """Node positions of a planar rope lying in the workspace.

    Args:
        shape: ``straight``, ``bent``, ``s`` or ``random``.
        rng: the source of randomness (the shape, its turn and its place).
        n_nodes: nodes, evenly spaced along the rope, ends included at half a spacing inside.
        length: rope length, metres.
        workspace: ((x_min, x_max), (y_min, y_max)) the nodes must lie in, metres.
        clearance: minimum distance between nodes more than 3 apart (no self-crossing), metres.
        max_tries: draws before giving up.

    Returns:
        (n_nodes, 2) float64 node positions (x, y), metres, ordered end to end.
    """
    if shape not in SHAPES:
        raise ValueError(f"unknown shape {shape!r}; expected one of {SHAPES}")
    seg = length / n_nodes
    s = (np.arange(n_nodes) + 0.5) * seg  # node centres along the rope
    fine = np.linspace(0.0, length, 20 * n_nodes + 1)
    (x0, x1), (y0, y1) = workspace
    idx = np.arange(n_nodes)
    far_apart = np.abs(idx[:, None] - idx[None, :]) > 3
    for _ in range(max_tries):
        kappa = _curvature(shape, fine, length, rng)
        heading = np.concatenate([[0.0], np.cumsum(0.5 * (kappa[1:] + kappa[:-1]) * np.diff(fine))])
        dx = np.cos(heading) * np.gradient(fine)
        dy = np.sin(heading) * np.gradient(fine)
        curve = np.column_stack([np.cumsum(dx) - dx[0], np.cumsum(dy) - dy[0]])
        # resample at the node arclengths
        nodes = np.column_stack([np.interp(s, fine, curve[:, 0]), np.interp(s, fine, curve[:, 1])])
        if shape == "random" and np.linalg.norm(nodes[-1] - nodes[0]) > 0.9 * length:
            continue  # nearly straight: not what "random curve" is for
        nodes -= nodes.mean(axis=0)
        theta = rng.uniform(-np.pi, np.pi)
        c, sn = np.cos(theta), np.sin(theta)
        nodes = nodes @ np.array([[c, sn], [-sn, c]])
        lo, hi = nodes.min(axis=0), nodes.max(axis=0)
        room_x = (x1 - x0) - (hi[0] - lo[0])
        room_y = (y1 - y0) - (hi[1] - lo[1])
        if room_x < 0 or room_y < 0:
            continue
        offset = np.array([x0 + rng.uniform(0.0, room_x) - lo[0], y0 + rng.uniform(0.0, room_y) - lo[1]])
        nodes = nodes + offset
        d = np.linalg.norm(nodes[:, None] - nodes[None], axis=-1)
        if np.any(d[far_apart] < clearance):
            continue
        return nodes
    raise RuntimeError(f"no {shape} rope fits the workspace after {max_tries} draws")


def overhand_knot(
    *,
    n_nodes: int = 50,
    length: float = 1.0,
    radius: float = 0.008,
    loop_length: float = 0.6,
    weave: float = 0.4,
    clearance: float = 0.003,
) -> FloatArray:
    """Node centres of a loose overhand knot lying on the table, its tails straight out.

    The knot is the (2, 3) torus knot (twice round a ring of radius R, weaving ``weave`` R in and
    out three times, over where it weaves out and under where it weaves in) cut open where it
    weaves out furthest; the two cut ends go on as straight tails along their tangents (outside
    the knot: a tangent of the outer strand meets no other strand). Seen from above it has three
    crossings; along the rope z is a radius above the table, the upper strand lifted by a rope
    diameter plus ``clearance`` where it crosses (a smooth bump 3 radii wide), so it lies on the
    lower one. Centred on the origin in plan.

    Args:
        n_nodes, length, radius: the rope (metres): nodes evenly spaced along it by length /
            n_nodes in 3D, the ends half a spacing inside.
        loop_length: rope in the knot between its tails, metres (the rest is split between them).
        weave: how far the strand weaves in and out, a share of the ring radius (0, 1).
        clearance: gap between the strands at a crossing, metres.

    Returns:
        (n_nodes, 3) float64 capsule centres, metres, ordered end to end.
    """
    if not 0.0 < weave < 1.0 or not 0.0 < loop_length < length:
        raise ValueError("weave must lie in (0, 1) and loop_length in (0, length)")
    gap = 0.2  # the arc cut out at the outermost weave, radians of t on each side
    t = np.linspace(gap, 2.0 * np.pi - gap, 4001)
    ring = 1.0 + weave * np.cos(3.0 * t)
    plan = np.column_stack([ring * np.cos(2.0 * t), ring * np.sin(2.0 * t)])
    arc = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(plan, axis=0), axis=1))]
    plan *= loop_length / arc[-1]
    arc *= loop_length / arc[-1]
    # the cut ends turn outwards on arcs (so the tails do not cross) and run on straight
    tail = 0.5 * (length - loop_length)
    spread = np.deg2rad(20.0)
    out0, out1 = np.arctan2(plan[0, 1], plan[0, 0]), np.arctan2(plan[-1, 1], plan[-1, 0])
    start = _tail(plan[0], plan[0] - plan[1], out0 + spread, tail)[::-1]
    end = _tail(plan[-1], plan[-1] - plan[-2], out1 - spread, tail)
    curve = np.vstack([start[:-1], plan, end[1:]])
    steps = np.linalg.norm(np.diff(curve, axis=0), axis=1)
    s = np.r_[0.0, np.cumsum(steps)]
    start = start[:-1]
    # lift the upper strand where it crosses (the strand weaving out passes over)
    lift = np.zeros(len(curve))
    k = np.arange(len(plan)) + len(start)
    over = np.cos(3.0 * t) > 0.0
    width = 2.5 * radius
    for a, b in _plan_crossings(plan):
        top = a if over[a] else b
        lift = np.maximum(lift, np.exp(-0.5 * ((s - s[k[top]]) / width) ** 2))
    z = radius + 5e-4 + (2.0 * radius + clearance) * lift
    # resample at even spacing along the rope in 3D
    pts = np.column_stack([curve, z])
    along = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    at = (np.arange(n_nodes) + 0.5) * along[-1] / n_nodes
    nodes = np.column_stack([np.interp(at, along, pts[:, d]) for d in range(3)])
    scale = length / along[-1]  # the lifts lengthen the path a little: shrink the plan back
    nodes[:, :2] *= scale
    nodes[:, :2] -= nodes[:, :2].mean(axis=0)
    return nodes


def _tail(at: FloatArray, heading: FloatArray, goal: float, length: float) -> FloatArray:
    """(K, 2) a tail of ``length`` metres from ``at`` along ``heading`` (2,): it turns to the
    heading ``goal`` (radians) on an arc of 4 cm radius, then runs straight."""
    h0 = float(np.arctan2(heading[1], heading[0]))
    turn = (goal - h0 + np.pi) % (2.0 * np.pi) - np.pi
    ds = np.full(400, length / 400)
    h = h0 + np.sign(turn) * np.minimum(np.cumsum(ds) / 0.04, abs(turn))
    pts = at + np.cumsum(np.column_stack([np.cos(h), np.sin(h)]) * ds[:, None], axis=0)
    return np.vstack([at, pts])


def _plan_crossings(curve: FloatArray) -> list[tuple[int, int]]:
    """Index pairs (a, b), a < b, of the closed plan curve (M, 2) where it crosses itself: the
    sample nearest each crossing along both strands."""
    P, Q = curve[:-1], curve[1:]
    r = Q - P
    n = len(P)
    ii, jj = np.triu_indices(n, k=2)
    keep = ~((ii == 0) & (jj == n - 1))
    ii, jj = ii[keep], jj[keep]
    den = r[ii, 0] * r[jj, 1] - r[ii, 1] * r[jj, 0]
    w = P[jj] - P[ii]
    with np.errstate(divide="ignore", invalid="ignore"):
        s = (w[:, 0] * r[jj, 1] - w[:, 1] * r[jj, 0]) / den
        u = (w[:, 0] * r[ii, 1] - w[:, 1] * r[ii, 0]) / den
    hit = (np.abs(den) > 1e-15) & (s >= 0) & (s < 1) & (u >= 0) & (u < 1)
    return [(int(a), int(b)) for a, b in zip(ii[hit], jj[hit], strict=True)]
