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


def _laid_rope(n: int = 50) -> tuple[np.ndarray, np.ndarray, float]:
    """A rope lying on the table in a bend: its (n, 3) nodes, a dense centreline and the spacing."""
    t = np.linspace(0.0, 1.0, 3000)
    curve = np.stack([0.5 * t, 0.12 * np.sin(3.0 * t), np.full_like(t, 0.008)], axis=1)
    X = resample_chain(curve, n)
    return X, curve, float(np.linalg.norm(np.diff(X, axis=0), axis=1).mean())


def test_mend_ends_lays_an_end_dragged_off_its_rope_back_along_it():
    from ropecpd.initialize import mend_ends

    rng = np.random.default_rng(3)
    X, curve, sp = _laid_rope()
    cloud = tube_cloud(curve, 0.008, 3, rng) + rng.normal(0.0, 0.001, size=(len(curve) * 3, 3))
    # the rope under another strand two spacings past node 43 is hidden from the camera
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(curve, axis=0), axis=1))])
    s_node = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(X, axis=0), axis=1))])
    hidden = np.repeat((s > s_node[43] + 0.3 * sp) & (s < s_node[43] + 1.3 * sp), 3)
    cloud = cloud[~hidden]
    # the last six nodes dragged off sideways, as a strand carried over the end takes them along
    T = X.copy()
    off = np.array([-0.4, 1.0, 0.0]) / np.hypot(0.4, 1.0)
    T[44:] = X[43] + np.outer(np.arange(1, 7) * sp, off)
    Z, left = mend_ends(T, cloud, sp, far=0.016)
    assert np.array_equal(Z[:40], T[:40])  # the nodes inside are not moved
    assert np.linalg.norm(Z - X, axis=1).max() < 0.5 * sp
    assert left <= 0.01 * len(cloud)
    # either end, numbered the other way
    Z2, _ = mend_ends(T[::-1], cloud, sp, far=0.016)
    assert np.linalg.norm(Z2[::-1] - X, axis=1).max() < 0.5 * sp


def test_mend_ends_leaves_a_chain_on_its_rope_and_stray_points_alone():
    from ropecpd.initialize import mend_ends

    rng = np.random.default_rng(4)
    X, curve, sp = _laid_rope()
    cloud = tube_cloud(curve, 0.008, 3, rng)
    Z, left = mend_ends(X, cloud, sp, far=0.016)
    assert np.array_equal(Z, X) and left == 0
    # a few stray points past an end are not rope to lay an end along
    stray = X[-1] + np.array([0.02, 0.03, 0.0]) + rng.normal(0.0, 0.002, size=(4, 3))
    Z, left = mend_ends(X, np.vstack([cloud, stray]), sp, far=0.016)
    assert np.array_equal(Z, X) and left == 4
    with pytest.raises(ValueError, match="spacing"):
        mend_ends(X, cloud, 0.0, far=0.016)
    Z, left = mend_ends(X, np.empty((0, 3)), sp, far=0.016)
    assert np.array_equal(Z, X) and left == 0


def test_mend_ends_on_a_huge_cloud_downsamples_and_still_mends():
    from ropecpd.initialize import MEND_POINTS, mend_ends

    rng = np.random.default_rng(6)
    X, curve, sp = _laid_rope()
    cloud = tube_cloud(curve, 0.008, 60, rng)  # 180,000 points
    T = X.copy()
    T[45:] = X[44] + np.outer(np.arange(1, 6) * sp, [0.0, 1.0, 0.0])
    Z, left = mend_ends(T, np.vstack([cloud, [[np.nan, 0.0, 0.0]]]), sp, far=0.016)  # a NaN row is dropped
    assert np.linalg.norm(Z - X, axis=1).max() < 0.5 * sp
    assert left < 0.02 * MEND_POINTS  # counted over the voxels
    with pytest.raises(ValueError):
        mend_ends(T, np.zeros((10, 2)), sp, far=0.016)
