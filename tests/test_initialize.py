"""find_chain: ordered, evenly spaced chains from one cloud, on rope shapes with noise and outliers."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from ropecpd.initialize import find_chain, resample_chain

DATA = Path(__file__).resolve().parents[2] / "shared" / "data" / "realsense_rope"


def tube_cloud(curve: np.ndarray, radius: float, per: int, rng: np.random.Generator) -> np.ndarray:
    """Points on a tube of ``radius`` around the polyline ``curve`` (K, 3)."""
    T = np.gradient(curve, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    A = np.cross(T, [0.0, 0.0, 1.0])
    A /= np.linalg.norm(A, axis=1, keepdims=True)
    B = np.cross(T, A)
    th = rng.uniform(0, 2 * np.pi, size=(len(curve), per))
    P = curve[:, None] + radius * (np.cos(th)[..., None] * A[:, None] + np.sin(th)[..., None] * B[:, None])
    return P.reshape(-1, 3)


def s_curve(n: int = 2000) -> np.ndarray:
    t = np.linspace(0, 1, n)
    return np.stack([0.6 * t, 0.15 * np.sin(2 * np.pi * t), 0.5 + 0.02 * t], axis=1)


def spiral(n: int = 3000) -> np.ndarray:
    t = np.linspace(0.5, 3.0 * np.pi, n)
    return np.stack([0.03 * t * np.cos(t), 0.03 * t * np.sin(t), np.zeros_like(t)], axis=1)


def chain_error(nodes: np.ndarray, curve: np.ndarray) -> float:
    """Mean distance to the true evenly spaced chain, either end first."""
    ref = resample_chain(curve, len(nodes)) if len(curve) != len(nodes) else curve
    return min(np.linalg.norm(nodes - ref, axis=1).mean(), np.linalg.norm(nodes[::-1] - ref, axis=1).mean())


@pytest.mark.parametrize("shape", [s_curve, spiral])
def test_chain_follows_rope_end_to_end_with_even_spacing(shape):
    rng = np.random.default_rng(0)
    curve = shape()
    P = tube_cloud(curve, 0.006, 6, rng) + rng.normal(0, 0.001, size=(len(curve) * 6, 3))
    fit = find_chain(P, 40)
    assert fit.nodes.shape == (40, 3)
    assert chain_error(fit.nodes, curve) < 0.01
    seg = np.linalg.norm(np.diff(fit.nodes, axis=0), axis=1)[1:-1]  # end segments: see find_chain
    assert seg.std() / seg.mean() < 0.05
    true_len = np.linalg.norm(np.diff(curve, axis=0), axis=1).sum()
    assert abs(fit.length - true_len) < 0.05 * true_len


def test_uniform_outliers_and_a_gap_do_not_break_the_chain():
    rng = np.random.default_rng(1)
    curve = s_curve()
    P = tube_cloud(curve, 0.006, 6, rng)
    t = np.repeat(np.linspace(0, 1, len(curve)), 6)
    P = P[(t < 0.45) | (t > 0.52)]  # a 4 cm occlusion gap
    lo, hi = P.min(axis=0) - 0.1, P.max(axis=0) + 0.1
    P = np.concatenate([P, rng.uniform(lo, hi, size=(len(P) // 20, 3))])
    fit = find_chain(P, 30)
    assert chain_error(fit.nodes, curve) < 0.02
    assert fit.dropped > 0


def test_nan_rows_are_ignored_and_too_few_points_raise():
    rng = np.random.default_rng(2)
    P = tube_cloud(s_curve(500), 0.006, 4, rng)
    P[::7] = np.nan
    assert np.isfinite(find_chain(P, 20).nodes).all()
    with pytest.raises(ValueError, match="at least"):
        find_chain(np.zeros((3, 3)), 20)
    with pytest.raises(ValueError, match="shape"):
        find_chain(np.zeros((30, 2)), 20)


@pytest.mark.skipif(not DATA.is_dir(), reason="../shared/data/realsense_rope is absent (real D435 clouds)")
def test_real_depth_cloud_matches_reference_nodes():
    d = np.load(DATA / "frame_000.npz")
    ref = d["reference_nodes"].astype(float)
    fit = find_chain(d["points"], len(ref))
    assert chain_error(fit.nodes, ref) < 0.02
