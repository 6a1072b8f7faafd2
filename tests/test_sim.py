"""The simulated cell (app/sim): kinematics, grasping, the camera, execution, determinism."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial import cKDTree
from scipy.spatial.transform import Rotation

from app.cell import Cell, Waypoint
from app.sim import SimCell
from app.sim.cell import arm_base
from app.sim.kinematics import HOME, PandaKinematics
from app.sim.shapes import SHAPES, rope_centreline


@pytest.fixture(scope="module")
def cell() -> SimCell:
    c = SimCell(seed=3, shape="s")
    yield c
    c.close()


def _down(arm_cell: SimCell, arm: str) -> np.ndarray:
    """The arm's home tool rotation: pointing straight down."""
    return arm_cell.kinematics(arm).fk(HOME)[1]


def _reachable_targets(kin: PandaKinematics, n: int, seed: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """Poses over the table that some joint configuration reaches: tool below 0.5 m, above the
    table top, pointing downwards."""
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < n:
        p, r = kin.fk(rng.uniform(kin.lower, kin.upper))
        if abs(p[0]) < 0.6 and abs(p[1]) < 0.42 and 0.005 < p[2] < 0.5 and r[2, 2] < -0.5:
            out.append((p, r))
    return out


# --------------------------------------------------------------------------- kinematics
def test_pinocchio_fk_matches_the_simulated_arm(cell: SimCell) -> None:
    kin = cell.kinematics("left")
    rng = np.random.default_rng(0)
    for _ in range(10):
        q = rng.uniform(kin.lower, kin.upper)
        cell.teleport("left", q)
        pose = cell.pose("left")  # read back from the physics engine
        p, r = kin.fk(q)
        np.testing.assert_allclose(p, pose.position, atol=1e-6)
        np.testing.assert_allclose(r, pose.rotation, atol=1e-6)
    cell.reset(3, "s")


def test_ik_then_fk_returns_the_target_within_1mm_and_half_a_degree() -> None:
    kin = PandaKinematics(arm_base(0.5))
    targets = _reachable_targets(kin, 150, seed=1)
    solved = 0
    for p, r in targets:
        res = kin.ik(p, r)
        if not res.success:
            continue
        solved += 1
        assert np.all(res.q >= kin.lower - 1e-12) and np.all(res.q <= kin.upper + 1e-12)
        p2, r2 = kin.fk(res.q)
        assert np.linalg.norm(p2 - p) <= 1e-3
        assert np.degrees(Rotation.from_matrix(r2.T @ r).magnitude()) <= 0.5
    assert solved >= 0.95 * len(targets)


def test_ik_reports_failure_on_an_unreachable_target() -> None:
    kin = PandaKinematics(arm_base(0.5))
    res = kin.ik(np.array([1.5, 0.5, 0.2]), np.eye(3))
    assert not res.success
    assert res.position_error > 0.1
    with pytest.raises(ValueError, match="rotation"):
        kin.ik(np.zeros(3), np.diag([1.0, 1.0, -1.0]))


# --------------------------------------------------------------------------- shapes
@pytest.mark.parametrize("shape", SHAPES)
def test_rope_shapes_fit_the_workspace_evenly_spaced_without_crossing(shape: str) -> None:
    for seed in range(3):
        xy = rope_centreline(shape, np.random.default_rng(seed))
        assert xy.shape == (50, 2)
        assert xy[:, 0].min() >= -0.48 and xy[:, 0].max() <= 0.48
        assert xy[:, 1].min() >= -0.27 and xy[:, 1].max() <= 0.27
        spacing = np.linalg.norm(np.diff(xy, axis=0), axis=1)
        assert spacing.max() <= 0.0201 and spacing.min() > 0.017
        d = np.linalg.norm(xy[:, None] - xy[None], axis=-1)
        far = np.abs(np.subtract.outer(np.arange(50), np.arange(50))) > 3
        assert d[far].min() >= 0.03
        if shape == "straight":
            assert np.linalg.norm(xy[-1] - xy[0]) == pytest.approx(0.98, abs=1e-3)
        else:
            assert np.linalg.norm(xy[-1] - xy[0]) < 0.97


def test_reset_lays_the_rope_flat_on_the_table(cell: SimCell) -> None:
    for shape in ("straight", "random"):
        cell.reset(11, shape)
        gt = cell.ground_truth()
        assert gt.shape == (50, 3)
        assert np.all(np.abs(gt[:, 2] - cell.config.rope_radius) < 2e-3)
        assert np.linalg.norm(np.diff(gt, axis=0), axis=1).sum() == pytest.approx(0.98, abs=0.02)
    cell.reset(3, "s")


# --------------------------------------------------------------------------- grasping
def test_grasp_lift_and_drag_move_the_grasped_part_of_the_rope(cell: SimCell) -> None:
    cell.reset(3, "s")
    gt0 = cell.ground_truth()
    r = _down(cell, "left")
    i = int(np.argmin(np.linalg.norm(gt0[10:40, :2] - [0.0, 0.5], axis=1))) + 10
    g = gt0[i]
    at = g + [0.0, 0.0, 0.004]
    lift = g + [0.0, 0.0, 0.15]
    drag = lift + [0.12, -0.12, 0.0]
    out = cell.execute(
        {
            "left": [
                Waypoint("left", g + [0, 0, 0.1], r),
                Waypoint("left", at, r),
                Waypoint("left", at, r, "closed"),
                Waypoint("left", lift, r, "closed"),
            ]
        }
    )
    assert out.status == "reached", out.detail
    assert out.events[0].grasped and cell.holding("left")
    gt1 = cell.ground_truth()
    assert gt1[cell.grasped_node("left"), 2] > 0.12  # the grasped node is up in the air
    tool = cell.pose("left").position
    assert np.linalg.norm(gt1[cell.grasped_node("left")] - tool) < 0.02
    out = cell.execute({"left": [Waypoint("left", drag, r, "closed")]})
    assert out.status == "reached", out.detail
    gt2 = cell.ground_truth()
    k = cell.grasped_node("left")
    assert np.linalg.norm(gt2[k, :2] - gt1[k, :2]) > 0.15  # dragged along with the hand
    far = 0 if abs(k - 0) > abs(k - 49) else 49
    assert np.linalg.norm(gt2[far] - gt0[far]) < np.linalg.norm(gt2[k] - gt0[k])
    assert cell.link_gaps().sum() < 0.05  # the rope does not stretch by 5 %
    cell.open_gripper("left")
    assert not cell.holding("left")
    cell.step(1.0)
    assert cell.ground_truth()[k, 2] < 0.05  # released: it falls back onto the table


def test_closing_far_from_the_rope_grasps_nothing(cell: SimCell) -> None:
    cell.reset(3, "s")
    assert cell.close_gripper("left") is False  # the home pose is far above the rope
    assert not cell.holding("left")
    before = cell.ground_truth()
    cell.step(0.5)
    np.testing.assert_allclose(cell.ground_truth(), before, atol=2e-3)
    cell.open_gripper("left")


# --------------------------------------------------------------------------- camera
def test_camera_cloud_lies_on_the_true_rope(cell: SimCell) -> None:
    for seed, shape in ((3, "s"), (5, "bent"), (8, "random")):
        cell.reset(seed, shape)
        gt = cell.ground_truth()
        tree = cKDTree(gt)
        for target in (200, None):
            cloud = cell.cloud(target)
            assert cloud.points.dtype == np.float64 and cloud.points.shape[1] == 3
            if target is not None:
                assert abs(len(cloud.points) - target) <= 0.1 * target
            d, _ = tree.query(cloud.points)
            assert np.mean(d <= 0.015) >= 0.95
            # and it covers the whole rope: every capsule has camera points nearby
            seen, _ = cKDTree(cloud.points).query(gt)
            assert np.mean(seen < 0.02) >= 0.95


def test_an_arm_between_camera_and_rope_removes_points_there(cell: SimCell) -> None:
    cell.reset(3, "s")
    gt = cell.ground_truth()
    i = int(np.argmin(np.linalg.norm(gt[10:40, :2] - [0.0, 0.5], axis=1))) + 10
    # hand pointing down, its long side (the finger axis) along the rope
    y = np.r_[gt[i + 1, :2] - gt[i - 1, :2], 0.0]
    y /= np.linalg.norm(y)
    z = np.array([0.0, 0.0, -1.0])
    rot = np.column_stack([np.cross(y, z), y, z])
    tool = gt[i] + [0.0, 0.0, 0.1]
    # where the camera ray through the tool meets the rope's height: the middle of the shadow
    eye = np.array(cell.config.camera.eye)
    shadow = eye + (tool - eye) * (eye[2] - gt[i, 2]) / (eye[2] - tool[2])
    hidden = np.nonzero(np.linalg.norm(gt[:, :2] - shadow[:2], axis=1) < 0.035)[0]
    assert len(hidden) >= 2
    shown = np.linalg.norm(gt[:, :2] - gt[i, :2], axis=1) > 0.2

    def points_near(nodes: np.ndarray) -> np.ndarray:
        """Per node, the camera points within 1.5 cm."""
        tree = cKDTree(cell.cloud(None).points)
        return np.array([len(n) for n in tree.query_ball_point(gt[nodes], 0.015)])

    before = points_near(hidden)
    assert before.min() > 0
    out = cell.execute({"left": [Waypoint("left", tool, rot)]})
    assert out.status == "reached", out.detail
    after = points_near(hidden)
    assert after.sum() < 0.2 * before.sum()
    assert np.mean(points_near(np.nonzero(shown)[0]) > 0) > 0.9  # elsewhere the rope is still seen
    # the depth image the cloud came from tells a tracker the same: the nodes in the arm's
    # shadow are hidden, those far from it seen
    cloud, depth = cell.cloud_and_depth(None)
    assert len(cloud.points) > 0
    vis = cell.config.camera.depth_view(depth).visibility(gt, 3.0 * cell.config.rope_radius)
    assert vis[hidden].max() < 0.5
    assert np.mean(vis[shown] == 1.0) > 0.9


# --------------------------------------------------------------------------- motion
def test_unreachable_waypoint_fails_before_anything_moves(cell: SimCell) -> None:
    cell.reset(3, "s")
    q0 = cell.joints("left").positions
    r = _down(cell, "left")
    out = cell.execute(
        {"left": [Waypoint("left", [0.0, 0.3, 0.3], r), Waypoint("left", [0.0, -1.2, 0.1], r)]}
    )
    assert out.status == "ik_failed"
    assert out.arm == "left" and out.waypoint == 1
    cell.step(0.2)
    np.testing.assert_allclose(cell.joints("left").positions, q0, atol=1e-3)


def test_execution_times_out_when_the_trajectory_outlasts_the_timeout(cell: SimCell) -> None:
    cell.reset(3, "s")
    r = _down(cell, "right")
    out = cell.execute({"right": [Waypoint("right", [0.2, -0.2, 0.2], r)]}, timeout=0.2)
    assert out.status == "timed_out"
    assert "timeout" in out.detail


def test_both_arms_reach_their_waypoints_at_once(cell: SimCell) -> None:
    cell.reset(3, "s")
    goals = {"left": np.array([0.15, 0.15, 0.25]), "right": np.array([-0.15, -0.15, 0.25])}
    out = cell.execute({arm: [Waypoint(arm, p, _down(cell, arm))] for arm, p in goals.items()})
    assert out.status == "reached", out.detail
    for arm, p in goals.items():
        assert np.linalg.norm(cell.pose(arm).position - p) < 0.005


def test_follow_moves_smoothly_within_the_velocity_limit(cell: SimCell) -> None:
    cell.reset(3, "s")
    start = cell.pose("right").position
    goal = start + [0.2, 0.1, -0.15]
    assert cell.follow("right", goal, cell.pose("right").rotation)
    speed = cell.config.follow_speed
    positions = [start]
    for _ in range(30):
        cell.step(0.05)
        positions.append(cell.pose("right").position)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=1)
    assert steps.max() <= speed * 0.05 * 1.2
    # it starts and stops gently: no jump to full speed in the first or out of it in the last step
    assert steps[0] < 0.5 * steps.max()
    moving = np.nonzero(steps > 1e-3)[0]
    assert steps[moving[-1]] < 0.5 * steps.max()
    assert np.linalg.norm(positions[-1] - goal) < 0.005
    # and again after an executed move, which leaves the setpoint's rotation exactly the target's
    r = _down(cell, "right")
    assert cell.execute({"right": [Waypoint("right", goal + [0.0, 0.0, 0.05], r)]}).ok
    assert cell.follow("right", goal, r)
    cell.step(0.5)
    assert np.linalg.norm(cell.pose("right").position - goal) < 0.005
    # a target out of reach is refused and the arm stays
    assert not cell.follow("right", [0.0, 1.4, 0.1], cell.pose("right").rotation)
    here = cell.pose("right").position
    cell.step(0.3)
    assert np.linalg.norm(cell.pose("right").position - here) < 0.002


