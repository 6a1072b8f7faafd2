"""ropecpd.warp: orth, warp_poses (eqs. 13-14), warp_trajectory, warped_grid."""

import numpy as np
import pytest
import scipy.linalg
from scipy.spatial.transform import Rotation
from test_similarity import HOOK, LOOP, STRAIGHT, chain, smooth_turn

import ropecpd
from ropecpd import Trajectory, Waypoint, orth, register_on_table, warp_poses, warp_trajectory, warped_grid
from ropecpd.warp import grid_lines


def workspace_poses(k=300, seed=0):
    """Poses over a 1 m x 1 m x 0.3 m workspace above the table, random orientations."""
    rng = np.random.default_rng(seed)
    P = np.column_stack([rng.uniform(-0.5, 0.5, k), rng.uniform(-0.5, 0.5, k), rng.uniform(0.0, 0.3, k)])
    return P, Rotation.random(k, random_state=seed).as_matrix()


def test_orth_gives_proper_rotations_for_any_matrix():
    rng = np.random.default_rng(1)
    M = rng.normal(size=(200, 3, 3))
    R = orth(M)
    np.testing.assert_allclose(np.linalg.det(R), 1.0, atol=1e-12)
    np.testing.assert_allclose(R @ R.transpose(0, 2, 1), np.broadcast_to(np.eye(3), R.shape), atol=1e-12)
    assert (np.linalg.det(M) < 0).any()  # reflections were among the inputs


def test_orth_is_the_polar_factor():
    rng = np.random.default_rng(2)
    for _ in range(20):
        M = np.eye(3) + 0.3 * rng.normal(size=(3, 3))
        if np.linalg.det(M) <= 0:
            continue
        U = scipy.linalg.polar(M)[0]
        np.testing.assert_allclose(orth(M), U, atol=1e-12)
        np.testing.assert_allclose(orth(M[None])[0], U, atol=1e-12)


def test_orth_leaves_a_scaled_rotation_its_rotation():
    R = Rotation.from_rotvec([0.3, -0.2, 1.1]).as_matrix()
    np.testing.assert_allclose(orth(2.5 * R), R, atol=1e-12)


def test_orth_rejects_nan_and_bad_shapes():
    with pytest.raises(ValueError, match="NaN"):
        orth(np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="shape"):
        orth(np.eye(4))


@pytest.mark.parametrize("shape", ["straight", "hook", "loop"])
@pytest.mark.parametrize("yaw", [-20.0, 5.0, 15.0])
def test_rigid_motion_of_the_rope_carries_poses_exactly(shape, yaw):
    X = {"straight": STRAIGHT, "hook": HOOK, "loop": LOOP}[shape] + [0.1, 0.0, 0.02]
    G = Rotation.from_euler("z", yaw, degrees=True)
    shift = np.array([0.05, -0.03, 0.0])
    Y = G.apply(X) + shift
    reg = register_on_table(X, Y)
    P, R = workspace_poses()
    Pw, Rw = warp_poses(reg, P, R)
    pos_err = np.linalg.norm(Pw - (G.apply(P) + shift), axis=1).max()
    rot_err = np.degrees((Rotation.from_matrix(Rw) * (G * Rotation.from_matrix(R)).inv()).magnitude().max())
    assert pos_err < 1e-3
    assert rot_err < 1.0


def test_bent_rope_moves_poses_near_the_bend_and_keeps_them_rotations():
    X = STRAIGHT
    Y = chain(smooth_turn(np.radians(25), 0.5, 1.0))
    reg = register_on_table(X, Y)
    assert np.abs(reg.points - Y).max() < 0.01  # the template reached the current state
    # a grasp pose on the rope's moved end follows that end
    end_pose = X[-1] + [0.0, 0.0, 0.05]
    p, R = warp_poses(reg, end_pose, np.eye(3))
    assert np.linalg.norm(p - (Y[-1] + [0.0, 0.0, 0.05])) < 0.02
    assert abs(np.linalg.det(R) - 1.0) < 1e-12
    assert p.shape == (3,) and R.shape == (3, 3)


