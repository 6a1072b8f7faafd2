"""The tracker through a rope's crossings with itself: order along the rope and over/under kept."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import numpy as np
import pytest
from scipy.spatial import cKDTree

import ropecpd
from ropecpd.self_crossings import HeldCrossing, keep_over_under
from ropecpd.tracker import CROSSING, _geodesic_kernel

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "bench"))
import crossings  # noqa: E402

R = 0.006  # rope radius, m
FINE = 401


def loop_motion(over_late: bool) -> list[np.ndarray]:
    """(FINE, 3) centrelines of a 1 m rope bent from straight into a loop closed by its own
    strands (one crossing), no point faster than 2 cm a frame; where strands meet, the later part
    of the rope (over_late) or the earlier one is lifted over the other (bench/crossings.py)."""
    s = np.linspace(0.0, 1.0, FINE)
    ramp = np.clip((s - 0.3) / 0.4, 0.0, 1.0)
    theta = math.radians(330.0) * (3 * ramp**2 - 2 * ramp**3)
    p = s if over_late else -s
    frames, prev, nodes_prev = [], None, None
    a, da = 0.0, 0.02
    while a < 1.0:
        step = min(da, 1.0 - a)
        xy = crossings._curve((a + step) * theta, s)
        if prev is not None:
            xy = crossings._align(prev, xy)
        C = np.column_stack([xy, crossings.lift(xy, s, p, R)])
        if nodes_prev is not None and np.linalg.norm(C - nodes_prev, axis=1).max() > 0.02:
            da = 0.5 * step
            continue
        a += step
        prev, nodes_prev = xy, C
        frames.append(C)
    return frames + [frames[-1]] * 8


def seen_from_above(C: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Points on the top of the tube around the centreline C (FINE, 3), 1 mm noise, with what a
    higher strand hides from a camera straight above removed."""
    T = np.gradient(C[:, :2], axis=0)
    nrm = np.column_stack([-T[:, 1], T[:, 0]]) / np.linalg.norm(T, axis=1, keepdims=True)
    phi = np.radians(np.linspace(-70.0, 70.0, 5))
    P = np.concatenate(
        [C + R * np.column_stack([math.sin(f) * nrm, np.full(len(C), math.cos(f))]) for f in phi]
    )
    owner = np.tile(np.arange(len(C)), len(phi))
    pairs = cKDTree(P[:, :2]).sparse_distance_matrix(cKDTree(C[:, :2]), R, output_type="ndarray")
    k, m = pairs["i"], pairs["j"]
    over = (np.abs(m - owner[k]) > 6 * R * (FINE - 1)) & (C[m, 2] > P[k, 2])
    hidden = np.zeros(len(P), bool)
    hidden[k[over]] = True
    P = P[~hidden]
    return P + rng.normal(0.0, 0.001, P.shape)


def nodes_of(C: np.ndarray, n: int = 50) -> np.ndarray:
    s = np.linspace(0.0, 1.0, FINE)
    q = np.linspace(0.0, 1.0, n)
    return np.column_stack([np.interp(q, s, C[:, d]) for d in range(3)])


@pytest.mark.parametrize("over_late", [True, False])
@pytest.mark.parametrize("hints", [True, False])
def test_a_rope_closing_a_loop_over_itself_is_tracked_in_order_with_the_right_strand_on_top(over_late, hints):
    rng = np.random.default_rng(1 if over_late else 2)
    frames = loop_motion(over_late)
    kw = {"radius": R, "camera": (0.0, 0.0, 1.0)} if hints else {}
    tr = ropecpd.Tracker(50, **CROSSING, **kw)
    tr.reset(nodes_of(frames[0]))
    worst = 0.0
    for C in frames:
        X = tr.update(seen_from_above(C, rng))
        G = nodes_of(C)
        err = np.linalg.norm(X - G, axis=1)
        worst = max(worst, float(err.max()))
        # node i stays on its own strand: nearer its own place than any node 4 or more away
        D = np.linalg.norm(X[:, None] - G[None], axis=2)
        far = np.abs(np.subtract.outer(np.arange(50), np.arange(50))) >= 4
        assert (np.diag(D)[:, None] < np.where(far, D, np.inf)).all()
    assert worst < 0.03
    truth = ropecpd.topology.crossings(nodes_of(frames[-1]))
    seen = ropecpd.topology.crossings(X)
    assert len(truth) == len(seen) == 1
    t, c = truth[0], seen[0]
    assert abs(t.i - c.i) <= 2 and abs(t.j - c.j) <= 2
    # the same strand on top, at least one radius above the other
    assert (t.over == t.i) == (c.over == c.i)
    assert c.height >= R