def test_sim_cell_satisfies_the_cell_protocol(cell: SimCell) -> None:
    assert isinstance(cell, Cell)
    assert cell.arms == ("left", "right")
    with pytest.raises(ValueError, match="arm"):
        cell.pose("middle")  # type: ignore[arg-type]


# --------------------------------------------------------------------------- determinism
def _scripted_run(seed: int) -> tuple[np.ndarray, np.ndarray]:
    with SimCell(seed=seed, shape="random") as c:
        gt = c.ground_truth()
        r = _down(c, "right")
        i = int(np.argmin(np.linalg.norm(gt[:, :2] - [0.0, -0.5], axis=1)))
        at = gt[i] + [0.0, 0.0, 0.004]
        c.execute(
            {
                "right": [
                    Waypoint("right", at + [0, 0, 0.08], r),
                    Waypoint("right", at, r),
                    Waypoint("right", at, r, "closed"),
                    Waypoint("right", at + [0.1, 0.05, 0.05], r, "closed"),
                ]
            }
        )
        return c.ground_truth(), c.cloud().points


def test_reset_can_lay_the_rope_along_given_nodes(cell: SimCell) -> None:
    xy = np.column_stack([np.linspace(-0.49, 0.49, 50), 0.1 * np.sin(np.linspace(0, np.pi, 50))])
    cell.reset(4, nodes=xy)
    np.testing.assert_allclose(cell.ground_truth()[:, :2], xy, atol=3e-3)
    with pytest.raises(ValueError, match="nodes"):
        cell.reset(4, nodes=xy[:10])
    cell.reset(3, "s")


