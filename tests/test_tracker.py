"""Tracker: follows a moving rope, survives occlusion and bad input, flags what it cannot fit."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

import ropecpd
from ropecpd.initialize import resample_chain
from ropecpd.tracker import lle_weights, project_inextensible

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
from clouds import tube_frame  # noqa: E402  (the benches' tube model: one frame on the tube)

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
CAMERA = np.array([0.3, 0.0, 1.5])
RADIUS = 0.008


def rope(t: float, n: int = 400) -> np.ndarray:
    """Centreline of a 0.8 m rope on a table, bending more as t grows (length kept exactly)."""
    s = np.linspace(0.0, 1.0, n)
    theta = 0.3 * t + 1.5 * t * np.sin(2 * np.pi * s)
    ds = 0.8 / (n - 1)
    xy = np.concatenate([[[0.0, 0.0]], np.cumsum(ds * np.stack([np.cos(theta), np.sin(theta)], 1)[:-1], 0)])
    return np.column_stack([xy, np.full(n, 0.02)])


def seen_cloud(
    curve: np.ndarray,
    rng: np.random.Generator,
    hide: tuple[float, float] | None = None,
    outliers: float = 0.05,
) -> np.ndarray:
    """Half tube facing CAMERA (samples uniform across the projected width), 2 mm noise, outliers."""
    V, B = tube_frame(curve, CAMERA)
    u = rng.uniform(-1, 1, size=(len(curve), 2))
    P = curve[:, None] + RADIUS * (u[..., None] * B[:, None] + np.sqrt(1 - u * u)[..., None] * V[:, None])
    s = np.repeat(np.linspace(0, 1, len(curve)), 2)
    P = P.reshape(-1, 3)
    if hide is not None:
        P = P[(s < hide[0]) | (s > hide[1])]
    P = P + rng.normal(0, 0.002, size=P.shape)
    n_out = int(outliers * len(P))
    lo, hi = curve.min(axis=0) - 0.1, curve.max(axis=0) + 0.1
    return np.concatenate([P, rng.uniform(lo, hi, size=(n_out, 3))])


def chain_error(nodes: np.ndarray, curve: np.ndarray) -> float:
    return float(np.linalg.norm(nodes - resample_chain(curve, len(nodes)), axis=1).mean())


def make(**kw) -> ropecpd.Tracker:
    return ropecpd.Tracker(40, radius=RADIUS, camera=tuple(CAMERA), **kw)


def test_tracks_a_bending_rope_and_reports_fit_quality():
    rng = np.random.default_rng(0)
    tr = make()
    tr.reset(resample_chain(rope(0.0), 40))
    for t in np.linspace(0.0, 0.6, 25):
        nodes = tr.update(seen_cloud(rope(t), rng))
        q = tr.quality
        assert q.ok and not q.lost, q.reason
    assert chain_error(nodes, rope(0.6)) < 0.006
    assert q.explained > 0.8 and q.visible > 0.9
    assert 0 < q.sigma2 < 0.01**2


def test_registered_to_itself_the_ends_stay_put():
    rng = np.random.default_rng(1)
    truth = resample_chain(rope(0.3), 40)
    tr = make()
    tr.reset(truth)
    for _ in range(5):
        nodes = tr.update(seen_cloud(rope(0.3), rng, outliers=0.0))
    # plain CPD at the default initial sigma2 pulls the ends of a 1 m rope in by ~2.4 cm
    assert np.linalg.norm(nodes[0] - truth[0]) < 0.012
    assert np.linalg.norm(nodes[-1] - truth[-1]) < 0.012


def test_seen_half_bias_is_removed_when_camera_and_radius_are_known():
    rng = np.random.default_rng(2)
    truth = resample_chain(rope(0.2), 40)
    clouds = [seen_cloud(rope(0.2), rng, outliers=0.0) for _ in range(5)]
    errs = {}
    for name, kw in {"aware": dict(radius=RADIUS, camera=tuple(CAMERA)), "blind": {}}.items():
        tr = ropecpd.Tracker(40, **kw)
        tr.reset(truth)
        for Y in clouds:
            nodes = tr.update(Y)
        errs[name] = float(np.mean((nodes - truth)[:, 2]))  # signed height error; the camera is above
    assert errs["blind"] > 0.004  # the visible half lies ~pi/4 r = 6 mm above the centreline
    assert abs(errs["aware"]) < 0.002


def test_told_the_camera_the_tracker_reads_the_radius_off_the_clouds_and_removes_the_bias():
    rng = np.random.default_rng(2)
    truth = resample_chain(rope(0.2), 40)
    clouds = [seen_cloud(rope(0.2), rng, outliers=0.0) for _ in range(6)]
    tr = ropecpd.Tracker(40, camera=tuple(CAMERA))
    assert tr.radius is None
    tr.reset(truth)
    for Y in clouds:
        nodes = tr.update(Y)
    assert tr.radius == pytest.approx(RADIUS, rel=0.2)
    assert abs(float(np.mean((nodes - truth)[:, 2]))) < 0.002  # as the told tracker does
    told = ropecpd.Tracker(40, radius=0.005, camera=tuple(CAMERA))
    assert told.radius == 0.005  # what it is told stands


def test_untold_the_sigma2_floor_comes_from_the_clouds_spread_across_the_rope():
    # a rope moved fast: with sigma^2 allowed to fall to 1 mm^2 (the old default without a
    # radius) the fit locks onto noise; the floor read off the cloud keeps it at the rope's width
    rng = np.random.default_rng(21)
    ts = np.linspace(0.0, 1.0, 8)
    clouds = [seen_cloud(rope(t), rng) for t in ts]
    errs = {}
    for name, kw in {"default": {}, "old floor": dict(sigma2_min=1e-6), "told": dict(radius=RADIUS)}.items():
        tr = ropecpd.Tracker(40, **kw)
        tr.reset(resample_chain(rope(0.0), 40))
        errs[name] = np.mean([chain_error(tr.update(Y), rope(t)) for Y, t in zip(clouds, ts, strict=True)])
    assert tr.radius == RADIUS
    assert errs["default"] <= errs["told"] + 0.002
    assert errs["default"] < errs["old floor"]


def test_occluded_third_follows_its_neighbours():
    rng = np.random.default_rng(3)
    tr = make()
    tr.reset(resample_chain(rope(0.0), 40))
    for t in np.linspace(0.0, 0.4, 20):
        nodes = tr.update(seen_cloud(rope(t), rng, hide=(0.33, 0.66)))
        assert tr.quality.ok, tr.quality.reason
    assert chain_error(nodes, rope(0.4)) < 0.012
    assert tr.quality.visible < 0.8  # the hidden nodes are reported as unseen


@pytest.mark.parametrize(
    "cloud, reason",
    [
        (np.empty((0, 3)), "too few points"),
        (np.zeros((4, 3)), "too few points"),
        (np.full((200, 3), np.nan), "too few points"),
    ],
)
def test_unusable_clouds_hold_the_estimate_and_say_why(cloud, reason):
    tr = make()
    start = resample_chain(rope(0.0), 40)
    tr.reset(start)
    nodes = tr.update(cloud)
    assert np.array_equal(nodes, start)
    assert not tr.quality.ok and reason in tr.quality.reason


def test_nan_rows_are_dropped_and_counted():
    rng = np.random.default_rng(4)
    tr = make()
    tr.reset(resample_chain(rope(0.0), 40))
    Y = seen_cloud(rope(0.05), rng)
    Y[::10] = np.nan
    nodes = tr.update(Y)
    assert np.isfinite(nodes).all()
    assert tr.quality.dropped == len(Y[::10]) and tr.quality.ok


def test_far_cloud_is_flagged_then_lost_then_reinitialized():
    rng = np.random.default_rng(5)
    tr = make(lost_after=2)
    start = resample_chain(rope(0.0), 40)
    tr.reset(start)
    far = seen_cloud(rope(0.0), rng) + np.array([3.0, 0.0, 0.0])
    tr.update(far)
    assert not tr.quality.ok and "far" in tr.quality.reason and not tr.lost
    nodes = tr.update(far)
    assert tr.lost and tr.quality.lost
    assert np.array_equal(nodes, start)  # the last good estimate, not garbage
    # the rope is back where it was: the lost tracker finds it again from the cloud
    nodes = tr.update(seen_cloud(rope(0.0), rng))
    assert not tr.lost and tr.quality.ok
    assert chain_error(nodes, rope(0.0)) < 0.02


def test_a_lost_track_found_again_keeps_the_end_order_of_the_last_good_fit():
    rng = np.random.default_rng(6)
    tr = make(lost_after=2)
    start = resample_chain(rope(0.0), 40)
    tr.reset(start)
    good = tr.update(seen_cloud(rope(0.0), rng))
    assert tr.quality.ok
    # poor frames dragged the estimate round until its ends swapped, then the track was lost
    tr._state.nodes = good[::-1].copy()
    tr._state.lost = True
    nodes = tr.update(seen_cloud(rope(0.0), rng))
    assert not tr.lost
    assert np.linalg.norm(nodes - good, axis=1).mean() < 0.02  # node 0 at the good fit's node 0


def test_malformed_input_raises_clear_errors():
    tr = make()
    with pytest.raises(RuntimeError, match="initialize"):
        tr.update(np.zeros((10, 3)))
    with pytest.raises(ValueError, match="shape"):
        tr.reset(np.zeros((39, 3)))
    with pytest.raises(ValueError, match="NaN"):
        tr.reset(np.full((40, 3), np.nan))
    tr.reset(resample_chain(rope(0.0), 40))
    with pytest.raises(ValueError, match="shape"):
        tr.update(np.zeros((10, 2)))
    with pytest.raises(ValueError, match="numeric"):
        tr.update([["a", "b", "c"]])
    with pytest.raises(ValueError, match="mu"):
        ropecpd.Tracker(40, mu=1.0)


def test_initialize_returns_an_ordered_even_chain():
    rng = np.random.default_rng(6)
    tr = make()
    nodes = tr.initialize(seen_cloud(rope(0.3, 2000), rng))
    ref = resample_chain(rope(0.3), 40)
    err = min(np.linalg.norm(nodes - ref, axis=1).mean(), np.linalg.norm(nodes[::-1] - ref, axis=1).mean())
    assert err < 0.015
    true_length = np.linalg.norm(np.diff(rope(0.3), axis=0), axis=1).sum()
    assert math.isclose(tr.rest_length, true_length, rel_tol=0.05)


def test_lle_weights_reconstruct_each_node_from_its_neighbours():
    X = resample_chain(rope(0.5), 30)
    Lw = lle_weights(X, 2)
    assert np.allclose(Lw.sum(axis=1), 1.0)
    assert np.allclose(np.diag(Lw), 0.0)
    assert np.abs(Lw @ X - X)[2:-2].max() < 2e-3


def test_projection_restores_rest_spacing():
    X = resample_chain(rope(0.5), 30)
    rest = np.linalg.norm(np.diff(X, axis=0), axis=1)
    Z = X * 1.05 + np.random.default_rng(7).normal(0, 1e-3, X.shape)
    P = project_inextensible(Z, rest)
    assert np.abs(np.linalg.norm(np.diff(P, axis=0), axis=1) - rest).max() < 1e-8
    Q = project_inextensible(Z, rest, max_stretch=1.01)
    assert (np.linalg.norm(np.diff(Q, axis=0), axis=1) <= 1.01 * rest + 1e-8).all()


@pytest.mark.skipif(not (DATA / "realsense_rope").is_dir(), reason="../shared/data/realsense_rope is absent")
def test_real_depth_clouds_tracked_close_to_the_cloud():
    from scipy.spatial import cKDTree

    files = sorted((DATA / "realsense_rope").glob("frame_*.npz"))
    tr = ropecpd.Tracker(35, radius=0.005, camera=(0.0, 0.0, 0.0))
    tr.initialize(np.load(files[0])["points"])
    for f in files:
        P = np.load(f)["points"].astype(float)
        nodes = tr.update(P)
        assert tr.quality.ok, tr.quality.reason
        assert np.median(cKDTree(P).query(nodes)[0]) < 0.01


def test_tracker_estep_agrees_with_the_reference_estep():
    from ropecpd.estep import estep_dense
    from ropecpd.fast import Float32EStep

    rng = np.random.default_rng(8)
    X = resample_chain(rope(0.4), 40) - 0.3
    Y = seen_cloud(rope(0.45), rng) - 0.3
    y2 = (Y * Y).sum(1)
    estep = Float32EStep(Y, 0.1)
    for sigma2 in (1e-2, 1e-4, 2e-5):
        post = estep(X, sigma2)
        ref = estep_dense(X, Y, sigma2, 0.1)
        assert np.abs(post.P1 - ref.P1).max() <= 5e-4 * ref.P1.max()
        assert np.abs(post.PY - ref.PY).max() <= 5e-4 * np.abs(ref.PY).max()
        assert abs(post.yPy - ref.Pt1 @ y2) <= 5e-4 * (ref.Pt1 @ y2)
        assert abs(post.Np - ref.Np) <= 5e-4 * ref.Np


def test_tracker_estep_gives_hidden_nodes_no_share_of_the_points():
    # a prior of N / K on K seen nodes and 0 on the others is the mixture over the seen nodes only
    from ropecpd.estep import estep_dense
    from ropecpd.fast import Float32EStep

    rng = np.random.default_rng(9)
    X = resample_chain(rope(0.4), 40) - 0.3
    Y = seen_cloud(rope(0.45), rng) - 0.3
    seen = np.ones(40, dtype=bool)
    seen[10:18] = False
    prior = seen * (40 / seen.sum())
    post = Float32EStep(Y, 0.1, prior)(X, 1e-4)
    ref = estep_dense(X[seen], Y, 1e-4, 0.1)
    assert np.all(post.P1[~seen] <= 1e-20)
    assert np.abs(post.P1[seen] - ref.P1).max() <= 5e-4 * ref.P1.max()
    assert np.abs(post.PY[seen] - ref.PY).max() <= 5e-4 * np.abs(ref.PY).max()


def test_resample_to_length_restores_the_rest_length_evenly():
    from ropecpd.tracker import resample_to_length

    X = resample_chain(rope(0.5), 40)
    L = np.linalg.norm(np.diff(X, axis=0), axis=1).sum()
    short = resample_chain(X[1:-1], 40)  # the ends pulled in by a node spacing, as CPD leaves them
    Z = resample_to_length(short, 40, L)
    seg = np.linalg.norm(np.diff(Z, axis=0), axis=1)
    assert math.isclose(seg.sum(), L, rel_tol=0.01)
    assert seg.std() / seg.mean() < 0.02
    assert np.linalg.norm(Z[0] - X[0]) < 0.005 and np.linalg.norm(Z[-1] - X[-1]) < 0.005


def test_fast_motion_is_followed():
    # 6 cm per frame along the table plus bending: far beyond the rope's radius
    rng = np.random.default_rng(9)
    tr = make()
    tr.reset(resample_chain(rope(0.0), 40))
    for k, t in enumerate(np.linspace(0.0, 0.6, 10)):
        curve = rope(t) + np.array([0.06 * k, 0.03 * k, 0.0])
        nodes = tr.update(seen_cloud(curve, rng))
        assert tr.quality.ok, tr.quality.reason
        assert chain_error(nodes, curve) < 0.01


def test_an_anchored_node_follows_the_hand_and_the_rope_keeps_its_correspondence():
    # the rope is pulled along its own length: the cloud alone cannot tell (the shape is the same
    # curve, shifted along itself), the held node can
    rng = np.random.default_rng(5)
    s = np.linspace(0.0, 1.6, 800)
    line = np.column_stack([s, 0.05 * np.sin(4 * s), np.full(len(s), 0.02)])
    held = 20
    anchored, plain = make(), make()
    start = resample_chain(line[:400], 40)
    anchored.reset(start)
    plain.reset(start)
    for k in range(1, 16):
        part = line[8 * k : 8 * k + 400]  # the rope slid 1.6 cm along itself per frame
        truth = resample_chain(part, 40)
        cloud = seen_cloud(part, rng)
        a = anchored.update(cloud, anchors={held: truth[held]})
        p = plain.update(cloud)
    assert np.linalg.norm(a[held] - truth[held]) < 0.005
    err_a = np.linalg.norm(a - truth, axis=1).mean()
    err_p = np.linalg.norm(p - truth, axis=1).mean()
    assert err_a < 0.01 and err_a < 0.5 * err_p


def test_bad_anchors_raise_clear_errors():
    tr = make()
    tr.reset(resample_chain(rope(0.0), 40))
    cloud = seen_cloud(rope(0.0), np.random.default_rng(0))
    with pytest.raises(ValueError, match="node index"):
        tr.update(cloud, anchors={40: [0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match="finite"):
        tr.update(cloud, anchors={3: [np.nan, 0.0, 0.0]})


def test_a_rope_sliding_along_itself_is_followed_from_its_ends():
    # 8 cm a frame along its own length (a 10 Hz camera on a rope pulled at 0.8 m/s): the curve
    # looks the same except at the ends, which EM at a small sigma^2 does not follow alone
    rng = np.random.default_rng(11)
    s = np.linspace(0.0, 2.0, 1000)
    line = np.column_stack([s, 0.08 * np.sin(3 * s), np.full(len(s), 0.02)])
    errs = {}
    for cover in (True, False):
        tr = make(cover_cloud=cover)
        tr.reset(resample_chain(line[:400], 40))
        for k in range(1, 6):
            part = line[40 * k : 40 * k + 400]
            nodes = tr.update(seen_cloud(part, rng))
            assert tr.quality.ok, tr.quality.reason
        errs[cover] = chain_error(nodes, part)
    assert errs[True] < 0.01 and errs[True] < 0.5 * errs[False]


def test_cloud_span_ignores_outliers_beyond_an_end():
    from ropecpd.tracker import cloud_span

    rng = np.random.default_rng(12)
    curve = rope(0.3)
    X = resample_chain(curve, 40)
    Y = curve[::2] + rng.normal(0, 0.002, (200, 3))
    L = np.linalg.norm(np.diff(X, axis=0), axis=1).sum()
    a, b = cloud_span(X, Y, 0.01, 0.02)
    assert abs(a) < 0.01 and abs(b - L) < 0.01
    # a few stray points 10-12 cm past the last node, along its tangent
    t = (X[-1] - X[-2]) / np.linalg.norm(X[-1] - X[-2])
    stray = X[-1] + np.outer([0.10, 0.11, 0.12], t)
    a2, b2 = cloud_span(X, np.vstack([Y, stray]), 0.01, 0.02)
    assert abs(b2 - b) < 1e-9
    # the rope itself reaching 10 cm past the chain's end does count
    more = X[-1] + np.outer(np.linspace(0.0, 0.10, 30), t)
    _, b3 = cloud_span(X, np.vstack([Y, more]), 0.01, 0.02)
    assert abs(b3 - (L + 0.10)) < 0.01


def test_nodes_beyond_a_held_node_keep_their_place_when_the_hand_hides_the_rope_beside_it():
    # the rope is lifted 8 cm at node 20 by a hand that hides it (and an S-bend) 8 cm each side: the fit cuts
    # across the hidden arc, and walking the rest spacing along the fit from the held node would
    # shift every visible node beyond it; laid out from the visible end, they keep their place
    from ropecpd.tracker import anchored_resample

    rng = np.random.default_rng(13)
    s = np.linspace(0.0, 0.8, 1601)
    bump = np.exp(-(((s - 0.4) / 0.04) ** 2))
    wiggle = 0.03 * np.sin(2 * np.pi * (s - 0.4) / 0.08) * (np.abs(s - 0.4) < 0.08)  # an S under the hand
    curve = np.column_stack([s, 0.05 * np.sin(5 * s) + wiggle, 0.02 + 0.08 * bump])
    truth = resample_chain(curve, 41)
    spacing = np.linalg.norm(np.diff(curve, axis=0), axis=1).sum() / 40
    seen = np.abs(s - 0.4) > 0.08
    cloud = curve[seen][::4] + rng.normal(0, 0.002, (int(seen.sum() + 3) // 4, 3))
    # what EM leaves: the visible nodes on the cloud, the hidden ones on chords from the hand
    fit = truth.copy()
    w = np.linspace(0.0, 1.0, 6)[:, None]
    fit[20:26] = (1 - w) * truth[20] + w * truth[25]
    fit[15:21] = (1 - w) * truth[15] + w * truth[20]
    anchors = {20: truth[20]}
    plain = anchored_resample(fit, anchors, spacing)
    aware = anchored_resample(fit, anchors, spacing, cloud, 0.01)
    far = np.abs(np.arange(41) - 20) >= 8
    err_plain = np.linalg.norm(plain - truth, axis=1)[far].mean()
    err_aware = np.linalg.norm(aware - truth, axis=1)[far].mean()
    assert err_aware < 0.004 and err_aware < 0.5 * err_plain


def _table_camera(occluder: tuple[slice, slice] | None = None):
    """A 160 x 120 camera 1 m above a table at z = 0, looking straight down, and its depth image
    (the table; with ``occluder``, a slab 40 cm above the table over those rows and columns)."""
    from ropecpd.tracker import DepthImage

    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])  # optical z down, x along world x, y along -y
    T[:3, 3] = [0.0, 0.0, 1.0]
    depth = np.ones((120, 160))
    if occluder is not None:
        depth[occluder] = 0.6
    return DepthImage(depth, 100.0, 100.0, 79.5, 59.5, T)


def test_depth_image_tells_hidden_seen_and_out_of_view_points():
    view = _table_camera((slice(0, 120), slice(100, 160)))  # a slab over the image's right side
    pts = np.array([[-0.3, 0.0, 0.0], [0.4, 0.1, 0.0], [0.0, 0.0, 0.02], [3.0, 0.0, 0.0], [0.0, 0.0, 1.5]])
    front, inside = view.occlusion(pts)
    assert inside.tolist() == [True, True, True, False, False]
    assert front[0] == 0.0 and abs(front[1] - 0.4) < 1e-9 and front[2] == 0.0
    vis = view.visibility(pts, 0.02)
    assert vis.tolist() == [1.0, 0.0, 1.0, 0.0, 0.0]
    # the ramp: 1 up to the margin, 0 from twice the margin
    assert abs(view.visibility(np.array([[0.4, 0.1, 0.0]]), 0.3)[0] - (2.0 - 0.4 / 0.3)) < 1e-9
    # a pixel back-projected by perception lies on the image's own surface: seen
    from ropecpd.perception import depth_to_points

    cam_pts, _ = depth_to_points(view.depth, view.fx, view.fy, view.cx, view.cy)
    world = cam_pts @ view.camera_to_world[:3, :3].T + view.camera_to_world[:3, 3]
    assert np.abs(view.occlusion(world[::97])[0]).max() < 1e-9


def test_depth_image_and_visible_weights_reject_bad_input():
    from ropecpd.tracker import DepthImage

    with pytest.raises(ValueError, match="depth"):
        DepthImage(np.ones(5), 100.0, 100.0, 0.0, 0.0, np.eye(4))
    with pytest.raises(ValueError, match="fx"):
        DepthImage(np.ones((4, 4)), 0.0, 100.0, 0.0, 0.0, np.eye(4))
    with pytest.raises(ValueError, match="rigid"):
        DepthImage(np.ones((4, 4)), 100.0, 100.0, 0.0, 0.0, 2.0 * np.eye(4))
    with pytest.raises(ValueError, match="margin"):
        _table_camera().visibility(np.zeros((1, 3)), 0.0)
    tr = make()
    tr.reset(resample_chain(rope(0.0), 40))
    cloud = seen_cloud(rope(0.0), np.random.default_rng(0))
    with pytest.raises(ValueError, match=r"shape \(40,\)"):
        tr.update(cloud, visible=np.ones(39))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        tr.update(cloud, visible=np.full(40, 2.0))


def test_all_seen_is_the_same_as_no_visibility():
    rng = np.random.default_rng(21)
    a, b = make(), make()
    start = resample_chain(rope(0.0), 40)
    a.reset(start)
    b.reset(start)
    for t in np.linspace(0.0, 0.3, 5):
        cloud = seen_cloud(rope(t), rng)
        assert np.array_equal(a.update(cloud), b.update(cloud, visible=np.ones(40)))


def test_hidden_nodes_take_no_points_from_the_seen_rope():
    # the rope's last quarter lies in a hand's shadow, folded back beside the seen rope (what the
    # camera cannot tell); told which nodes are hidden, the tracker leaves the seen points to the
    # seen nodes, and the seen part stays put
    rng = np.random.default_rng(22)
    curve = rope(0.0)
    truth = resample_chain(curve, 40)
    hidden = np.arange(40) >= 30
    start = truth.copy()
    # the prediction of the hidden nodes: 3 cm beside the seen rope (where the hand dragged them)
    start[hidden] = truth[20:30][::-1] + [0.0, 0.03, 0.0]
    cloud = seen_cloud(curve, rng, hide=(0.75, 1.0), outliers=0.0)
    plain, aware = make(), make()
    plain.reset(start, 0.8)
    aware.reset(start, 0.8)
    p = plain.update(cloud)
    a = aware.update(cloud, visible=(~hidden).astype(float))
    err_p = np.linalg.norm(p - truth, axis=1)[:28].mean()
    err_a = np.linalg.norm(a - truth, axis=1)[:28].mean()
    assert err_a < 0.005 and err_a < 0.5 * err_p


def test_a_hidden_end_stays_put_unless_the_seen_rope_drags_it():
    from ropecpd.tracker import follow_hidden_ends

    spacing = 0.02
    previous = np.column_stack([spacing * np.arange(20), np.zeros(20), np.zeros(20)])
    hidden = np.arange(20) >= 12
    # the seen part moved 1 cm sideways: within the slack of nothing (a straight rope), so the
    # first hidden node is pulled onto the circle around its new neighbour, the rest follow
    fit = previous + [0.0, 0.01, 0.0]
    out = follow_hidden_ends(fit, previous, hidden, spacing)
    assert np.array_equal(out[:12], fit[:12])
    gaps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert np.all(gaps <= spacing + 1e-12)
    assert abs(gaps[11] - spacing) < 1e-12  # taut where it is pulled
    assert np.all(np.linalg.norm(out[12:] - previous[12:], axis=1) < 0.01)
    assert out[-1, 1] < out[12, 1]  # the pull fades along the hidden end
    # a seen part that moved towards the hidden end leaves it where it was (slack)
    back = previous.copy()
    back[:12] += [0.005, 0.0, 0.0]
    out2 = follow_hidden_ends(back, previous, hidden, spacing)
    assert np.array_equal(out2[12:], previous[12:])
    # a fixed (held) node ends the hidden run; a rope hidden end to end is left to the fit
    out3 = follow_hidden_ends(fit, previous, hidden, spacing, fixed={15: fit[15]})
    assert np.array_equal(out3[12:16], fit[12:16]) and not np.array_equal(out3[16:], fit[16:])
    assert np.array_equal(follow_hidden_ends(fit, previous, np.ones(20, bool), spacing), fit)


def test_a_stretch_hidden_inside_the_rope_stays_put_unless_the_seen_rope_drags_it():
    from ropecpd.tracker import follow_hidden_middles

    spacing = 0.02
    t = np.linspace(0.0, 2.0 * np.pi, 20)
    # a loop (nodes 5-14 hidden under an arm) between two seen tails
    previous = np.column_stack([0.05 * np.sin(t), 0.05 * (1 - np.cos(t)), np.zeros(20)])
    previous[:, 0] += spacing * np.arange(20) * 0.5
    hidden = (np.arange(20) >= 5) & (np.arange(20) < 15)
    # the fit pulled the hidden loop in towards the seen rope (the kernel follows the tails)
    fit = previous.copy()
    fit[hidden] = 0.5 * (previous[hidden] + previous[[4]])
    out = follow_hidden_middles(fit, previous, hidden, spacing)
    assert np.array_equal(out[~hidden], fit[~hidden])
    assert np.allclose(out[hidden], previous[hidden])  # nothing pulls it: it lies where it lay
    # a seen tail dragged away pulls the hidden run after it, no link longer than the spacing
    dragged = fit.copy()
    dragged[:5] += [-0.03, 0.0, 0.0]
    out2 = follow_hidden_middles(dragged, previous, hidden, spacing)
    gaps = np.linalg.norm(np.diff(out2, axis=0), axis=1)
    assert gaps[4] <= spacing + 1e-12 and np.linalg.norm(out2[5] - previous[5]) > 0.005
    assert np.allclose(out2[12:15], previous[12:15], atol=0.005)  # the far side barely moves
    # held (fixed) nodes are not hidden nodes, and ends are follow_hidden_ends' business
    out3 = follow_hidden_middles(fit, previous, hidden, spacing, fixed={9: fit[9]})
    assert np.array_equal(out3[9], fit[9]) and np.allclose(out3[[5, 14]], previous[[5, 14]])
    ends = np.arange(20) < 5
    assert np.array_equal(follow_hidden_middles(fit, previous, ends, spacing), fit)


def test_a_free_side_whose_end_is_seen_is_laid_out_from_that_end():
    # the fit zigzags where the hand hides the rope beside the held node, so it is longer there
    # than the rope: walking the rest spacing from the held node leaves every visible node short
    # of its place; knowing that the end is seen, the layout counts from the rope's visible end
    from ropecpd.tracker import anchored_resample

    rng = np.random.default_rng(23)
    s = np.linspace(0.0, 0.8, 1601)
    curve = np.column_stack([s, 0.05 * np.sin(5 * s), np.full(len(s), 0.02)])
    truth = resample_chain(curve, 41)
    spacing = np.linalg.norm(np.diff(curve, axis=0), axis=1).sum() / 40
    seen = s > 0.5
    cloud = curve[seen][::4] + rng.normal(0, 0.002, (int(seen.sum() + 3) // 4, 3))
    fit = truth.copy()
    fit[21:25, 1] += 0.04 * np.array([1, -1, 1, -1])  # the hidden arc beside the hand, zigzagging
    anchors = {20: truth[20]}
    hidden = np.zeros(41, bool)
    hidden[21:25] = True
    plain = anchored_resample(fit, anchors, spacing, cloud, 0.01)
    aware = anchored_resample(fit, anchors, spacing, cloud, 0.01, hidden)
    far = np.arange(41) >= 27
    err_plain = np.linalg.norm(plain - truth, axis=1)[far].mean()
    err_aware = np.linalg.norm(aware - truth, axis=1)[far].mean()
    assert err_aware < 0.004 and err_aware < 0.5 * err_plain


def test_fast_building_blocks_agree_with_their_references():
    from ropecpd.em import gaussian_kernel
    from ropecpd.tracker import _half_sq_distances, _self_kernel, resample_span

    rng = np.random.default_rng(24)
    X = resample_chain(rope(0.5), 40) - 0.4
    Y = X[rng.integers(0, 40, 300)] + rng.normal(0, 0.01, (300, 3))
    assert np.abs(_self_kernel(X, 0.3) - gaussian_kernel(X, X, 0.3)).max() < 1e-12
    ref = ((Y[None] - X[:, None]) ** 2).sum(-1)
    half = _half_sq_distances(X, Y)
    assert np.abs(-2.0 * half - ref).max() < 1e-6
    assert np.array_equal(half.argmax(axis=0), ref.argmin(axis=0))
    # resampled past both ends: on the end tangents, evenly spaced
    L = np.linalg.norm(np.diff(X, axis=0), axis=1).sum()
    out = resample_span(X, 41, -0.05, L + 0.1)
    assert np.allclose(np.linalg.norm(np.diff(out, axis=0), axis=1)[[0, -1]], (L + 0.1) / 40)
    t0 = (X[0] - X[2]) / np.linalg.norm(X[0] - X[2])
    assert np.allclose(out[0], X[0] + 0.05 * t0)


def test_end_inset_covers_the_cloud_from_half_a_spacing_inside():
    # a straight rope slid 5 cm along itself: the cloud's end lies 1 cm (half a spacing) past
    # where a rope of equal capsules, nodes at their centres, has its end node
    X = np.zeros((50, 3))
    X[:, 0] = np.linspace(0.0, 0.98, 50)
    rng = np.random.default_rng(0)
    x = rng.uniform(0.5, 1.04, 400)
    Y = np.column_stack([x, rng.normal(0.0, 0.002, 400), rng.normal(0.0, 0.002, 400)])
    ends = {}
    for inset in (0.0, 0.5):
        tr = ropecpd.Tracker(n_nodes=50, end_inset=inset)
        tr.reset(X)
        ends[inset] = tr.update(Y)[-1, 0]
    assert abs(ends[0.0] - 1.04) < 0.003  # end node at the visible end
    assert abs(ends[0.5] - 1.03) < 0.003  # half a spacing inside it
    with pytest.raises(ValueError):
        ropecpd.Tracker(n_nodes=50, end_inset=-0.5)


def test_initialize_with_end_inset_puts_the_end_nodes_inside_the_ropes_ends():
    # a rope of 40 equal pieces, nodes at their centres: the end nodes lie half a piece inside
    rng = np.random.default_rng(7)
    curve = rope(0.3, 2000)
    plain, inset = make(), make(end_inset=0.5)
    ends = plain.initialize(seen_cloud(curve, rng, outliers=0.0))
    nodes = inset.initialize(seen_cloud(curve, rng, outliers=0.0))
    if np.linalg.norm(nodes[0] - ends[0]) > np.linalg.norm(nodes[0] - ends[-1]):
        nodes = nodes[::-1]
    piece = plain.rest_length / 40  # the found rope's length in 40 pieces
    assert math.isclose(inset.rest_length, 39 * piece, rel_tol=0.01)
    for k in (0, -1):  # the end node lies half a piece inside the found end, along the rope
        assert abs(np.linalg.norm(nodes[k] - ends[k]) - 0.5 * piece) < 0.25 * piece
    # and the chain is the centres of the 40 pieces of the true rope
    s = np.linspace(0.0, 1.0, len(curve))
    centres = np.array([np.interp((np.arange(40) + 0.5) / 40, s, curve[:, i]) for i in range(3)]).T
    err = min(np.linalg.norm(c - centres, axis=1).mean() for c in (nodes, nodes[::-1]))
    assert err < 0.4 * piece


def test_a_still_rope_with_both_ends_hidden_does_not_slide_along_itself():
    # an arm hides both ends of a rope lying still (and a stretch of its middle): the cloud says
    # nothing about where along the rope the seen nodes are, and laying the chain out with both
    # ends moved equally walked it along the rope a little every frame; the seen nodes keep their
    # places along the rope instead
    rng = np.random.default_rng(23)
    curve = rope(0.3, 2000)
    start = resample_chain(curve, 40)
    s = np.linspace(0.0, 1.0, 40)
    hidden = (s < 0.15) | (s > 0.85) | ((s > 0.45) & (s < 0.6))
    tr = make()
    tr.reset(start)
    for _ in range(40):
        full = seen_cloud(curve, rng, outliers=0.0)
        u = np.repeat(np.linspace(0, 1, len(curve)), 2)
        keep = ((u >= 0.15) & (u <= 0.85)) & ~((u > 0.45) & (u < 0.6))
        nodes = tr.update(full[keep], visible=(~hidden).astype(float))
    assert np.linalg.norm(nodes - start, axis=1).mean() < 0.004


@pytest.mark.parametrize("lo, hi, bend", [(0.2, 0.8, 1.0), (0.3, 0.7, 1.0), (0.25, 0.75, 1.5)])
def test_a_still_rope_with_its_middle_hidden_keeps_the_hidden_stretch_where_it_lay(lo, hi, bend):
    # an arm over the rope hides a long stretch of its middle (a loop under the hand, both tails
    # seen): the kernel's fit of the seen tails pulled the hidden stretch in and gave its length
    # to the ends, which walked the chain along the rope frame by frame (8-23 cm in 40 frames);
    # the hidden stretch lies where it lay unless the seen rope drags it
    rng = np.random.default_rng(24)
    curve = rope(bend, 2000)
    start = resample_chain(curve, 40)
    s = np.linspace(0.0, 1.0, 40)
    hidden = (s > lo) & (s < hi)
    tr = make()
    tr.reset(start)
    u = np.repeat(np.linspace(0, 1, len(curve)), 2)
    for _ in range(40):
        full = seen_cloud(curve, rng, outliers=0.0)
        nodes = tr.update(full[~((u > lo) & (u < hi))], visible=(~hidden).astype(float))
    assert np.linalg.norm(nodes - start, axis=1).mean() < 0.015


def _held_side(hidden_poly: np.ndarray, seen: int, spacing: float) -> np.ndarray:
    """A fitted chain from a held node (node 0, at the origin) through ``hidden_poly`` (K, 3)
    (what EM left where the hand hides the rope) and then ``seen`` nodes along +x at the rest
    spacing from the hidden part's last point."""
    last = hidden_poly[-1]
    tail = last + spacing * np.arange(1, seen + 1)[:, None] * np.array([1.0, 0.0, 0.0])
    return np.vstack([np.zeros((1, 3)), hidden_poly, tail])