def strands(z_first: float, z_second: float) -> np.ndarray:
    """A 21-node chain whose first and last thirds cross at right angles in plan view, at the
    given heights there (a U-turn joins them far from the crossing)."""
    a = np.column_stack([np.linspace(-0.1, 0.1, 7), np.zeros(7), np.full(7, z_first)])
    b = np.column_stack([np.zeros(7), np.linspace(0.1, -0.1, 7), np.full(7, z_second)])
    turn = np.column_stack([np.linspace(0.15, 0.05, 7), np.linspace(0.05, 0.15, 7), np.zeros(7)])
    return np.vstack([a, turn, b])


def test_a_held_crossing_keeps_its_order_and_two_radii_between_its_strands():
    X = strands(0.004, 0.012)  # the first strand has sunk under the second
    out, held = keep_over_under(X, [HeldCrossing(3.0, 17.0)], R)
    assert len(held) == 1 and held[0].a == pytest.approx(3.0) and held[0].b == pytest.approx(17.0)
    assert out[3, 2] - out[17, 2] >= 2 * R - 1e-9
    # the strand that saw no points moved, the one that saw them stayed
    mass = np.zeros(21)
    mass[14:] = 20.0
    out, _ = keep_over_under(X, [HeldCrossing(3.0, 17.0)], R, mass=mass)
    assert out[3, 2] - out[17, 2] >= 2 * R - 1e-9
    assert abs(out[17, 2] - 0.012) < 0.1 * abs(out[3, 2] - 0.004)
    # away from the crossing nothing moves
    assert np.allclose(out[7:14], X[7:14])


def test_a_new_crossing_takes_the_order_it_shows_and_level_strands_are_not_held():
    X = strands(0.004, 0.016)
    _, held = keep_over_under(X, [], R)
    assert len(held) == 1 and held[0].a == pytest.approx(17.0)  # the second strand on top
    _, held = keep_over_under(strands(0.006, 0.0065), [], R)
    assert held == []


def seen_cloud(first_on_top: bool, step: float = 0.0015) -> np.ndarray:
    """The points a camera straight above sees of strands()'s crossing: the top of each tube
    (radius R), the lower one lying on the table and hidden under the upper one's width, the
    upper one a diameter higher across the crossing and sloping down to the table 5 cm either
    side."""
    u = np.arange(-0.1, 0.1 + 1e-9, step)
    w = np.arange(-R, R + 1e-9, step)
    U, W = (a.ravel() for a in np.meshgrid(u, w))
    top = R + np.sqrt(np.maximum(R * R - W * W, 0.0))
    bump = 2 * R * np.clip(1.0 - np.abs(U) / 0.05, 0.0, 1.0)
    along_x = np.column_stack([U, W, top])  # the first strand, along x
    along_y = np.column_stack([W, U, top])  # the second, along y
    upper, lower = (along_x, along_y) if first_on_top else (along_y, along_x)
    upper = upper + np.column_stack([np.zeros((len(U), 2)), bump])
    hidden = np.abs(lower[:, 1] if first_on_top else lower[:, 0]) < R  # under the upper's width
    return np.vstack([upper, lower[~hidden]])


@pytest.mark.parametrize("first_on_top", [True, False])
def test_the_cloud_says_which_strand_is_on_top(first_on_top):
    from ropecpd.self_crossings import cloud_on_top

    X = strands(0.008, 0.008)  # a chain that lies level there says nothing itself
    seen = cloud_on_top(seen_cloud(first_on_top), X, 3.0, 17.0, R)
    assert seen is not None and (seen > 0) == first_on_top and abs(seen) > R
    assert cloud_on_top(seen_cloud(first_on_top)[:5], X, 3.0, 17.0, R) is None  # too few points