def test_reset_with_the_same_seed_replays_the_same_rope(cell: SimCell) -> None:
    cell.reset(31, "bent")
    first = cell.ground_truth()
    cell.step(0.5)
    cell.reset(31, "bent")
    np.testing.assert_array_equal(cell.ground_truth(), first)
    cell.reset(32, "bent")
    assert np.abs(cell.ground_truth() - first).max() > 0.01


def test_planned_joint_motion_keeps_within_velocity_limits(cell: SimCell) -> None:
    cell.reset(3, "s")
    kin = cell.kinematics("left")
    config = cell.config
    # a wrist turn asked at 6 rad/s (peak 11 rad/s) and a long move: the planner must slow down
    cell.config = replace(config, move_turn=6.0, move_speed=1.0)
    try:
        r = _down(cell, "left") @ Rotation.from_euler("z", 1.5).as_matrix()
        wps = [Waypoint("left", [0.3, 0.1, 0.1], r), Waypoint("left", [-0.3, 0.1, 0.3], _down(cell, "left"))]
        plan = cell._plan_arm("left", wps)
        samples, bad, msg = plan.samples, plan.bad, plan.error
    finally:
        cell.config = config
    assert bad is None, msg
    speed = np.abs(np.diff(np.vstack([cell.joints("left").positions, samples]), axis=0)) / config.time_step
    assert np.all(speed <= kin.velocity_limit * 1.0001)
    assert speed[:, 6].max() > 0.5 * kin.velocity_limit[6]  # and it does not crawl either


def test_same_seed_gives_the_same_run() -> None:
    gt_a, cloud_a = _scripted_run(21)
    gt_b, cloud_b = _scripted_run(21)
    np.testing.assert_array_equal(gt_a, gt_b)
    np.testing.assert_array_equal(cloud_a, cloud_b)
    gt_c, _ = _scripted_run(22)
    assert np.abs(gt_c - gt_a).max() > 0.01
