"""ropecpd.perception: back-projection, frames, HSV segmentation, voxel grids, outlier removal."""

from __future__ import annotations

import colorsys

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ropecpd import perception as P

FX, FY, CX, CY = 300.0, 310.0, 159.5, 119.5


def _tube(n: int, rng: np.random.Generator, radius: float = 0.008) -> np.ndarray:
    """n points on the surface of a 1 m tube bent into a half circle, metres."""
    s = rng.uniform(0.0, 1.0, n)
    phi = rng.uniform(0.0, 2.0 * np.pi, n)
    r0 = 1.0 / np.pi
    centre = np.column_stack([r0 * np.cos(np.pi * s), r0 * np.sin(np.pi * s), np.zeros(n)])
    normal = np.column_stack([np.cos(np.pi * s), np.sin(np.pi * s), np.zeros(n)])
    up = np.array([0.0, 0.0, 1.0])
    return centre + radius * (np.cos(phi)[:, None] * normal + np.sin(phi)[:, None] * up)


def _far_from(cloud: np.ndarray, candidates: np.ndarray, distance: float) -> np.ndarray:
    """The candidates at least ``distance`` from every point of the cloud."""
    d = np.linalg.norm(candidates[:, None] - cloud[None], axis=-1).min(axis=1)
    return candidates[d >= distance]


def test_depth_to_points_inverts_the_pinhole_projection() -> None:
    rng = np.random.default_rng(0)
    depth = rng.uniform(0.5, 2.0, (240, 320))
    points, colours = P.depth_to_points(depth, FX, FY, CX, CY)
    assert colours is None
    assert points.shape == (240 * 320, 3)
    rows, cols = np.divmod(np.arange(240 * 320), 320)
    u = FX * points[:, 0] / points[:, 2] + CX
    v = FY * points[:, 1] / points[:, 2] + CY
    np.testing.assert_allclose(u, cols, atol=1e-9)
    np.testing.assert_allclose(v, rows, atol=1e-9)
    np.testing.assert_allclose(points[:, 2], depth.ravel())


def test_depth_to_points_drops_invalid_pixels_and_keeps_colours_aligned() -> None:
    depth = np.full((4, 5), 1.0)
    depth[0, 0] = np.nan
    depth[1, 2] = 0.0
    depth[3, 4] = np.inf
    depth[2, 1] = 5.0
    rgb = np.zeros((4, 5, 3), dtype=np.uint8)
    rgb[..., 0] = np.arange(20).reshape(4, 5)
    points, colours = P.depth_to_points(depth, FX, FY, 2.0, 1.5, rgb=rgb, max_depth=4.0)
    assert points.shape == (16, 3)
    assert colours is not None and colours.shape == (16, 3)
    expected = [i for i in range(20) if i not in (0, 7, 19, 11)]
    assert colours[:, 0].tolist() == expected


@pytest.mark.parametrize(
    "args",
    [
        (np.ones((4,)), FX, FY, CX, CY),
        (np.ones((0, 3)), FX, FY, CX, CY),
        (np.ones((4, 4)), -1.0, FY, CX, CY),
        (np.ones((4, 4)), FX, FY, np.nan, CY),
    ],
)
def test_depth_to_points_rejects_bad_input(args: tuple) -> None:
    with pytest.raises(ValueError):
        P.depth_to_points(*args)


def test_depth_to_points_rejects_misaligned_colours() -> None:
    with pytest.raises(ValueError, match="rgb"):
        P.depth_to_points(np.ones((4, 4)), FX, FY, CX, CY, rgb=np.zeros((4, 5, 3), np.uint8))


