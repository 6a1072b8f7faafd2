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
