"""ropecpd.topology: crossing diagrams of ropes, PD codes and the Alexander polynomial."""

from __future__ import annotations

import numpy as np
import pytest

from ropecpd import topology

T = np.linspace(0.0, 2.0 * np.pi, 400, endpoint=False)


def trefoil(mirror: bool = False) -> np.ndarray:
    z = -np.sin(3 * T)
    return np.c_[np.sin(T) + 2 * np.sin(2 * T), np.cos(T) - 2 * np.cos(2 * T), -z if mirror else z]


def figure_eight() -> np.ndarray:
    r = 2 + np.cos(2 * T)
    return np.c_[r * np.cos(3 * T), r * np.sin(3 * T), np.sin(4 * T)]


def turned(X: np.ndarray, seed: int) -> np.ndarray:
    """X turned about z and tilted a little (a generic view), scaled and shifted."""
    rng = np.random.default_rng(seed)
    a, b = rng.uniform(0, 2 * np.pi), rng.uniform(-0.2, 0.2)
    Rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    Rx = np.array([[1, 0, 0], [0, np.cos(b), -np.sin(b)], [0, np.sin(b), np.cos(b)]])
    return 0.1 * X @ (Rx @ Rz).T + rng.uniform(-1, 1, 3)


@pytest.mark.parametrize("seed", range(4))
def test_the_alexander_polynomial_tells_unknot_trefoil_and_figure_eight_apart(seed):
    circle = np.c_[np.cos(T), np.sin(T), 0.1 * np.sin(5 * T)]
    assert topology.alexander(turned(circle, seed)) == (1,)
    assert topology.alexander(turned(trefoil(), seed)) == (1, -1, 1)
    assert topology.alexander(turned(trefoil(mirror=True), seed)) == (1, -1, 1)
    assert topology.alexander(turned(figure_eight(), seed)) == (1, -3, 1)


def test_a_descending_tangle_is_an_unknot_however_many_crossings_it_has():
    """A curve that only ever passes over what it met before (height rising along it) is an
    unknot: a random wander on the table with dozens of self-crossings, closed from above."""
    rng = np.random.default_rng(5)
    steps = rng.normal(size=(80, 2))
    xy = np.cumsum(steps, axis=0)
    X = np.c_[xy, np.linspace(0.0, 1.0, 80)]
    assert len(topology.crossings(X)) > 20
    assert topology.alexander(topology.closed(X)) == (1,)
    assert topology.knot_type(X) == "unknot"


def test_an_overhand_knot_in_an_open_rope_is_a_trefoil_and_a_loop_is_not():
    """The trefoil cut open and its ends pulled out, as a rope with an overhand knot; a rope that
    only crosses itself once (a loop) ties nothing."""
    X = trefoil()
    k = int(np.argmin(X[:, 1]))
    arc = np.roll(X, -k, axis=0)[5:-5]  # cut at the bottom of the curve
    ends = [arc[0] + np.array([-3.0, -2.0, 0.0]) * s for s in np.linspace(1, 0, 20, endpoint=False)]
    tails = [arc[-1] + np.array([3.0, -2.0, 0.0]) * s for s in np.linspace(0, 1, 21)[1:]]
    rope = np.vstack([ends, arc, tails])
    assert topology.knot_type(rope) == "trefoil"
    u = np.linspace(-3.0, 3.0, 300)
    loop = np.c_[u - 2 * np.sin(u), -2 * np.cos(u), np.linspace(0, 0.2, len(u))]  # one curl
    assert len(topology.crossings(loop)) == 1
    assert topology.knot_type(loop) == "unknot"


def test_crossings_say_which_strand_is_on_top_and_the_gauss_code_follows_the_chain():
    # a straight strand along x at z = 0, then back across it from +y to -y at z = 0.02
    X = np.array([[-1.0, 0.0, 0.0], [1.0, 0.0, 0.0], [1.0, 1.0, 0.02], [0.0, 1.0, 0.02], [0.0, -1.0, 0.02]])
    (c,) = topology.crossings(X)
    assert (c.i, c.j, c.over) == (0, 3, 3) and c.height == pytest.approx(0.02)
    assert c.point == pytest.approx((0.0, 0.0))
    assert topology.gauss_code(X) == [-1, 1]  # under first, then over
    flipped = X * [1.0, 1.0, -1.0]
    assert topology.gauss_code(flipped) == [1, -1]
    assert topology.crossings(flipped)[0].sign == -c.sign


def test_pd_codes_match_a_knot_library_reading_of_the_same_diagram():
    hfk = pytest.importorskip("knot_floer_homology")  # GPL: a test-only check of our own code
    for X, genus, lspace in (
        (trefoil(), 1, True),
        (trefoil(mirror=True), 1, True),
        (figure_eight(), 1, False),
    ):
        pd = topology.pd_code(turned(X, 1))
        got = hfk.pd_to_hfk([list(x) for x in pd])
        assert (got["seifert_genus"], got["L_space_knot"]) == (genus, lspace)


def test_the_crossing_code_tells_a_crossing_the_other_way_round_and_ignores_the_chain_direction():
    u = np.linspace(-3.0, 3.0, 120)
    curl = np.c_[u - 2 * np.sin(u), -2 * np.cos(u), np.zeros_like(u)]
    (c,) = topology.crossings(curl)
    over = curl.copy()
    over[c.j - 3 : c.j + 4, 2] += 0.3  # the later strand on top
    under = curl.copy()
    under[c.i - 3 : c.i + 4, 2] += 0.3  # the earlier strand on top: the same plan view
    assert topology.crossing_code(over) != topology.crossing_code(under)
    assert not topology.same_crossings(over, under)
    assert topology.same_crossings(over, over[::-1])  # which end the chain starts from
    moved = over + [5.0, -2.0, 0.1]
    assert topology.same_crossings(over, moved)
    assert topology.crossing_code(np.c_[u, np.zeros_like(u), np.zeros_like(u)]) == ()