def test_a_seen_end_stays_on_the_rope_when_the_fit_is_short_where_the_hand_hides_the_rope():
    # the rope is bunched up under the hand: the fit cuts across it, and the free side, shorter
    # along the fit than the rope, has no piece of cloud long enough to lay it out from; walking
    # the rest spacing from the held node would carry the seen end node past the rope's end
    from ropecpd.tracker import anchored_resample

    spacing, n = 0.02, 21
    w = np.linspace(0.0, 1.0, 9)[1:, None]
    X = _held_side(w * np.array([0.05, 0.02, 0.0]), n - 9, spacing)  # 8 hidden nodes over 5.4 cm
    hidden = np.zeros(n, bool)
    hidden[:9] = True
    out = anchored_resample(X, {0: X[0]}, spacing, hidden=hidden)
    assert np.allclose(out[-1], X[-1])  # the end node at the fit's (seen) end
    gaps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert np.allclose(gaps[9:], spacing, atol=1e-9)  # the seen nodes at the rest spacing
    plain = anchored_resample(X, {0: X[0]}, spacing)  # without knowing what is hidden: walked
    assert np.linalg.norm(plain[-1] - X[-1]) > 5 * spacing


def test_hidden_nodes_beside_the_hand_keep_within_the_ropes_reach_where_the_fit_bulges():
    # where the hand hides the rope, nothing pins the fit, and it can bulge out to be longer
    # than the rope there; the hidden nodes are then drawn towards the straight line to the
    # first seen point until their path is as long as the rope
    from ropecpd.tracker import anchored_resample

    spacing, n = 0.02, 21
    t = np.linspace(0.0, 1.0, 16)[1:, None]
    bulge = np.column_stack([0.1 * t[:, 0], 0.2 * np.sin(np.pi * t[:, 0]), 0 * t[:, 0]])
    X = _held_side(bulge, n - 16, spacing)
    hidden = np.zeros(n, bool)
    hidden[:16] = True
    cloud = np.linspace(X[15], X[-1] + [0.01, 0, 0], 40)  # the seen rope, to its end 1 cm on
    out = anchored_resample(X, {0: X[0]}, spacing, cloud, 0.01, hidden)
    gaps = np.linalg.norm(np.diff(out, axis=0), axis=1)
    assert gaps.sum() <= (n - 1) * spacing * 1.001  # the side is no longer than the rope
    assert gaps.max() <= spacing * 1.05
    assert np.abs(out[1:16, 1]).max() < 0.75 * 0.2  # drawn in from the fit's bulge
    assert np.linalg.norm(out[-1] - cloud[-1]) < 0.25 * spacing  # the end node at the rope's end