def test_warp_poses_with_a_rigid_registration_is_that_motion():
    rng = np.random.default_rng(4)
    X = HOOK
    G = Rotation.from_euler("z", 30, degrees=True)
    reg = ropecpd.register_rigid(X, G.apply(X) + [0.2, 0.1, 0.0])
    P, R = workspace_poses(50)
    Pw, Rw = warp_poses(reg, P, R)
    np.testing.assert_allclose(Pw, reg.transform(P), atol=1e-12)
    np.testing.assert_allclose(Rw, reg.R @ R, atol=1e-9)
    del rng


def test_warp_poses_rejects_mismatched_rotations():
    reg = register_on_table(HOOK, HOOK)
    with pytest.raises(ValueError, match="rotations must have shape"):
        warp_poses(reg, np.zeros((4, 3)), np.broadcast_to(np.eye(3), (3, 3, 3)))
    with pytest.raises(ValueError, match="NaN"):
        warp_poses(reg, np.full((1, 3), np.nan), np.eye(3)[None])


def _trajectory():
    R0 = np.eye(3)
    R1 = Rotation.from_euler("z", 90, degrees=True).as_matrix()
    return Trajectory(
        [
            Waypoint("left", [0.4, 0.0, 0.2], R0, "open"),
            Waypoint("left", [0.4, 0.0, 0.02], R0, "closed"),
            Waypoint("left", [0.2, 0.2, 0.15], R1, "closed"),
            Waypoint("left", [0.2, 0.2, 0.02], R1, "open"),
        ]
    )


def test_warp_trajectory_keeps_gripper_events_at_their_waypoints():
    X = HOOK
    G = Rotation.from_euler("z", 10, degrees=True)
    reg = register_on_table(X, G.apply(X))
    tr = _trajectory()
    w = warp_trajectory(reg, tr)
    assert w.grippers == tr.grippers and w.arm == "left"
    np.testing.assert_allclose(w.positions, G.apply(tr.positions), atol=1e-6)
    dense = warp_trajectory(reg, tr, spacing=0.02)
    assert len(dense) > 20
    # the taught waypoints are among the dense ones, with their commands
    idx = [int(np.argmin(np.linalg.norm(dense.positions - p, axis=1))) for p in w.positions]
    np.testing.assert_allclose(dense.positions[idx], w.positions, atol=1e-9)
    assert tuple(dense.grippers[i] for i in idx) == tr.grippers


def test_grid_lines_cover_the_box():
    lines = grid_lines([[0, 0, 0], [0.3, 0.2, 0]], 0.1, samples_per_cell=2)
    # 3 lines along y (x = 0, .1, .2, .3 -> 4) and 4 along x (y = 0, .1, .2 -> 3): flat grid
    along_x = [ln for ln in lines if np.ptp(ln[:, 0]) > 0]
    along_y = [ln for ln in lines if np.ptp(ln[:, 1]) > 0]
    assert len(along_x) == 3 and len(along_y) == 4 and len(lines) == 7
    assert along_x[0].shape == (7, 3)
    np.testing.assert_allclose(along_x[0][[0, -1], 0], [0.0, 0.3])


def test_warped_grid_is_the_grid_moved_by_the_registration():
    X = LOOP
    G = Rotation.from_euler("z", 12, degrees=True)
    reg = register_on_table(X, G.apply(X) + [0.04, 0.0, 0.0])
    bounds = [[-0.5, -0.5, 0.0], [0.5, 0.5, 0.0]]
    plain = grid_lines(bounds, 0.1)
    warped = warped_grid(reg, bounds, 0.1)
    assert len(warped) == len(plain) == 22
    for a, b in zip(plain, warped, strict=True):
        np.testing.assert_allclose(b, G.apply(a) + [0.04, 0.0, 0.0], atol=1e-6)


def test_grid_rejects_bad_bounds():
    reg = register_on_table(HOOK, HOOK)
    with pytest.raises(ValueError, match="below"):
        warped_grid(reg, [[0, 0, 0], [-1, 1, 0]], 0.1)
    with pytest.raises(ValueError, match="too fine"):
        warped_grid(reg, [[0, 0, 0], [10, 10, 10]], 0.001)
