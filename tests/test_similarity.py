"""ropecpd.similarity: eta of eq. (11), well defined and placement-invariant."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

import ropecpd
from ropecpd.similarity import SIGMA_FRACTION, TemplateSet, align_on_table, rope_length


def chain(turning, n=50, length=1.0):
    """Planar rope of ``n`` nodes whose tangent turns by ``turning(s)`` radians at arc length s."""
    s = np.linspace(0.0, length, 4001)
    th = turning(s)
    ds = np.diff(s)
    x = np.concatenate([[0.0], np.cumsum(np.cos(0.5 * (th[1:] + th[:-1])) * ds)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(0.5 * (th[1:] + th[:-1])) * ds)])
    si = np.linspace(0.0, length, n)
    P = np.stack([np.interp(si, s, x), np.interp(si, s, y), np.zeros(n)], axis=1)
    return P - P.mean(axis=0)


def smooth_turn(total, a, b, length=1.0):
    """Tangent turning by ``total`` radians smoothly between fractions a and b of the length."""

    def th(s):
        u = np.clip((s / length - a) / (b - a), 0.0, 1.0)
        return total * (u - np.sin(2 * np.pi * u) / (2 * np.pi))

    return th


STRAIGHT = chain(lambda s: 0 * s)
HOOK = chain(smooth_turn(np.radians(150), 0.35, 0.75))
LOOP = chain(smooth_turn(np.radians(360), 0.25, 0.75))
SHAPES = {"straight": STRAIGHT, "hook": HOOK, "loop": LOOP}


def place(X, yaw_deg, shift):
    return Rotation.from_euler("z", yaw_deg, degrees=True).apply(X) + np.asarray(shift, dtype=float)


@pytest.mark.parametrize("name", list(SHAPES))
def test_identical_states_have_similarity_one(name):
    X = SHAPES[name]
    assert ropecpd.similarity(X, X) == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize("name", list(SHAPES))
def test_translating_both_states_together_changes_nothing(name):
    X = SHAPES[name]
    Y = place(X, 12, [0.03, -0.02, 0]) + np.random.default_rng(0).normal(0, 0.004, (50, 3))
    eta = ropecpd.similarity(X, Y)
    shift = np.array([3.7, -12.5, 0.8])
    assert ropecpd.similarity(X + shift, Y + shift) == pytest.approx(eta, abs=1e-9)
    assert eta < 1.0


def test_rotating_both_about_vertical_changes_nothing():
    X, Y = HOOK, LOOP
    R = Rotation.from_euler("z", 71, degrees=True)
    assert ropecpd.similarity(R.apply(X), R.apply(Y)) == pytest.approx(ropecpd.similarity(X, Y), abs=1e-6)


@pytest.mark.parametrize("yaw", [-90, -20, 5, 20, 120])
def test_placement_on_the_table_does_not_count(yaw):
    X = HOOK
    Y = place(X, yaw, [0.25, -0.4, 0.0])
    al = align_on_table(X, Y)
    assert al.eta > 0.999
    assert np.degrees(al.yaw) == pytest.approx(yaw, abs=1e-3)
    np.testing.assert_allclose(al.apply(X), Y, atol=1e-6)


def test_similarity_is_the_same_for_ropes_of_any_length():
    a, b = HOOK, chain(smooth_turn(np.radians(120), 0.3, 0.8))
    eta = ropecpd.similarity(a, b)
    assert ropecpd.similarity(3.0 * a, 3.0 * b) == pytest.approx(eta, abs=1e-6)
    long_a = chain(smooth_turn(np.radians(150), 0.35, 0.75, length=2.0), length=2.0)
    long_b = chain(smooth_turn(np.radians(120), 0.3, 0.8, length=2.0), length=2.0)
    assert ropecpd.similarity(long_a, long_b) == pytest.approx(eta, abs=1e-3)


@pytest.mark.parametrize("yaw", [0.0, 12.0, 179.0])
def test_a_symmetric_rope_keeps_its_node_order(yaw):
    # a straight rope turned by 180 degrees is the same point set; the node order tells the ends apart
    Y = place(STRAIGHT, yaw, [0.1, 0.05, 0.0])
    al = align_on_table(STRAIGHT, Y)
    assert not al.reversed
    assert np.degrees(al.yaw) == pytest.approx(yaw, abs=1e-6)
    np.testing.assert_allclose(al.apply(STRAIGHT), Y, atol=1e-9)


def test_node_order_does_not_count():
    assert ropecpd.similarity(HOOK, place(HOOK, 10, [0.02, 0, 0])[::-1]) > 0.999


def test_similarity_falls_steadily_as_the_bend_grows():
    bends = [chain(smooth_turn(np.radians(d), 0.3, 0.7)) for d in range(0, 181, 15)]
    etas = [ropecpd.similarity(STRAIGHT, b) for b in bends]
    assert etas[0] == pytest.approx(1.0, abs=1e-9)
    assert all(0.0 <= e <= 1.0 for e in etas)
    assert np.all(np.diff(etas[:9]) < 0), etas  # strictly falling up to a 120-degree bend
    assert max(etas[6:]) < 0.2, etas  # and staying low beyond


def test_eighty_percent_sits_at_three_percent_rms_of_the_length():
    # a rope bent into an arc: RMS distance from the best-placed straight rope grows with the sagitta
    def arc(turn):
        return chain(lambda s: turn * (s - 0.5))

    for turn, expect_above in [(0.3, True), (0.9, False)]:
        Y = arc(turn)
        al = align_on_table(STRAIGHT, Y)
        placed = al.apply(STRAIGHT)
        # RMS distance of each chain from the other (nearest node), both directions
        d2 = ((placed[:, None] - Y[None]) ** 2).sum(-1)
        rms = np.sqrt(max(d2.min(0).mean(), d2.min(1).mean())) / rope_length(Y)  # the worse direction
        assert (al.eta > 0.8) == expect_above
        assert (rms < 0.03) == expect_above
        # the documented approximation eta ~ exp(-d^2 / 2 sigma^2)
        assert al.eta == pytest.approx(np.exp(-0.5 * (rms / SIGMA_FRACTION) ** 2), abs=0.03)


def test_same_step_placed_a_little_differently_scores_well_above_threshold():
    rng = np.random.default_rng(3)
    for X in SHAPES.values():
        nudged = chain(smooth_turn(np.radians(8), 0.0, 1.0))  # a gentle 8-degree bend over the rope
        bend = nudged - STRAIGHT
        Y = place(X + 0.5 * bend, rng.uniform(-20, 20), [*rng.uniform(-0.05, 0.05, 2), 0.0])
        Y = Y + rng.normal(0, 0.003, Y.shape)
        assert ropecpd.similarity(X, Y) > 0.9


def test_different_steps_score_well_below_threshold():
    names = list(SHAPES)
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            assert ropecpd.similarity(SHAPES[a], SHAPES[b]) < 0.65, (a, b)


def test_a_flipped_rope_is_not_the_same_state():
    # the mirror image of a hook near one end is that hook turned over: not a placement on the table
    end_hook = chain(smooth_turn(np.radians(150), 0.05, 0.35))
    flipped = Rotation.from_euler("x", 180, degrees=True).apply(end_hook)
    assert ropecpd.similarity(end_hook, flipped) < 0.7


def test_rope_doubled_onto_one_strand_is_not_similar():
    # a 1 m rope folded in the middle lies along 0.5 m: as close as can be to a 0.5 m straight rope,
    # but with twice the rope per metre
    folded = chain(smooth_turn(np.pi, 0.47, 0.53))
    half = chain(lambda s: 0 * s, length=0.5)
    assert ropecpd.similarity(half, folded) < 0.5
    assert ropecpd.similarity(folded, half) < 0.5


def test_similarity_is_symmetric_for_close_shapes():
    a = HOOK
    b = chain(smooth_turn(np.radians(135), 0.33, 0.77))
    assert ropecpd.similarity(a, b) == pytest.approx(ropecpd.similarity(b, a), abs=1e-3)


def test_template_set_matches_pairwise_similarity():
    ts = TemplateSet.from_states(list(SHAPES.values()))
    Y = place(LOOP, 15, [0.04, 0.01, 0])
    etas = [a.eta for a in ts.compare(Y)]
    assert etas == pytest.approx([ropecpd.similarity(X, Y) for X in SHAPES.values()], abs=1e-6)
    assert int(np.argmax(etas)) == 2


def test_mismatched_node_counts_raise():
    with pytest.raises(ValueError, match="same number of nodes"):
        ropecpd.similarity(STRAIGHT, STRAIGHT[:40])


def test_nan_raises():
    Y = STRAIGHT.copy()
    Y[7, 1] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        ropecpd.similarity(STRAIGHT, Y)


def test_zero_length_rope_raises():
    with pytest.raises(ValueError, match="zero length"):
        ropecpd.similarity(STRAIGHT, np.zeros((50, 3)))


def test_wrong_dimension_raises():
    with pytest.raises(ValueError, match="columns"):
        ropecpd.similarity(STRAIGHT[:, :2], STRAIGHT[:, :2])