def test_mend_lays_a_dragged_end_back_on_the_axis_from_the_seen_half_of_the_rope():
    from clouds import Sampling, seen_half_cloud

    t = np.linspace(0.0, 1.0, 400)
    C = np.stack([0.5 * t, 0.12 * np.sin(3.0 * t), np.full_like(t, 0.008)], axis=1)
    X = resample_chain(C, 50)
    sp = float(np.linalg.norm(np.diff(X, axis=0), axis=1).mean())
    eye = np.array([0.3, -0.4, 1.0])
    cloud = seen_half_cloud(
        C, eye, Sampling(noise=0.001, voxel=0.004, outliers=0.0), np.random.default_rng(5)
    )
    tr = ropecpd.Tracker(50, camera=tuple(eye), radius=0.008)
    T = X.copy()
    T[45:] = X[44] + np.outer(np.arange(1, 6) * sp, [0.0, 1.0, 0.0])
    tr.reset(T)
    Z, left = tr.mend(cloud)
    assert np.array_equal(tr.nodes, T)  # the tracker is left as it is
    assert np.array_equal(Z[:40], T[:40])
    # on the axis, not on the seen surface: within a third of a spacing of the true nodes
    assert np.linalg.norm(Z - X, axis=1).max() < sp / 3
    assert left < 0.02 * len(cloud)
    with pytest.raises(RuntimeError):
        ropecpd.Tracker(50).mend(cloud)


