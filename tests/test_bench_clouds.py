"""The benchmarks' cloud synthesis (bench/clouds.py) and crossing motions (bench/crossings.py)."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))

import clouds  # noqa: E402
import crossings  # noqa: E402

R = 0.008


def straight(n: int = 201, length: float = 1.0, z: float = 0.0, axis: int = 0) -> np.ndarray:
    C = np.zeros((n, 3))
    C[:, axis] = np.linspace(-0.5 * length, 0.5 * length, n)
    C[:, 2] = z
    return C


def above(h: float = 1.0, width: int = 640, height: int = 480) -> clouds.Camera:
    return clouds.Camera.look_at(np.array([0.0, 0.0, h]), np.zeros(3), width, height, math.radians(70))


def test_render_sees_the_tube_top_at_its_distance_minus_the_radius():
    cam = above(1.0)
    r = clouds.render_depth(straight(), R, cam)
    assert np.nanmin(r.depth) == pytest.approx(1.0 - R, abs=2e-4)
    # the tube spans about 2 r f / z pixels across
    col = np.isfinite(r.depth[:, cam.width // 2]).sum()
    assert abs(col - 2 * R * cam.fx / 1.0) <= 2


def test_render_hides_the_lower_strand_where_the_upper_crosses_it():
    cam = above(1.0)
    low = straight(axis=1, z=0.0)
    high = straight(axis=0, z=3 * R)
    both = np.concatenate([high, high[-1:] + [[0.0, 0.5, 0.0]], low[::-1]])  # one polyline, far joint
    r = clouds.render_depth(both, R, cam)
    uv, _ = cam.project(np.zeros((1, 3)))
    u, v = np.rint(uv[0]).astype(int)
    assert r.depth[v, u] == pytest.approx(1.0 - 4 * R, abs=5e-4)


def test_depth_cloud_points_lie_on_the_seen_half_of_the_surface():
    cam = above(1.0)
    C = straight()
    r = clouds.render_depth(C, R, cam)
    P = clouds.depth_cloud(
        r,
        cam,
        clouds.DepthNoise(a=0.0, b=0.0, dropout=0.0, grazing=0.0, quantum=0.0),
        np.random.default_rng(0),
    )
    body = np.abs(P[:, 0]) < 0.49  # not the end caps
    dist = np.linalg.norm(P[body, 1:], axis=1)  # to the x axis
    assert np.abs(dist - R).max() < 1e-6
    assert (P[:, 2] > -1e-6).all()  # all on the camera's side
    # pixels fall uniformly across the projected width: mean height pi / 4 r (less the perspective)
    assert P[:, 2].mean() == pytest.approx(math.pi / 4 * R, rel=0.1)


def test_depth_cloud_drops_the_hidden_piece_of_the_rope():
    cam = above(1.0)
    C = straight()
    r = clouds.render_depth(C, R, cam)
    noise = clouds.DepthNoise(a=0.0, b=0.0, dropout=0.0, grazing=0.0, quantum=0.0)
    P = clouds.depth_cloud(r, cam, noise, np.random.default_rng(0), hidden=(0.375, 0.625))
    assert not ((P[:, 0] > -0.12) & (P[:, 0] < 0.12)).any()
    assert ((P[:, 0] > 0.13) & (P[:, 0] < 0.5)).any()


def test_sphere_in_front_hides_the_rope_behind_it_in_both_renderings():
    cam = above(1.0)
    C = straight()
    centre = clouds.sphere_over(C, cam.eye, 0.5, 0.06, R)
    r = clouds.render_depth(C, R, cam, spheres=((centre, 0.06),))
    cols = np.nonzero(np.isfinite(r.depth).any(axis=0))[0]
    assert cam.width // 2 not in cols
    P = clouds.seen_half_cloud(
        C, cam.eye, clouds.Sampling(outliers=0.0), np.random.default_rng(0), sphere=(centre, 0.06)
    )
    assert not (np.abs(P[:, 0]) < 0.03).any()


def test_seen_half_samples_face_the_camera_and_outliers_take_their_share():
    C = straight()
    eye = np.array([0.0, -1.0, 1.0])
    s = clouds.Sampling(noise=0.0, voxel=0.002, outliers=0.1)
    P = clouds.seen_half_cloud(C, eye, s, np.random.default_rng(1))
    near = np.linalg.norm(P[:, 1:], axis=1) < R + 1e-6
    assert near.mean() == pytest.approx(0.9, abs=0.02)
    view = eye[1:] / np.linalg.norm(eye[1:])
    assert (P[near, 1:] @ view > -1e-9).all()


def test_drawn_depth_camera_keeps_the_whole_clip_in_view():
    rng = np.random.default_rng(3)
    pts = np.random.default_rng(4).uniform([-0.5, -0.3, 0.0], [0.5, 0.3, 0.6], size=(200, 3))
    for _ in range(5):
        cam = clouds.draw_depth_camera(rng, pts)
        assert cam.in_view(pts)
        assert np.linalg.norm(pts - cam.eye, axis=1).min() >= 0.4


def test_lift_puts_the_strand_of_higher_priority_a_diameter_over_the_other_and_never_through():
    s = np.linspace(0.0, 1.0, crossings.FINE)
    theta = math.radians(320) * crossings._plateau(s, 0.3, 0.7, 0.02)  # a loop closed by its tails
    xy = crossings._curve(theta, s)
    (cr,) = crossings.plan_crossings(xy, s)
    sa, sb = crossings._crossing_s(cr, s)
    for p in (s, -s):  # the later strand on top, then the earlier one
        C = np.column_stack([xy, crossings.lift(xy, s, p, R)])
        za, zb = np.interp(sa, s, C[:, 2]), np.interp(sb, s, C[:, 2])
        assert (zb - za if p[-1] > 0 else za - zb) >= 2 * R
        assert crossings.min_clearance(C, s, R) >= 2 * R - 5e-4
        assert C[:, 2].min() == pytest.approx(R)  # the rest lies on the table


def test_motion_into_a_shape_is_slow_and_keeps_the_rope_length():
    seq, _ = crossings.draw_sequence("V", np.random.default_rng(7))
    nodes = seq.nodes(50)
    assert np.linalg.norm(np.diff(nodes, axis=0), axis=2).max() <= 0.03 + 1e-9
    plan = np.linalg.norm(np.diff(seq.centre[..., :2], axis=1), axis=2).sum(axis=1)
    assert np.allclose(plan, 1.0, atol=1e-6)
    # from nearly straight: the first frame's ends are nearly a rope length apart
    assert np.linalg.norm(nodes[0, 0] - nodes[0, -1]) > 0.95