def test_a_held_crossing_turns_over_once_the_cloud_shows_the_other_strand_on_top_for_flip_frames():
    """A strand dragged under the other: the held order (the first strand on top) gives way to
    the cloud's after FLIP_FRAMES frames in a row, not before; a crossing not yet held KEEP_AGE
    frames, and a new one, whose order only the chain's heights gave, take the cloud's at once
    where it shows the whole crossing (strands coming out from under an arm: the lower strand's
    nodes catch up with the rope on the upper strand's points); where the cloud shows the strands
    level, or a strand on one side only, the chain's order stays; without a cloud the held order
    stays."""
    from ropecpd.self_crossings import FLIP_FRAMES, KEEP_AGE

    cloud = seen_cloud(first_on_top=False)
    X = strands(0.016, 0.004)  # the chain as the held order pushed it: the first strand above
    held = [HeldCrossing(3.0, 17.0, 0, 10)]
    for _ in range(FLIP_FRAMES - 1):
        out, held = keep_over_under(X, held, R, cloud=cloud)
        assert held[0].a == pytest.approx(3.0) and out[3, 2] - out[17, 2] >= 2 * R - 1e-9
    out, held = keep_over_under(X, held, R, cloud=cloud)
    assert held[0].a == pytest.approx(17.0) and out[17, 2] - out[3, 2] >= 2 * R - 1e-9
    _, new = keep_over_under(X, [], R, cloud=cloud)
    assert new[0].a == pytest.approx(17.0)  # a new crossing: the cloud's order, not the chain's
    young = [HeldCrossing(3.0, 17.0, 0, KEEP_AGE - 1)]
    _, young = keep_over_under(X, young, R, cloud=cloud)  # one frame of the cloud turns it
    assert young[0].a == pytest.approx(17.0) and young[0].against == 0
    level = seen_cloud(first_on_top=False)
    level[:, 2] = np.minimum(level[:, 2], 2 * R)  # both strands' tops at one height: no order
    _, new = keep_over_under(X, [], R, cloud=level)
    assert new[0].a == pytest.approx(3.0)  # read from the chain
    # a cloud that shows one strand on one side of the other only (an arm, an occluder over the
    # rest) turns a young crossing over no sooner than a held one
    half = cloud[(np.abs(cloud[:, 0]) > 1.5 * R) | (cloud[:, 1] > 0)]
    young = [HeldCrossing(3.0, 17.0, 0, KEEP_AGE - 1)]
    _, young = keep_over_under(X, young, R, cloud=half)
    assert young[0].a == pytest.approx(3.0) and young[0].against == 1
    _, new = keep_over_under(X, [], R, cloud=half)
    assert new[0].a == pytest.approx(3.0)
    kept = [HeldCrossing(3.0, 17.0, 0, 10)]
    for _ in range(2 * FLIP_FRAMES):
        _, kept = keep_over_under(X, kept, R)
    assert kept[0].a == pytest.approx(3.0)
    # a chain still catching up with the rope (it moved over a radius at the crossing since the
    # frame before: an arm has just left it) is not turned over by what the cloud shows beside it
    behind = X + np.array([2 * R, 0.0, 0.0])
    moving = [HeldCrossing(3.0, 17.0, 0, 10)]
    for _ in range(2 * FLIP_FRAMES):
        _, moving = keep_over_under(X, moving, R, cloud=cloud, previous=behind)
    assert moving[0].a == pytest.approx(3.0) and moving[0].against == 0
    for _ in range(FLIP_FRAMES):  # at rest, it turns over as above
        _, moving = keep_over_under(X, moving, R, cloud=cloud, previous=X)
    assert moving[0].a == pytest.approx(17.0)
    # while a gripper holds the rope (node 10, far from the crossing), the cloud beside a held
    # crossing is not counted against its order: pulled round a loop, a rope showed its lower
    # strand higher there (knot seed 70019); once nothing holds it, it turns over as above
    pulled = [HeldCrossing(3.0, 17.0, 0, 10)]
    for _ in range(2 * FLIP_FRAMES):
        _, pulled = keep_over_under(X, pulled, R, cloud=cloud, held_nodes=(10,))
    assert pulled[0].a == pytest.approx(3.0) and pulled[0].against == 0
    for _ in range(FLIP_FRAMES):
        _, pulled = keep_over_under(X, pulled, R, cloud=cloud)
    assert pulled[0].a == pytest.approx(17.0)


