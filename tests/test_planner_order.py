"""ropecpd.planner.register_chain: the planner's warp keeps the chain's node order."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_similarity import HOOK, chain, smooth_turn

import ropecpd
from ropecpd.planner import ChainRegistration, Planner, register_chain
from ropecpd.similarity import TableRegistration, align_on_table

SPACING = 1.0 / 49  # node spacing of chain()'s 50-node, 1 m ropes

# The same rope with its left end folded back, the fold taking up a different stretch of rope:
# the right part is straight in both, so a plain CPD fit may slide along it.
FOLDS = [
    ((0.05, 0.3), (0.05, 0.2)),
    ((0.1, 0.3), (0.05, 0.3)),
    ((0.0, 0.25), (0.1, 0.35)),
]


@pytest.mark.parametrize("taught,now", FOLDS)
def test_a_node_near_the_far_end_is_warped_onto_the_same_node(taught, now):
    X = chain(smooth_turn(np.radians(-170), *taught))
    Y = chain(smooth_turn(np.radians(-170), *now))
    Y = Rotation.from_euler("z", 25, degrees=True).apply(Y) + [0.05, -0.03, 0.0]
    k = 45  # an operator grasps a few nodes in from the end
    ordered = Planner([ropecpd.Scenario("s", X)]).plan(Y)
    plain = Planner([ropecpd.Scenario("s", X)], order_weight=0.0).plan(Y)
    assert isinstance(ordered.registration, ChainRegistration)
    assert isinstance(plain.registration, TableRegistration)
    err = np.linalg.norm(ordered.registration.transform(X[k : k + 1])[0] - Y[k]) / SPACING
    slid = np.linalg.norm(plain.registration.transform(X[k : k + 1])[0] - Y[k]) / SPACING
    assert slid > 0.9  # plain CPD slides along the straight part
    assert err < 0.3


@pytest.mark.parametrize("reverse", [False, True])
def test_a_rigid_motion_is_carried_exactly_in_either_node_order(reverse):
    R = Rotation.from_euler("z", -35, degrees=True)
    Y = R.apply(HOOK) + [0.1, 0.05, 0.0]
    if reverse:
        Y = Y[::-1].copy()
    reg = register_chain(HOOK, Y, align_on_table(HOOK, Y))
    assert reg.reversed == reverse
    Z = np.array([[0.0, 0.0, 0.1], [0.3, -0.2, 0.05], [-0.4, 0.1, 0.0]])
    np.testing.assert_allclose(reg.transform(Z), R.apply(Z) + [0.1, 0.05, 0.0], atol=1e-6)
    np.testing.assert_allclose(reg.jacobian(Z), np.broadcast_to(R.as_matrix(), (3, 3, 3)), atol=1e-6)
    np.testing.assert_allclose(reg.points, Y[::-1] if reverse else Y, atol=1e-6)


def test_the_jacobian_is_that_of_the_transform():
    rng = np.random.default_rng(3)
    Y = chain(smooth_turn(np.radians(120), 0.3, 0.8)) + rng.normal(0.0, 0.003, HOOK.shape)
    Y[:, 2] += 0.02 * np.sin(np.linspace(0, 3, len(Y)))
    al = align_on_table(HOOK, Y)
    reg = register_chain(HOOK, Y, al)
    assert np.abs(reg.nonrigid.W).max() > 1e-3  # a real deformation, not the identity
    Z = rng.uniform(-0.4, 0.4, (6, 3))
    eps = 1e-6
    numeric = np.stack(
        [(reg.transform(Z + eps * e) - reg.transform(Z - eps * e)) / (2 * eps) for e in np.eye(3)], axis=2
    )
    np.testing.assert_allclose(reg.jacobian(Z), numeric, atol=1e-6)
    # the nonrigid stage brings the placed template nearer the current state, node by node
    fitted = np.linalg.norm(reg.points - Y, axis=1).mean()
    assert fitted < 0.5 * np.linalg.norm(al.apply(HOOK) - Y, axis=1).mean()


def test_bad_order_weight_and_shapes_are_refused():
    with pytest.raises(ValueError, match="order_weight"):
        Planner([ropecpd.Scenario("s", HOOK)], order_weight=-1.0)
    with pytest.raises(ValueError, match="order_weight"):
        register_chain(HOOK, HOOK, align_on_table(HOOK, HOOK), order_weight=float("nan"))
    with pytest.raises(ValueError, match="equal length"):
        register_chain(HOOK, HOOK[:40], align_on_table(HOOK, HOOK))


def _move(arm, points, grippers):
    R = np.eye(3)
    return ropecpd.Trajectory.from_poses(
        arm, np.asarray(points, float), np.repeat(R[None], len(points), 0), grippers
    )


@pytest.mark.parametrize("reverse", [False, True])
def test_a_grasp_goes_onto_the_node_taught_and_the_carry_lays_the_rope_where_the_warp_says(reverse):
    """grasps_on_rope: the closing waypoint goes (in the table plane) to the current node that is
    the taught node's place along the rope, however the warp placed it; the approach goes with
    it, the carry by a share falling to none at the release, which stays the warp's; a grasp of
    the air is left alone."""
    from ropecpd.warp import grasps_on_rope

    X = chain(lambda s: 0.0 * s)  # straight along x, 1 m
    Y = X + [0.0, 0.1, 0.0]
    k = 45
    TX = X + [0.0, 0.1, 0.0]
    TX[40:] += [0.0, 0.03, 0.0]  # the warp puts the end 3 cm off the rope
    g = X[k] + [0.0, 0.0, 0.004]
    taught = _move(
        "left",
        [
            g + [0, 0, 0.08],
            g,
            g + [0, 0, 0.05],
            g + [-0.2, 0, 0.05],
            g + [-0.2, 0, 0.0],
            g + [-0.2, 0, 0.08],
            g + [-0.3, 0.3, 0.1],
            g + [-0.3, 0.3, 0.0],
        ],
        ["open", "closed", "closed", "closed", "open", "open", "open", "closed"],
    )  # the last grasp closes in the air, 30 cm from the rope
    warped = _move("left", taught.positions + [0.0, 0.13, 0.001], taught.grippers)
    Yc = Y[::-1].copy() if reverse else Y
    out = grasps_on_rope(warped, taught, X, Yc, reverse, TX)
    P, W = out.positions, warped.positions
    want = W[1].copy()
    want[:2] += Y[k, :2] - TX[k, :2]  # node k of the rope, whichever way the chain is numbered
    np.testing.assert_allclose(P[1], want, atol=1e-12)
    np.testing.assert_allclose(P[1, :2] - Y[k, :2], g[:2] - X[k, :2] + [0.0, 0.0], atol=1e-12)
    np.testing.assert_allclose(P[0] - W[0], P[1] - W[1], atol=1e-12)  # the approach goes with it
    np.testing.assert_allclose(P[4], W[4], atol=1e-12)  # the release is the warp's
    share = np.linalg.norm(P[2:4] - W[2:4], axis=1) / np.linalg.norm(P[1] - W[1])
    assert 1.0 > share[0] > share[1] > 0.0
    np.testing.assert_allclose(P[5:], W[5:], atol=1e-12)  # the grasp of the air stays
    assert out.grippers == warped.grippers
    np.testing.assert_allclose(out.rotations, warped.rotations)


def test_an_exact_warp_leaves_the_grasps_where_it_put_them():
    """On a rigid motion the warp already puts each grasp on its node: moving grasps onto the
    rope changes nothing."""
    Y = Rotation.from_euler("z", 30, degrees=True).apply(HOOK) + [0.05, 0.02, 0.0]
    g = HOOK[40] + [0.0, 0.0, 0.004]
    tr = _move(
        "left",
        [g + [0, 0, 0.08], g, g + [0.1, 0.05, 0.05], g + [0.1, 0.05, 0.0]],
        ["open", "closed", "closed", "open"],
    )
    d = Planner([ropecpd.Scenario("s", HOOK, {"left": tr})]).plan(Y)
    on = d.trajectories()["left"].positions
    off = d.trajectories(on_rope=False)["left"].positions
    np.testing.assert_allclose(on, off, atol=2e-4)
