"""ropecpd.register: agreement with the paper's equations and with pycpd, fast paths, bad input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import ropecpd
from ropecpd.em import gaussian_kernel
from ropecpd.estep import estep_dense
from ropecpd.fast import GRID_RATIO, _Cells, _Grid, estep_cells, low_rank_kernel

# --------------------------------------------------------------------------------------------
# A dense reference written straight from eqs. (1)-(10) of the paper (and Myronenko's M-step).


def reference_posterior(TX, Y, sigma2, mu):
    N, D = TX.shape
    d2 = ((Y[None, :, :] - TX[:, None, :]) ** 2).sum(-1)
    num = np.exp(-d2 / (2 * sigma2)) * (1 - mu) / N / (2 * np.pi * sigma2) ** (D / 2)
    return num / (num.sum(0) + mu / len(Y))  # eqs. (2)-(4): p(n | y_m)


def reference_cpd(X, Y, beta, lam, mu, iters, sigma2=None):
    N, D = X.shape
    M = Y.shape[0]
    G = np.exp(-((X[:, None, :] - X[None, :, :]) ** 2).sum(-1) / (2 * beta**2))
    if sigma2 is None:
        sigma2 = ((Y[None, :, :] - X[:, None, :]) ** 2).sum() / (D * N * M)
    W = np.zeros((N, D))
    for _ in range(iters):
        P = reference_posterior(X + G @ W, Y, sigma2, mu)
        P1 = P.sum(1)
        Np = P.sum()
        W = np.linalg.solve(np.diag(P1) @ G + lam * sigma2 * np.eye(N), P @ Y - np.diag(P1) @ X)
        TX = X + G @ W
        sigma2 = (P * ((Y[None, :, :] - TX[:, None, :]) ** 2).sum(-1)).sum() / (Np * D)
    return X + G @ W, sigma2


def curve(n, D=3, rng=None, noise=0.0):
    s = np.linspace(0.0, 1.0, n)
    P = np.c_[s, 0.2 * np.sin(4 * s), 0.1 * np.cos(3 * s)][:, :D]
    if rng is not None and noise:
        P = P + rng.normal(0.0, noise, P.shape)
    return P


def deformed(n, D=3, rng=None, noise=0.003, outliers=0):
    rng = rng or np.random.default_rng(0)
    Y = curve(n, D, rng, noise)
    Y[:, 1] += 0.06 * np.sin(5 * Y[:, 0] + 0.4)
    if outliers:
        lo, hi = Y.min(0) - 0.2, Y.max(0) + 0.2
        Y = np.vstack([Y, rng.uniform(lo, hi, (outliers, D))])
    return Y


def normalized(P):
    m = P.mean(0)
    s = np.sqrt(((P - m) ** 2).sum(1).mean())
    return (P - m) / s, m, s


def rel(a, b):
    return np.abs(a - b).max() / max(np.abs(b).max(), 1e-300)


@pytest.mark.parametrize("D", [2, 3])
@pytest.mark.parametrize("outliers", [0, 30])
def test_matches_paper_reference_for_fixed_iterations(D, outliers):
    X = curve(40, D)
    Y = deformed(150, D, outliers=outliers)
    res = ropecpd.register(X, Y, beta=2.0, lam=3.0, mu=0.1, max_iter=25, tol=0, normalize=False)
    ref_points, ref_sigma2 = reference_cpd(X, Y, 2.0, 3.0, 0.1, 25)
    assert res.iterations == 25
    assert rel(res.points, ref_points) < 1e-8
    assert abs(res.sigma2 - ref_sigma2) / ref_sigma2 < 1e-8


@pytest.mark.parametrize("sigma2", [1e-1, 1e-3, 1e-5])
def test_dense_estep_matches_the_paper_whether_exp_runs_on_all_entries_or_few(sigma2):
    # at small sigma2 most kernel values are below e^-40 of the uniform term and are skipped;
    # the bound is the round-off of the expanded square, about eps |y|^2 / sigma2
    X = curve(40)
    Y = deformed(150, outliers=20)
    P = reference_posterior(X, Y, sigma2, 0.1)
    post = estep_dense(X, Y, sigma2, 0.1)
    assert rel(post.P1, P.sum(1)) < 1e-9
    assert rel(post.Pt1, P.sum(0)) < 1e-9
    assert rel(post.PY, P @ Y) < 1e-9


def test_final_statistics_are_those_of_the_final_parameters():
    X = curve(40)
    Y = deformed(150, outliers=10)
    res = ropecpd.register(X, Y, max_iter=15, tol=0, normalize=False)
    P = reference_posterior(res.points, Y, res.sigma2, 0.1)
    assert rel(res.P1, P.sum(1)) < 1e-10
    assert rel(res.Pt1, P.sum(0)) < 1e-10
    assert res.explained == pytest.approx(P.sum() / len(Y), rel=1e-10)
    assert res.estep_error == 0.0 and np.isfinite(res.objective)


@pytest.mark.parametrize("D", [2, 3])
def test_normalized_run_matches_reference_on_normalized_sets(D):
    X = curve(30, D) * 3.0 + 5.0
    Y = deformed(120, D, outliers=10) * 3.0 + 5.0
    res = ropecpd.register(X, Y, max_iter=20, tol=0, normalize=True)
    Xn, _, _ = normalized(X)
    Yn, my, sy = normalized(Y)
    ref_points, ref_sigma2 = reference_cpd(Xn, Yn, 2.0, 3.0, 0.1, 20)
    assert rel(res.points, ref_points * sy + my) < 1e-8
    assert abs(res.sigma2 - ref_sigma2 * sy**2) / (ref_sigma2 * sy**2) < 1e-8


def test_matches_pycpd_with_same_iterations():
    pycpd = pytest.importorskip("pycpd")
    X = curve(50)
    Y = deformed(200, outliers=10)
    res = ropecpd.register(X, Y, beta=2.0, lam=3.0, mu=0.1, max_iter=30, tol=0, normalize=False)
    reg = pycpd.DeformableRegistration(X=Y, Y=X, alpha=3.0, beta=2.0, w=0.1, tolerance=0, max_iterations=30)
    TY, _ = reg.register()
    assert reg.iteration == 30
    assert rel(res.points, TY) < 1e-8
    assert abs(res.sigma2 - reg.sigma2) / reg.sigma2 < 1e-8


def test_tol_zero_runs_exactly_max_iter_and_default_sigma2_is_the_pair_mean():
    X, Y = curve(20), deformed(60)
    res = ropecpd.register(X, Y, max_iter=7, tol=0, normalize=False)
    assert res.iterations == 7 and not res.converged
    expected = ((Y[None] - X[:, None]) ** 2).sum() / (3 * 20 * 60)
    assert ropecpd.initial_sigma2(X, Y) == pytest.approx(expected, rel=1e-12)
    one = ropecpd.register(X, Y, max_iter=1, tol=0, normalize=False)
    _, ref_sigma2 = reference_cpd(X, Y, 2.0, 3.0, 0.1, 1, sigma2=expected)
    assert one.sigma2 == pytest.approx(ref_sigma2, rel=1e-10)


def test_converges_with_default_tolerance():
    res = ropecpd.register(curve(50), deformed(200))
    assert res.converged and res.iterations < 150
    assert 0.5 < res.explained <= 1.0


def test_outputs_are_in_world_units_under_scaling_and_translation():
    X, Y = curve(30), deformed(100)
    a = ropecpd.register(X, Y)
    b = ropecpd.register(X * 7.0 + 3.0, Y * 7.0 + 3.0)
    assert np.allclose(b.points, a.points * 7.0 + 3.0, atol=1e-9)
    assert b.sigma2 == pytest.approx(a.sigma2 * 49.0, rel=1e-9)
    Z = np.random.default_rng(1).normal(size=(5, 3))
    assert np.allclose(b.transform(Z * 7.0 + 3.0), a.transform(Z) * 7.0 + 3.0, atol=1e-9)
    assert np.allclose(b.jacobian(Z * 7.0 + 3.0), a.jacobian(Z), atol=1e-9)


@pytest.mark.parametrize("normalize", [True, False, "shared"])
@pytest.mark.parametrize("prealign", [None, "rigid", "similarity"])
def test_transform_of_source_is_points_and_jacobian_matches_finite_differences(normalize, prealign):
    X, Y = curve(40) * 2.0, deformed(150) * 2.0 + 0.5
    res = ropecpd.register(X, Y, normalize=normalize, prealign=prealign)
    assert np.allclose(res.transform(X), res.points, atol=1e-12)
    Z = np.random.default_rng(2).uniform(-1, 2, (8, 3))
    J = res.jacobian(Z)
    h = 1e-6
    fd = np.stack(
        [(res.transform(Z + h * e) - res.transform(Z - h * e)) / (2 * h) for e in np.eye(3)], axis=2
    )
    assert np.abs(J - fd).max() < 1e-6


def test_jacobian_of_a_rigid_motion_is_that_rotation():
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("z", 12, degrees=True).as_matrix()
    X = curve(50)
    Y = X @ R.T + np.array([0.05, -0.02, 0.0])
    res = ropecpd.register(X, Y, prealign="rigid")
    J = res.jacobian(X)
    assert np.abs(J - R).max() < 5e-3
    assert np.abs(res.points - Y).max() < 1e-3


def test_2d_registration_works():
    X, Y = curve(30, 2), deformed(100, 2)
    res = ropecpd.register(X, Y)
    assert res.points.shape == (30, 2) and res.jacobian(X).shape == (30, 2, 2)


# --------------------------------------------------------------------------------------------
# Never NaN for finite input


@pytest.mark.parametrize(
    "case",
    ["far_node", "far_outlier", "duplicates", "collinear", "tiny_sigma2", "single_points", "all_outliers"],
)
def test_degenerate_but_finite_inputs_give_finite_results(case):
    X, Y = curve(30), deformed(100)
    kw = {}
    if case == "far_node":
        X = np.vstack([X, [[50.0, 50.0, 50.0]]])
    elif case == "far_outlier":
        Y = np.vstack([Y, [[1e4, -1e4, 1e4]]])
    elif case == "duplicates":
        X = np.repeat(X[:5], 6, axis=0)
        Y = np.repeat(Y[:10], 10, axis=0)
    elif case == "collinear":
        s = np.linspace(0, 1, 30)[:, None]
        X = s * np.array([1.0, 0.0, 0.0])
        Y = np.linspace(0, 1, 80)[:, None] * np.array([1.0, 0.0, 0.0]) + [0, 0.01, 0]
    elif case == "tiny_sigma2":
        Y = X.copy()
        kw = {"sigma2": 1e-30, "normalize": False}
    elif case == "single_points":
        X, Y = X[:1], Y[:1]
    elif case == "all_outliers":
        Y = Y + 1e3
        kw = {"normalize": False, "sigma2": 1e-4, "mu": 0.5}
    for method in ("dense", "fast"):
        res = ropecpd.register(X, Y, method=method, **kw)
        assert np.isfinite(res.points).all()
        assert np.isfinite(res.sigma2) and res.sigma2 > 0
        assert np.isfinite(res.log_likelihood) and np.isfinite(res.objective)
        assert np.isfinite(res.jacobian(X[:3])).all()


@pytest.mark.parametrize("scale", [1e-9, 1e9])
def test_exact_copies_at_any_scale_run_the_fast_paths_to_a_finite_result(scale):
    # sigma2 collapses towards its floor: the grid and cell E-steps meet cells far finer than the
    # set (regression: their cell keys overflowed int64)
    X = curve(200)
    Y = X[np.random.default_rng(9).integers(0, 200, 5000)]
    unit = ropecpd.register(X, Y, method="fast")
    res = ropecpd.register(X * scale, Y * scale, method="fast")
    assert np.isfinite(res.points).all() and res.sigma2 > 0
    # normalize=True: the same registration in other units
    assert np.abs(res.points / scale - unit.points).max() < 1e-6


@settings(max_examples=40, deadline=None)
@given(
    n=st.integers(1, 25),
    m=st.integers(1, 60),
    scale=st.sampled_from([1e-4, 1.0, 1e4]),
    mu=st.sampled_from([0.0, 0.1, 0.9]),
    seed=st.integers(0, 10_000),
)
def test_random_finite_inputs_never_give_nan(n, m, scale, mu, seed):
    rng = np.random.default_rng(seed)
    X = rng.normal(size=(n, 3)) * scale
    Y = rng.normal(size=(m, 3)) * scale
    res = ropecpd.register(X, Y, mu=mu, max_iter=30)
    assert np.isfinite(res.points).all() and np.isfinite(res.sigma2)


# --------------------------------------------------------------------------------------------
# Bad input


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"source": np.zeros((5, 3)), "target": np.zeros((5, 2))}, "target must have 3 columns"),
        ({"source": np.zeros((5, 4)), "target": np.zeros((5, 4))}, "source must have 2 or 3 columns"),
        ({"source": np.zeros((0, 3))}, "source needs at least 1"),
        ({"target": np.zeros((0, 3))}, "target needs at least 1"),
        ({"source": np.zeros(3)}, "source must be a 2-D"),
        ({"target": np.full((4, 3), np.nan)}, "target contains NaN"),
        ({"source": np.full((4, 3), np.inf)}, "source contains inf"),
        ({"mu": 1.0}, "mu must lie in"),
        ({"mu": -0.1}, "mu must lie in"),
        ({"beta": 0.0}, "beta must be"),
        ({"lam": -1.0}, "lam must be"),
        ({"max_iter": 0}, "max_iter must be a positive integer"),
        ({"tol": -1.0}, "tol must be"),
        ({"sigma2": 0.0}, "sigma2 must be"),
        ({"method": "magic"}, "method must be"),
        ({"normalize": "yes"}, "normalize must be"),
        ({"source": [["a", "b", "c"]]}, "source must be a numeric"),
    ],
)
def test_bad_input_raises_value_error_naming_the_problem(kwargs, match):
    args = {"source": curve(10), "target": deformed(20)}
    args.update(kwargs)
    with pytest.raises(ValueError, match=match):
        ropecpd.register(args.pop("source"), args.pop("target"), **args)


def test_transform_rejects_points_of_the_wrong_dimension():
    res = ropecpd.register(curve(10), deformed(20))
    with pytest.raises(ValueError, match="Z must have 3 columns"):
        res.transform(np.zeros((4, 2)))
    assert res.transform(np.zeros((0, 3))).shape == (0, 3)


# --------------------------------------------------------------------------------------------
# Fast paths: each within its stated bound, and the result close to the exact one


def test_low_rank_kernel_error_is_verified_and_below_bound():
    X = curve(400) / 0.35
    G = gaussian_kernel(X, X, 2.0)
    Q, lam, err = low_rank_kernel(G)
    assert Q.shape[1] < 100
    actual = np.linalg.norm(G - (Q * lam) @ Q.T, 2)
    assert actual <= err + 1e-12 and err <= ropecpd.KERNEL_TOL * lam[0]
    # a kernel of tiny width has no low-rank form within MAX_RANK
    assert low_rank_kernel(gaussian_kernel(X, X, 1e-3), max_rank=64) is None


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_cell_estep_statistics_within_bound(dtype):
    rng = np.random.default_rng(3)
    X = curve(300) / 0.35
    Y = np.vstack([X[rng.integers(0, 300, 3000)] + rng.normal(0, 0.01, (3000, 3)), [[30.0, 0, 0]]])
    # float32 only runs where its round-off, about 1e-7 |y|^2 / (2 sigma2), is small
    sigma2 = 5e-4 if dtype == np.float64 else 4e-3
    r = np.sqrt(2 * sigma2 * (np.log(300 / ropecpd.ESTEP_TOL) + np.log(1e3)))
    cells = _Cells(Y, r / 2)
    cand = cells.candidates(X, r)
    assert 1 < len(cells) and max(map(len, cand)) < 300  # really truncated
    exact = estep_dense(X, Y, sigma2, 0.1)
    approx = estep_cells(X, cells, cand, r, sigma2, 0.1, dtype=dtype)
    assert approx is not None and approx.max_error <= ropecpd.ESTEP_TOL
    tol = 1e-7 if dtype == np.float64 else 1e-3
    assert rel(approx.P1, exact.P1) < tol
    assert rel(approx.PY, exact.PY) < tol
    assert rel(approx.Pt1, exact.Pt1) < tol  # in the caller's point order
    assert abs(approx.log_norm - exact.log_norm) / abs(exact.log_norm) < tol / 100


def test_cell_estep_gives_exact_columns_to_points_the_bound_does_not_cover():
    rng = np.random.default_rng(8)
    X = curve(200) / 0.35
    far = rng.uniform(-3, 3, (40, 3))  # outliers: their normaliser is about c, far below 1e-3
    Y = np.vstack([X[rng.integers(0, 200, 2000)] + rng.normal(0, 0.01, (2000, 3)), far])
    sigma2 = 2e-4
    r = np.sqrt(2 * sigma2 * (np.log(200 / ropecpd.ESTEP_TOL) + np.log(1e2)))  # outliers fail
    cells = _Cells(Y, r / 2)
    approx = estep_cells(X, cells, cells.candidates(X, r), r, sigma2, 0.1)
    exact = estep_dense(X, Y, sigma2, 0.1)
    assert approx is not None and approx.max_error <= ropecpd.ESTEP_TOL
    assert rel(approx.P1, exact.P1) < 1e-7 and rel(approx.Pt1, exact.Pt1) < 1e-7
    # with every point out of reach the E-step declines, and the caller runs another one
    assert estep_cells(X + 10.0, cells, cells.candidates(X + 10.0, r), r, sigma2, 0.0) is None


def test_grid_estep_close_to_exact_when_cells_are_small_against_sigma():
    rng = np.random.default_rng(4)
    X = curve(200) / 0.35
    Y = X[rng.integers(0, 200, 20000)] + rng.normal(0, 0.02, (20000, 3))
    sigma2 = 0.05
    g = _Grid(Y, np.sqrt(sigma2) / GRID_RATIO)
    assert len(g) < len(Y) / 4
    exact = estep_dense(X, Y, sigma2, 0.1)
    approx = estep_dense(X, g.centroids, sigma2, 0.1, weights=g.counts, n_target=len(Y))
    assert rel(approx.P1, exact.P1) < 1e-3
    assert rel(approx.PY, exact.PY) < 1e-3


def test_fast_path_result_is_within_a_tenth_of_a_millimetre_of_exact():
    rng = np.random.default_rng(5)
    X = curve(400)
    Y = deformed(6000, rng=rng, noise=0.003, outliers=100)
    exact = ropecpd.register(X, Y, method="dense")
    fast = ropecpd.register(X, Y, method="fast")
    assert "lowrank" in fast.method and "cells" in fast.method
    assert np.linalg.norm(fast.points - exact.points, axis=1).mean() < 1e-4
    auto = ropecpd.register(X, Y)
    assert auto.method != "dense"


def test_small_problems_default_to_the_exact_path():
    res = ropecpd.register(curve(50), deformed(200))
    assert res.method == "dense" and res.estep_error == 0.0


# --------------------------------------------------------------------------------------------
# Rigid stage


def test_rigid_registration_recovers_a_rotation_and_translation():
    from scipy.spatial.transform import Rotation

    R = Rotation.from_euler("xyz", [3, -4, 15], degrees=True).as_matrix()
    X = curve(60)
    Y = X @ R.T + [0.1, 0.2, -0.05]
    res = ropecpd.register_rigid(X, Y)
    assert np.abs(res.R - R).max() < 1e-4
    assert np.abs(res.transform(X) - Y).max() < 1e-4
    # a similarity stage recovers the scale up to the end effect of an equal-weight mixture
    # (each end node stands for half a spacing of curve, so the chain fits about 1/N shorter)
    sim = ropecpd.register_rigid(X, 1.3 * Y, scale=True)
    assert sim.s == pytest.approx(1.3, rel=3.0 / len(X))


def test_rigid_stage_locked_on_part_of_the_target_does_not_freeze_the_nonrigid_stage():
    s = np.linspace(0, 1, 50)
    straight = np.c_[s, np.zeros(50), np.zeros(50)]
    bend = np.c_[np.minimum(s, 0.5), np.maximum(s - 0.5, 0.0), np.zeros(50)]
    res = ropecpd.register(bend, straight, prealign="rigid", normalize="shared")
    assert res.prealign.sigma2 < res.sigma2 * 1e3  # started from a sigma2 that could still move
    assert np.abs(res.points - straight).max() < 0.1  # the bent half came down to the line