def test_crossings_close_together_are_read_at_themselves():
    """Two crossings 4 cm apart, a strand B woven under then over a straight strand A (as strands
    crowd in a knot's core), both held the wrong way (A on top). Beside either crossing the cloud
    shows the other's strands too, so it is not read there (``cloud_on_top``); the seen surface
    at each crossing itself, its top layer running along the upper strand (``surface_on_top``),
    turns each over to what the cloud shows. With no points there, nothing turns over."""
    from ropecpd.self_crossings import CROWD, FLIP_FRAMES, _crowded, surface_on_top

    # A along x at y = 0; B runs down across it at x = -0.02, turns below, runs back up at +0.02
    a = np.column_stack([np.linspace(-0.1, 0.1, 11), np.zeros(11)])
    link = np.array([[0.1, 0.05], [0.06, 0.1], [0.02, 0.1], [-0.02, 0.1]])
    down = np.column_stack([np.full(6, -0.02), np.linspace(0.08, -0.02, 6)])
    t = np.linspace(math.pi, 2 * math.pi, 5)[1:-1]
    turn = np.column_stack([0.02 * np.cos(t), -0.02 + 0.02 * np.sin(t)])
    up = np.column_stack([np.full(6, 0.02), np.linspace(-0.02, 0.08, 6)])
    B = np.vstack([down, turn, up])
    X = np.vstack(
        [
            np.column_stack([a, np.full(len(a), 0.016)]),
            np.column_stack([np.vstack([link, B]), np.full(len(link) + len(B), R)]),
        ]
    )
    fs = [(c.i + c.s, c.j + c.t) for c in ropecpd.topology.crossings(X)]
    assert len(fs) == 2 and all(fa < 10 < fb for fa, fb in fs)
    assert _crowded(X, fs, CROWD * R) == [True, True] and _crowded(X, fs, 0.03) == [False, False]

    def strand_top(P: np.ndarray, lift_at: float, axis: int) -> np.ndarray:
        """The seen top of a strand through the points P (plan), 1 mm apart: a radius above the
        table, a diameter higher where it passes over the other strand (coordinate ``axis`` of the
        point at ``lift_at``), the part within a radius of the upper strand there hidden."""
        k = np.linspace(0.0, len(P) - 1, 40 * len(P))
        Q = np.column_stack([np.interp(k, np.arange(len(P)), P[:, d]) for d in (0, 1)])
        bump = np.exp(-0.5 * ((Q[:, axis] - lift_at) / 0.008) ** 2)
        return np.column_stack([Q, 2 * R + 2 * R * bump])

    top_a = strand_top(a, 0.02, 0)  # A passes over B at x = +0.02
    top_b = strand_top(B, 0.0, 1)  # B over A where its down run crosses y = 0, not its up run
    top_b[top_b[:, 0] > 0.0, 2] = 2 * R
    hidden_a = (np.abs(top_a[:, 0] + 0.02) < R) & (top_a[:, 2] < 3 * R)  # under B at -0.02
    hidden_b = (np.abs(top_b[:, 1]) < R) & (np.abs(top_b[:, 0] - 0.02) < 0.005)  # under A at +0.02
    cloud = np.vstack([top_a[~hidden_a], top_b[~hidden_b]])
    (fa0, fb0), (fa1, fb1) = sorted(fs)  # by A's index: the crossing at x = -0.02 first
    assert surface_on_top(cloud, X, fa0, fb0, R) < 0 < surface_on_top(cloud, X, fa1, fb1, R)

    def tracked(cloud: np.ndarray) -> list[HeldCrossing]:
        held = [HeldCrossing(fa, fb, 0, 10) for fa, fb in sorted(fs)]  # A on top at both, as held
        for _ in range(2 * FLIP_FRAMES):
            _, held = keep_over_under(X, held, R, cloud=cloud)
        return sorted(held, key=lambda c: min(c.a, c.b))

    assert [c.a < 10 for c in tracked(cloud)] == [False, True]  # B over at -0.02, A over at +0.02
    assert [c.a < 10 for c in tracked(cloud[:3])] == [True, True]  # too few points: as held


def test_the_geodesic_kernel_decouples_strands_far_apart_along_the_rope():
    rest = np.full(49, 0.02)
    G = _geodesic_kernel(rest, 0.98, 0.15)
    assert G[0, 49] < 1e-9 and G[0, 1] > 0.99
    assert np.linalg.eigvalsh(G).min() > -1e-10  # positive semi-definite


def in_order(X: np.ndarray, G: np.ndarray) -> bool:
    """Whether every node of X (N, 3) lies nearer its own truth node than any truth node 4 or
    more places away along the rope."""
    D = np.linalg.norm(X[:, None] - G[None], axis=2)
    far = np.abs(np.subtract.outer(np.arange(len(X)), np.arange(len(X)))) >= 4
    return bool((np.diag(D)[:, None] < np.where(far, D, np.inf)).all())