def _loop_curve(t: np.ndarray) -> np.ndarray:
    """(x, y) of a rope curled once round (a prolate cycloid over t in [-pi, pi]: it crosses
    itself where 0.3 t / pi = 0.12 sin t, at t = -+1.144)."""
    return np.stack([0.3 * t / np.pi - 0.12 * np.sin(t), 0.12 * np.cos(t)], axis=1)


def _loop_rope() -> tuple[np.ndarray, np.ndarray]:
    """The curled rope lying flat (radius 8 mm), its centreline (K, 3) and 50 nodes on it."""
    t = np.linspace(-np.pi, np.pi, 800)
    C = np.column_stack([_loop_curve(t), np.full_like(t, 0.008)])
    return C, resample_chain(C, 50)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_refit_pulls_a_stretch_left_behind_back_onto_the_rope_and_keeps_the_order(seed: int) -> None:
    # a strand carried over another drags the nodes under it a few centimetres along with it;
    # registered again from the estimate, started wide, the stretch comes back, each node on its
    # own part of the rope through the crossing
    from clouds import Sampling, seen_half_cloud

    C, X = _loop_rope()
    eye = np.array([0.2, -0.3, 1.0])
    cloud = seen_half_cloud(
        C, eye, Sampling(noise=0.001, voxel=0.004, outliers=0.0), np.random.default_rng(seed)
    )
    d = np.gradient(X, axis=0)
    side = np.stack([-d[:, 1], d[:, 0], np.zeros(50)], axis=1)
    side /= np.linalg.norm(side, axis=1, keepdims=True)
    bump = np.exp(-(((np.arange(50) - 30) / 3.0) ** 2))
    T = X + 0.035 * bump[:, None] * side  # nodes 26-34 up to 3.5 cm off to one side
    tr = ropecpd.Tracker(50, camera=tuple(eye), radius=0.008)
    tr.reset(T)
    Z = tr.refit(cloud)
    assert np.array_equal(tr.nodes, T)  # the tracker is left as it is
    err = np.linalg.norm(Z - X, axis=1)
    assert err.max() < 0.012 and err.mean() < 0.005  # the stretch back, nodes where they belong
    sp = float(np.linalg.norm(np.diff(X, axis=0), axis=1).mean())
    gaps = np.linalg.norm(np.diff(Z, axis=0), axis=1)  # even along the curve (chords cut the curl)
    assert np.abs(gaps - sp).max() < 0.2 * sp and abs(gaps.sum() - 49 * sp) < 0.05 * 49 * sp


def test_refit_needs_an_estimate_and_a_cloud() -> None:
    C, X = _loop_rope()
    with pytest.raises(RuntimeError):
        ropecpd.Tracker(50).refit(C)
    tr = ropecpd.Tracker(50)
    tr.reset(X)
    with pytest.raises(ValueError, match="too few finite points"):
        tr.refit(np.full((30, 3), np.nan))
    with pytest.raises(ValueError, match="shape"):
        tr.refit(np.zeros((30, 2)))
    huge = np.repeat(C, 100, axis=0) + np.random.default_rng(0).normal(0.0, 0.001, (80_000, 3))
    assert np.linalg.norm(tr.refit(huge) - X, axis=1).max() < 0.02  # downsampled, still on the rope
