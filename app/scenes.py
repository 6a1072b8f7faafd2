"""Rope scenes for teaching and repeating: the training rope and the perturbed trial ropes.

A task is taught once on its training scene: a straight 1 m rope across the table, turned by
``TRAINING_TILT`` from the x axis so that each end lies on the side of the arm that reaches for
it (an end of a rope turned a further 20 degrees the other way would otherwise lie beyond the reach
of the arm across the table). Task moves are written in the training frame, where that rope lies
along x; ``to_table`` maps them onto the table.
Each repeat trial starts from a new rope made from that scene by three random changes, all drawn
from the trial's seed:

* **bent**: an extra smooth turning of the rope's heading, a half-sine curvature bump of total
  turn up to ``BEND_MAX`` (either way) centred anywhere along the middle of the rope, plus a
  gentler full-sine wave of up to a third of that;
* **turned**: a rotation about the vertical through the rope's centre, up to ``TURN_MAX``;
* **shifted**: a translation on the table, up to ``SHIFT_MAX`` in any direction.

A simulated cell lays such a rope with ``SimCell.reset(seed, nodes=xy)``.
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

FloatArray = npt.NDArray[np.float64]

SHIFT_MAX = 0.05
"""Largest shift of a trial rope from the training rope, metres."""
TURN_MAX = np.deg2rad(20.0)
"""Largest turn of a trial rope about its centre, radians."""
BEND_MAX = np.deg2rad(20.0)
"""Largest extra turning of the heading along a trial rope (the bend), radians. At this bend a
trial rope still reads as the taught start (similarity >= 80 %) in 99 % of draws."""
TRAINING_TILT = np.deg2rad(10.0)
"""Turn of the training rope from the x axis, radians (its -x end towards -y, the right arm)."""


def to_table(xy: npt.ArrayLike) -> FloatArray:
    """(..., 2) points of the training frame (the training rope along x) on the table, metres."""
    c, s = np.cos(TRAINING_TILT), np.sin(TRAINING_TILT)
    return np.asarray(xy, dtype=np.float64) @ np.array([[c, s], [-s, c]])


def training_rope(n_nodes: int = 50, length: float = 1.0) -> FloatArray:
    """(n_nodes, 2) the training scene: a straight rope centred on the table, turned by
    ``TRAINING_TILT``, metres; node 0 at the -x end."""
    s = (np.arange(n_nodes) + 0.5) * length / n_nodes - 0.5 * length
    return to_table(np.column_stack([s, np.zeros(n_nodes)]))


def _polyline(heading: FloatArray, seg: float) -> FloatArray:
    """Nodes seg apart whose segments have the given headings (len N - 1)."""
    steps = seg * np.column_stack([np.cos(heading), np.sin(heading)])
    return np.vstack([[0.0, 0.0], np.cumsum(steps, axis=0)])


def trial_rope(base: npt.ArrayLike, rng: np.random.Generator) -> FloatArray:
    """(N, 2) a trial rope from the training rope ``base`` (N, 2): bent, turned and shifted.

    The bend changes the heading of every segment by a smooth profile (see the module docstring);
    segment lengths stay those of ``base``, so the rope keeps its length.
    """
    B = np.asarray(base, dtype=np.float64)
    d = np.diff(B, axis=0)
    seg = float(np.linalg.norm(d, axis=1).mean())
    heading = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    u = (np.arange(len(d)) + 0.5) / len(d)
    # half-sine curvature bump of total turn `turn`, centred at c, width w (fraction of the rope)
    turn = rng.uniform(-BEND_MAX, BEND_MAX)
    c, w = rng.uniform(0.3, 0.7), rng.uniform(0.3, 0.6)
    bump = np.clip((u - (c - w / 2)) / w, 0.0, 1.0)
    extra = turn * 0.5 * (1.0 - np.cos(np.pi * bump))  # heading rises smoothly by `turn`
    wave = rng.uniform(-BEND_MAX, BEND_MAX) / 3.0
    extra += wave * np.sin(2.0 * np.pi * u + rng.uniform(0.0, 2.0 * np.pi))
    xy = _polyline(heading + extra, seg)
    xy += B[0] - xy[0]
    centre = B.mean(axis=0)
    xy -= xy.mean(axis=0) - centre  # bent about the same centre
    a = rng.uniform(-TURN_MAX, TURN_MAX)
    rot = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    xy = (xy - centre) @ rot.T + centre
    r, phi = SHIFT_MAX * np.sqrt(rng.uniform()), rng.uniform(0.0, 2.0 * np.pi)
    return xy + r * np.array([np.cos(phi), np.sin(phi)])