def matched(X: np.ndarray, G: np.ndarray) -> np.ndarray:
    """X or X reversed, whichever lies nearer G (initialize's first end is arbitrary)."""
    return (
        X if np.linalg.norm(X - G, axis=1).mean() <= np.linalg.norm(X[::-1] - G, axis=1).mean() else X[::-1]
    )


@pytest.mark.parametrize("over_late", [True, False])
@pytest.mark.parametrize("hints", [True, False])
def test_initialize_on_a_rope_already_crossing_itself_goes_through_the_crossing(over_late, hints):
    rng = np.random.default_rng(5 if over_late else 6)
    C = loop_motion(over_late)[-1]
    G = nodes_of(C)
    kw = {"radius": R, "camera": (0.0, 0.0, 1.0)} if hints else {}
    tr = ropecpd.Tracker(50, **CROSSING, **kw)
    X = matched(tr.initialize(seen_from_above(C, rng)), G)
    err = np.linalg.norm(X - G, axis=1)
    assert err.mean() < 0.015 and err.max() < 0.04
    assert in_order(X, G)
    # tracked on from there, the strand on top is the true one
    tr.reset(X, tr.rest_length)
    for _ in range(4):
        X = tr.update(seen_from_above(C, rng))
    t, c = ropecpd.topology.crossings(G)[0], ropecpd.topology.crossings(X)
    assert len(c) == 1
    assert (t.over == t.i) == (c[0].over == c[0].i) and c[0].height >= R


def test_the_trees_longest_path_alone_takes_a_wrong_way_through_the_same_crossing(monkeypatch):
    """What the least bending path is for: without it, find_chain leaves the loop or a tail out."""
    from ropecpd import initialize

    rng = np.random.default_rng(5)
    C = loop_motion(True)[-1]
    G = nodes_of(C)
    Y = seen_from_above(C, rng)
    assert in_order(matched(initialize.find_chain(Y, 50).nodes, G), G)
    monkeypatch.setattr(initialize, "_through_crossings", lambda *a: None)
    assert not in_order(matched(initialize.find_chain(Y, 50).nodes, G), G)


