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