def test_depth_buffer_to_metric_inverts_the_opengl_depth_buffer() -> None:
    near, far = 0.1, 3.0
    z = np.linspace(near, far, 50).reshape(5, 10)
    buffer = far * (z - near) / (z * (far - near))
    np.testing.assert_allclose(P.depth_buffer_to_metric(buffer, near, far), z, rtol=1e-12)
    ends = P.depth_buffer_to_metric(np.array([[0.0, 1.0]]), near, far)
    np.testing.assert_allclose(ends, [[near, far]])
    with pytest.raises(ValueError, match="far"):
        P.depth_buffer_to_metric(buffer, 2.0, 1.0)
    with pytest.raises(ValueError, match="NaN"):
        P.depth_buffer_to_metric(np.array([[np.nan]]), near, far)


def test_transform_points_applies_rotation_then_translation() -> None:
    rng = np.random.default_rng(1)
    pts = rng.normal(size=(100, 3))
    rot = Rotation.random(random_state=2)
    t = np.eye(4)
    t[:3, :3] = rot.as_matrix()
    t[:3, 3] = [0.1, -0.2, 1.5]
    np.testing.assert_allclose(P.transform_points(pts, t), rot.apply(pts) + t[:3, 3], atol=1e-12)
    assert P.transform_points(np.zeros((0, 3)), t).shape == (0, 3)
    bad = t.copy()
    bad[3, 0] = 1.0
    with pytest.raises(ValueError, match="last row"):
        P.transform_points(pts, bad)
    with pytest.raises(ValueError, match=r"\(M, 3\)"):
        P.transform_points(pts[:, :2], t)
    pts[3, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        P.transform_points(pts, t)


def test_rgb_to_hsv_matches_colorsys() -> None:
    rng = np.random.default_rng(3)
    rgb = rng.integers(0, 256, (500, 3), dtype=np.uint8)
    rgb[:5] = [[0, 0, 0], [255, 255, 255], [128, 128, 128], [255, 0, 0], [0, 0, 255]]
    hsv = P.rgb_to_hsv(rgb)
    for c, (h, s, v) in zip(rgb, hsv, strict=True):
        eh, es, ev = colorsys.rgb_to_hsv(*(c / 255.0))
        assert s == pytest.approx(es, abs=1e-12)
        assert v == pytest.approx(ev, abs=1e-12)
        if es > 0:
            assert min(abs(h - 360.0 * eh), 360.0 - abs(h - 360.0 * eh)) < 1e-9


def test_hsv_mask_wraps_hue_through_zero_for_red() -> None:
    colours = np.array(
        [
            [220, 20, 60],  # crimson, hue ~348
            [220, 60, 20],  # orange-red, hue ~12
            [200, 0, 0],  # pure red, hue 0
            [20, 220, 60],  # green
            [200, 170, 170],  # pale pink: red hue, low saturation
            [40, 5, 5],  # very dark red
            [255, 255, 255],  # white
        ],
        dtype=np.uint8,
    )
    mask = P.hsv_mask(colours, hue=(340.0, 20.0), saturation=(0.5, 1.0), value=(0.2, 1.0))
    assert mask.tolist() == [True, True, True, False, False, False, False]
    # the same box without wrap-around selects only the green
    green = P.hsv_mask(colours, hue=(100.0, 160.0), saturation=(0.5, 1.0), value=(0.2, 1.0))
    assert green.tolist() == [False, False, False, True, False, False, False]
    # images keep their shape
    assert P.hsv_mask(colours.reshape(7, 1, 3), (340.0, 20.0)).shape == (7, 1)
    with pytest.raises(ValueError, match="hue"):
        P.hsv_mask(colours, hue=(-10.0, 20.0))


def test_voxel_downsample_replaces_each_voxel_by_its_centroid() -> None:
    pts = np.array(
        [[0.01, 0.01, 0.01], [0.03, 0.03, 0.03], [0.11, 0.0, 0.0], [0.19, 0.09, 0.0], [-0.05, 0.0, 0.0]]
    )
    colours = np.array([[0, 0, 0], [100, 50, 10], [10, 10, 10], [30, 30, 30], [7, 7, 7]], dtype=np.uint8)
    out, out_colours = P.voxel_downsample(pts, 0.1, colours=colours)
    assert out.shape == (3, 3)
    expected = {
        (0.02, 0.02, 0.02),
        (0.15, 0.045, 0.0),
        (-0.05, 0.0, 0.0),
    }
    assert {tuple(np.round(p, 6)) for p in out} == expected
    assert out_colours is not None
    row = int(np.argmin(np.linalg.norm(out - [0.02, 0.02, 0.02], axis=1)))
    assert out_colours[row].tolist() == [50, 25, 5]


def test_voxel_downsample_does_not_depend_on_point_order() -> None:
    rng = np.random.default_rng(4)
    pts = _tube(3000, rng)
    a, _ = P.voxel_downsample(pts, 0.01)
    b, _ = P.voxel_downsample(pts[rng.permutation(len(pts))], 0.01)
    np.testing.assert_allclose(a, b, atol=1e-12)
    # every point of the input has a centroid within a voxel diagonal
    d = np.linalg.norm(pts[:, None] - a[None], axis=-1).min(axis=1)
    assert d.max() <= 0.01 * np.sqrt(3)


@pytest.mark.parametrize("target", [50, 200, 800])
def test_voxel_downsample_to_count_reaches_the_target(target: int) -> None:
    rng = np.random.default_rng(5)
    pts = _tube(20000, rng)
    out, colours, size = P.voxel_downsample_to_count(pts, target)
    assert colours is None
    assert abs(len(out) - target) <= 0.05 * target
    assert size > 0
    again, _ = P.voxel_downsample(pts, size)
    np.testing.assert_allclose(out, again)


def test_voxel_downsample_to_count_leaves_small_clouds_alone() -> None:
    pts = np.random.default_rng(6).normal(size=(150, 3))
    out, _, size = P.voxel_downsample_to_count(pts, 200)
    assert size == 0.0
    np.testing.assert_array_equal(out, pts)


def test_voxel_functions_reject_bad_clouds() -> None:
    with pytest.raises(ValueError, match="empty"):
        P.voxel_downsample(np.zeros((0, 3)), 0.01)
    with pytest.raises(ValueError, match="NaN"):
        P.voxel_downsample_to_count(np.array([[0.0, np.nan, 0.0]] * 300), 200)
    with pytest.raises(ValueError, match="voxel_size"):
        P.voxel_downsample(np.zeros((5, 3)), 0.0)
    with pytest.raises(ValueError, match="target"):
        P.voxel_downsample_to_count(np.zeros((5, 3)), 0)


def _rope_and_outliers(seed: int, gap: float, count: int) -> np.ndarray:
    """2000 points on a tube, then ``count`` points at least ``gap`` from all of them."""
    rng = np.random.default_rng(seed)
    rope = _tube(2000, rng)
    outliers = _far_from(rope, rng.uniform(-1.0, 1.0, (80, 3)), gap)[:count]
    assert len(outliers) == count
    return np.vstack([rope, outliers])


def test_statistical_outlier_mask_flags_isolated_points() -> None:
    pts = _rope_and_outliers(7, 0.2, 20)
    keep = P.statistical_outlier_mask(pts, k=16, std_ratio=1.0)
    assert keep[:2000].mean() > 0.97
    assert not keep[2000:].any()


def test_radius_outlier_mask_flags_points_without_neighbours() -> None:
    pts = _rope_and_outliers(8, 0.1, 40)
    keep = P.radius_outlier_mask(pts, radius=0.02, min_neighbors=5)
    assert keep[:2000].all()
    assert not keep[2000:].any()
    with pytest.raises(ValueError, match="radius"):
        P.radius_outlier_mask(pts, radius=-1.0)
    with pytest.raises(ValueError, match="at least 2"):
        P.statistical_outlier_mask(pts[:1])


def test_cross_section_spread_is_the_tubes_thickness_per_dimension() -> None:
    rng = np.random.default_rng(11)
    s = np.linspace(0.0, 1.0, 400)
    axis = np.stack([0.8 * s, 0.1 * np.sin(6 * s), np.zeros_like(s)], 1)
    nodes = axis[:: len(axis) // 49][:50]
    for r in (0.004, 0.012):
        theta = rng.uniform(0.0, np.pi, len(axis))  # the seen half of the tube, points at distance r
        n = np.stack([np.zeros_like(s), np.cos(theta), np.sin(theta)], 1)
        tube = axis + r * n
        far = rng.uniform(-1.0, 1.0, (40, 3))  # outliers: left out with the farthest tenth
        spread = P.cross_section_spread(nodes, np.vstack([tube, far]))
        assert np.sqrt(3 * spread) == pytest.approx(r, rel=0.1)
    with pytest.raises(ValueError, match="nodes"):
        P.cross_section_spread(nodes[:1], tube)
    with pytest.raises(ValueError, match="NaN"):
        P.cross_section_spread(nodes, np.full((5, 3), np.nan))


def _seen_half(
    axis: np.ndarray, eye: np.ndarray, r: float, noise: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """A depth camera's cloud of a tube of radius r round ``axis`` (K, 3) seen from ``eye``: the
    near half, even in its projected width, noise along the line of sight; and the chain a
    tracker not told the camera fits to it (on the seen surface's centroid)."""
    T = np.gradient(axis, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    V = eye - axis
    V -= np.einsum("nd,nd->n", V, T)[:, None] * T
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    B = np.cross(T, V)
    u = rng.uniform(-1.0, 1.0, len(axis))
    cloud = axis + r * (u[:, None] * B + np.sqrt(1 - u * u)[:, None] * V)
    ray = (cloud - eye) / np.linalg.norm(cloud - eye, axis=1, keepdims=True)
    cloud += rng.normal(0.0, noise, (len(cloud), 1)) * ray
    pick = np.linspace(0, len(axis) - 1, 50).round().astype(int)
    return cloud, axis[pick] + np.pi / 4 * r * V[pick]


def test_seen_radius_reads_the_radius_off_the_seen_width_whatever_the_depth_noise() -> None:
    rng = np.random.default_rng(12)
    s = np.linspace(0.0, 1.0, 2000)
    axis = np.stack([0.8 * s, 0.15 * np.sin(5 * s), np.zeros_like(s)], 1)
    eye = np.array([0.3, -0.2, 1.0])
    for r, noise in ((0.005, 0.001), (0.012, 0.004)):
        cloud, nodes = _seen_half(axis, eye, r, noise, rng)
        assert P.seen_radius(nodes, cloud, eye) == pytest.approx(r, rel=0.15)
    with pytest.raises(ValueError, match="camera"):
        P.seen_radius(nodes, cloud, [0.0, np.nan, 1.0])


def _angle(a: np.ndarray, b: np.ndarray) -> float:
    return float(np.degrees(np.arccos(np.clip(a @ b / np.linalg.norm(a) / np.linalg.norm(b), -1.0, 1.0))))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_seen_camera_finds_the_side_a_camera_saw_the_rope_from(seed: int) -> None:
    rng = np.random.default_rng([21, seed])
    s = np.linspace(0.0, 1.0, 1500)
    axis = np.stack([0.7 * s, 0.2 * np.sin(4 * s + seed), 0.05 * np.cos(3 * s)], 1)
    elevation, azimuth = np.radians(rng.uniform(35, 90)), rng.uniform(0, 2 * np.pi)
    eye = axis.mean(axis=0) + rng.uniform(0.8, 1.6) * np.array(
        [np.cos(elevation) * np.cos(azimuth), np.cos(elevation) * np.sin(azimuth), np.sin(elevation)]
    )
    frames = [_seen_half(axis, eye, 0.008, 0.002, rng) for _ in range(3)]
    found = P.seen_camera([(nodes, cloud) for cloud, nodes in frames])
    assert found is not None and found[2]  # bent enough to say where along the rope
    centre = axis.mean(axis=0)
    assert _angle(found[0] - centre, eye - centre) < 12.0
    # a camera on the far side explains the clouds the other way round; one square to the view, not at all
    cloud, nodes = frames[0]
    view = (eye - centre) / np.linalg.norm(eye - centre)
    square = np.cross(view, [1.0, 0.0, 0.0])
    score = P.view_scores(nodes, cloud, directions=np.stack([view, -view, square]))
    assert score[0] < -0.3 and score[1] == pytest.approx(-score[0]) and abs(score[2]) < 0.5 * abs(score[0])


def test_seen_camera_says_nothing_where_the_cloud_fills_the_tube() -> None:
    rng = np.random.default_rng(22)
    s = np.linspace(0.0, 1.0, 1500)
    axis = np.stack([0.7 * s, 0.2 * np.sin(4 * s), np.zeros_like(s)], 1)
    nodes = axis[np.linspace(0, len(s) - 1, 50).round().astype(int)]
    # points all round the tube and through it: no side is seen
    d = rng.normal(size=(len(s), 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    cloud = axis + 0.008 * rng.uniform(0, 1, (len(s), 1)) ** (1 / 3) * d
    assert P.seen_camera([(nodes, cloud)]) is None
    assert P.seen_camera([]) is None
    assert P.seen_camera([(nodes, cloud[:3])]) is None  # too few points across the rope
    with pytest.raises(ValueError, match="either"):
        P.view_scores(nodes, cloud)


def test_a_tracker_not_told_the_camera_finds_it_and_tracks_the_axis_not_the_seen_surface() -> None:
    import ropecpd
    from ropecpd.initialize import polyline_distance

    rng = np.random.default_rng(23)
    s = np.linspace(0.0, 1.0, 1500)
    pick = np.linspace(0, len(s) - 1, 50).round().astype(int)
    eye = np.array([0.9, -0.6, 0.9])  # oblique: 45 degrees up, off to one side
    r = 0.01
    axes = [np.stack([0.7 * s, 0.2 * np.sin(4 * s + 0.02 * k), 0.05 * np.cos(3 * s)], 1) for k in range(24)]
    clouds = [_seen_half(axis, eye, r, 0.002, rng)[0] for axis in axes]
    error = {}
    for find in (True, False):
        tracker = ropecpd.Tracker(50, find_camera=find)
        tracker.reset(axes[0][pick])
        out = [tracker.update(cloud) for cloud in clouds]
        # how far off the axis (along it the chain may slide on a tube with no ends to see)
        late = zip(out[-6:], axes[-6:], strict=True)
        error[find] = np.mean([polyline_distance(X, a).mean() for X, a in late])
        if find:
            centre = axes[-1].mean(axis=0)
            assert tracker.camera is not None and _angle(tracker.camera - centre, eye - centre) < 12.0
            # the radius, read off the clouds once the camera is known
            assert tracker.radius == pytest.approx(r, rel=0.25)
        else:
            assert tracker.camera is None
    # the seen surface's centroid lies pi / 4 r off the axis; found, the camera takes most of it away
    assert error[False] > 0.6 * r
    assert error[True] < 0.25 * error[False]


def test_seen_camera_on_a_straight_rope_puts_the_camera_square_to_it_on_the_seen_side() -> None:
    rng = np.random.default_rng(24)
    s = np.linspace(0.0, 1.0, 1500)
    axis = np.stack([0.7 * s, np.zeros_like(s), np.zeros_like(s)], 1)
    eye = np.array([0.9, -0.5, 0.8])  # ahead along the rope, to one side, above
    frames = [_seen_half(axis, eye, 0.008, 0.002, rng) for _ in range(3)]
    found = P.seen_camera([(nodes, cloud) for cloud, nodes in frames])
    assert found is not None and not found[2]
    look = found[0] - axis.mean(axis=0)
    assert abs(look[0]) < 1e-6 * np.linalg.norm(look)  # square to the rope
    assert _angle(look, np.array([0.0, -0.5, 0.8])) < 12.0  # the side it was seen from