def drawn_final_shape(shape: str, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """bench/crossings.py's draw ``seed`` of ``shape``: its final frame seen from above (occluded
    where it crosses itself) and its 50 truth nodes."""
    rng = np.random.default_rng(seed)
    seq, _ = crossings.draw_sequence(shape, rng, radius=R)
    C = seq.centre[-1]
    fine = np.stack([np.interp(np.linspace(0, seq.s[-1], FINE), seq.s, C[:, d]) for d in range(3)], 1)
    return seen_from_above(fine, rng), seq.nodes(50)[-1]


def test_initialize_finds_the_order_of_ropes_laid_in_loops_and_half_knots():
    for seed in range(3):  # circle: one crossing, on every draw
        Y, G = drawn_final_shape("circle", seed)
        X = matched(ropecpd.Tracker(50).initialize(Y), G)
        assert np.linalg.norm(X - G, axis=1).mean() < 0.01 and in_order(X, G), seed
    # half knot (two crossings, the end turned back over the standing part): most draws within 2 cm
    means = []
    for seed in range(4):
        Y, G = drawn_final_shape("half knot", seed)
        means.append(np.linalg.norm(matched(ropecpd.Tracker(50).initialize(Y), G) - G, axis=1).mean())
    assert sum(m < 0.02 for m in means) >= 3, means


def test_a_held_crossing_is_remembered_while_the_chain_does_not_cross_there():
    # an arm over the crossing: for a few frames the chain does not cross there (its strands
    # pulled apart in plan view); when they cross again, level, the crossing keeps its order
    from ropecpd.self_crossings import KEEP_AGE, KEEP_UNSEEN

    apart = strands(0.01, 0.01)
    apart[14:, 0] += 0.3  # the second strand moved out of the first's way
    held = [HeldCrossing(3.0, 17.0, 0, KEEP_AGE)]
    for _ in range(3):
        _, held = keep_over_under(apart, held, R)
    assert len(held) == 1 and held[0].unseen == 3
    out, held = keep_over_under(strands(0.01, 0.01), held, R)  # level again: no order to read
    assert [(c.a, c.b) for c in held] == [(3.0, 17.0)] and out[3, 2] - out[17, 2] >= 2 * R - 1e-9
    # forgotten after KEEP_UNSEEN frames away, and a crossing held for a frame only is none
    for c in (HeldCrossing(3.0, 17.0, KEEP_UNSEEN, KEEP_AGE), HeldCrossing(3.0, 17.0, 0, 1)):
        assert keep_over_under(apart, [c], R)[1] == []


def test_a_crossing_a_strand_is_dragged_through_keeps_its_order():
    # the strand under the crossing pulled along by four nodes in one frame (a gripper drags
    # it): still the held crossing, not a new one read off strands that lie level
    from ropecpd.self_crossings import KEEP_AGE

    X = strands(0.01, 0.01)
    out, held = keep_over_under(X, [HeldCrossing(17.0, 7.0, 0, KEEP_AGE)], R)
    assert len(held) == 1 and held[0].a == pytest.approx(17.0, abs=0.5)
    assert out[17, 2] - out[3, 2] >= 2 * R - 1e-9


def first_crossed_frame(shape: str, seed: tuple[int, ...]) -> tuple[np.ndarray, np.ndarray]:
    """bench/track_crossing.py's geometric draw ``seed`` of ``shape`` (depth camera above, its own
    radius and noise) up to the first frame whose truth crosses itself: that frame's cloud and
    truth nodes (one rope end has only just crossed the other strand)."""
    import track_crossing as tc

    rng = np.random.default_rng(seed)
    seq, _ = crossings.draw_sequence(shape, rng, radius=None)
    truth = seq.nodes(50)
    k0 = next(k for k, G in enumerate(truth) if tc.truth_crossings(G, seq.radius))
    clip = tc.geometric_clip(seq, rng, frames=k0 + 1)
    return clip.ys[k0], truth[k0]


def test_initialize_keeps_a_rope_end_that_has_only_just_crossed_the_other_strand():
    """The end's few centimetres past the crossing are shorter than a spur of the rope's width;
    pruned, the path goes the wrong way through the crossing."""
    Y, G = first_crossed_frame("circle", (0, crossings.SHAPES.index("circle"), 1, 0))
    X = matched(ropecpd.initialize.find_chain(Y, 50).nodes, G)
    assert np.linalg.norm(X - G, axis=1).mean() < 0.01 and in_order(X, G)


def test_after_initialize_through_a_crossing_the_rest_length_grows_to_the_rope_shown():
    """initialize's length is what one cloud shows; on a rope crossing itself the next frames
    show the rest of the rope past the chain's end, and the rest length takes it (a chain held
    short is pulled off the rope). A tree's-longest-path initialize and a reset keep theirs."""
    rng = np.random.default_rng(9)
    C = loop_motion(True)[-1]
    G = nodes_of(C)
    L = float(np.linalg.norm(np.diff(C, axis=0), axis=1).sum())
    tr = ropecpd.Tracker(50, **CROSSING)
    tr.initialize(seen_from_above(C[int(0.1 * FINE) :], rng))  # one end out of view
    assert tr.rest_length < 0.93 * L
    for _ in range(5):
        X = tr.update(seen_from_above(C, rng))
    assert math.isclose(tr.rest_length, L, rel_tol=0.03)
    assert np.linalg.norm(matched(X, G) - G, axis=1).mean() < 0.01
    tr.reset(X, 0.9 * L)
    for _ in range(3):
        tr.update(seen_from_above(C, rng))
    assert tr.rest_length == pytest.approx(0.9 * L)


def test_initialize_joins_the_tip_of_a_tight_loop_the_skeleton_cut():
    """A half knot's small loop, a few rope widths across: the skeleton cuts its tip and leaves
    the two sides side by side; joined as a bend (not put off as a turn of half a circle), the
    rope's ends are near where they lie, at the crossings, and not at the tip (there the chain
    was 12 cm off on mean, 18 cm at worst). An end hidden at a crossing is found a few
    centimetres short of it."""
    Y, G = first_crossed_frame("half knot", (2, crossings.SHAPES.index("half knot"), 2, 0))
    e = np.linalg.norm(matched(ropecpd.initialize.find_chain(Y, 50).nodes, G) - G, axis=1)
    assert e.mean() < 0.03 and e.max() < 0.06, (e.mean(), e.max())
