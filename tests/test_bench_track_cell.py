"""bench/track_cell.py's reading of a tracked chain against the simulator's rope."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import track_cell  # noqa: E402


def _curve(n: int = 50) -> np.ndarray:
    t = np.linspace(0.0, 1.5 * np.pi, 4 * n)
    dense = np.c_[0.3 * np.cos(t), 0.3 * np.sin(t), np.full_like(t, 0.008)]
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(dense, axis=0), axis=1))]
    u = np.linspace(0.0, s[-1], n)
    return np.c_[[np.interp(u, s, dense[:, i]) for i in range(3)]].T


def test_a_chain_numbered_off_along_the_rope_reads_its_slide_from_either_end() -> None:
    """A chain lying on the rope but numbered two nodes on reads two spacings of slide (the
    same read from the other end: the chain's order is found first), and so does one whose two
    halves slid two nodes apart; the rope itself reads none; a chain moved off the rope sideways
    reads no slide but its distance off the rope."""
    truth = _curve()
    spacing = float(np.linalg.norm(truth[1] - truth[0]))
    assert track_cell.slide(truth, truth) == pytest.approx(0.0, abs=1e-9)
    on = np.vstack([truth[2:], truth[-1] + (truth[-1] - truth[-2]) * np.arange(1, 3)[:, None]])
    assert track_cell.slide(on, truth) == pytest.approx(2 * spacing, rel=0.05)
    assert track_cell.slide(on[::-1], truth) == pytest.approx(2 * spacing, rel=0.05)
    apart = np.vstack([on[:25], truth[23:48]])  # the first half numbered on, the second back
    assert track_cell.slide(apart, truth) == pytest.approx(2 * spacing, rel=0.05)
    aside = truth + [0.0, 0.0, 0.03]
    assert abs(track_cell.slide(aside, truth)) < 1e-6
    assert track_cell.node_errors(aside, truth) == pytest.approx(np.full(50, 0.03))


def test_the_crossings_are_compared_as_the_planner_counts_them() -> None:
    """A strand laid over another reads one crossing; the same plan view with the other strand
    on top reads another; strands only 1 mm apart in height read none (below the planner's
    4 mm)."""
    a = np.linspace(-0.3 * np.pi, 1.3 * np.pi, 50)
    X = np.c_[0.4 + 0.15 * np.cos(a) + np.linspace(-0.2, 0.2, 50), 0.15 * np.sin(a), np.full(50, 0.008)]
    over = X.copy()
    over[:10, 2] += 0.012
    under = X.copy()
    under[-10:, 2] += 0.012
    flat = X.copy()
    flat[:10, 2] += 0.001
    assert len(track_cell._code(over)) == 2  # two passages of one crossing
    assert track_cell._code(over) != track_cell._code(under)
    assert track_cell._code(flat) == ()
