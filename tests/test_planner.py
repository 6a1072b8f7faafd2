"""ropecpd.Planner: eq. (12), failure detection, recoveries joining the pool."""

import numpy as np
import pytest
from scipy.spatial.transform import Rotation
from test_similarity import HOOK, LOOP, STRAIGHT, chain, smooth_turn

from ropecpd import Planner, Scenario, Trajectory, Waypoint
from ropecpd.topology import crossings

ZIGZAG = chain(lambda s: np.radians(110) * np.sin(2 * np.pi * 2.5 * s))  # lobes 4 cm apart: a rope can lie so
CROSSING = chain(smooth_turn(np.radians(250), 0.1, 0.9))


def steps():
    grasp = Trajectory(
        [Waypoint("left", [0.0, 0.0, 0.1], np.eye(3)), Waypoint("left", [0.0, 0.0, 0.0], np.eye(3), "closed")]
    )
    return [
        Scenario("straight", STRAIGHT, {"left": grasp}, index=0),
        Scenario("bend", HOOK, index=1),
        Scenario("loop", LOOP, index=2),
        Scenario("crossing", CROSSING, index=3),
    ]


def moved(X, yaw, shift, noise=0.003, seed=0):
    rng = np.random.default_rng(seed)
    return Rotation.from_euler("z", yaw, degrees=True).apply(X) + shift + rng.normal(0, noise, X.shape)


TAUGHT = [("straight", STRAIGHT), ("bend", HOOK), ("loop", LOOP), ("crossing", CROSSING)]


@pytest.mark.parametrize("name,X", TAUGHT)
def test_plan_picks_the_taught_step(name, X):
    d = Planner(steps()).plan(moved(X, 17, [0.04, -0.03, 0.0]))
    assert d.step == name and d.scenario.name == name
    assert not d.needs_recovery
    assert set(d.similarities) == {"straight", "bend", "loop", "crossing"}
    assert d.eta == max(d.similarities.values()) > 0.9
    assert sorted(d.similarities.values())[-2] < 0.8
    assert np.abs(d.registration.points - d.registration.transform(X)).max() < 1e-9


def test_unfamiliar_state_needs_recovery_and_the_recovery_then_plans():
    planner = Planner(steps())
    failure = moved(ZIGZAG, -30, [0.1, 0.0, 0.0])
    d = planner.plan(failure)
    assert d.needs_recovery and d.eta < 0.8
    assert "registration" not in d.__dict__  # a recovery decision is not registered unless asked
    assert d.registration.points.shape == failure.shape and "registration" in d.__dict__
    planner.add(Scenario("zigzag recovery", ZIGZAG, kind="recovery", metadata={"failure": "zigzag"}))
    assert len(planner) == 5
    again = planner.plan(moved(ZIGZAG, -25, [0.08, 0.02, 0.0], seed=1))
    assert again.step == "zigzag recovery" and not again.needs_recovery
    assert again.scenario.kind == "recovery"


def test_decision_trajectories_are_warped_onto_the_current_state():
    G = Rotation.from_euler("z", 10, degrees=True)
    d = Planner(steps()).plan(G.apply(STRAIGHT))
    left = d.trajectories()["left"]
    np.testing.assert_allclose(left.positions, G.apply(d.scenario.trajectories["left"].positions), atol=1e-6)
    assert left.grippers == ("open", "closed")


def test_threshold_decides_needs_recovery():
    Y = moved(HOOK, 5, [0.0, 0.0, 0.0])
    assert not Planner(steps(), threshold=0.8).plan(Y).needs_recovery
    assert Planner(steps(), threshold=1.0).plan(Y).needs_recovery


def test_bad_inputs_raise_clear_errors():
    with pytest.raises(ValueError, match="at least one scenario"):
        Planner([])
    with pytest.raises(ValueError, match="duplicate"):
        Planner([Scenario("a", STRAIGHT), Scenario("a", HOOK)])
    with pytest.raises(ValueError, match="nodes"):
        Planner([Scenario("a", STRAIGHT), Scenario("b", HOOK[:40])])
    planner = Planner(steps())
    with pytest.raises(ValueError, match="nodes"):
        planner.plan(STRAIGHT[:30])
    with pytest.raises(ValueError, match="nodes"):
        planner.add(Scenario("short", STRAIGHT[:30]))
    bad = STRAIGHT.copy()
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        planner.plan(bad)
    with pytest.raises(ValueError, match="threshold"):
        Planner(steps(), threshold=1.5)
    with pytest.raises(ValueError, match="beta"):
        Planner(steps(), beta=0.0)
    assert len(planner) == 4  # failed add left the pool unchanged


def test_among_restricts_the_choice_but_not_the_similarities():
    planner = Planner(steps())
    Y = moved(HOOK, 5, [0.02, 0.0, 0.0])
    free = planner.plan(Y)
    assert free.step == "bend"
    d = planner.plan(Y, among=["straight", "loop"])
    assert d.step in ("straight", "loop") and d.similarities == free.similarities
    assert d.eta == max(d.similarities["straight"], d.similarities["loop"])
    assert d.needs_recovery == (d.eta < planner.threshold)
    assert planner.plan(Y, among=["bend"]).step == "bend"
    with pytest.raises(ValueError, match="no scenario named"):
        planner.plan(Y, among=["bend", "nope"])
    with pytest.raises(ValueError, match="empty"):
        planner.plan(Y, among=[])


def _lifted(X: np.ndarray, later: bool, height: float = 0.012) -> np.ndarray:
    """X with one strand of each of its plan-view crossings lying on the other: the strand met
    later along the chain (``later``) or the earlier one."""
    Z = X.copy()
    Z[:, 2] = 0.0
    for c in crossings(Z):
        seg = c.j if later else c.i
        Z[max(seg - 1, 0) : seg + 3, 2] = height
    return Z


def test_the_planner_never_picks_a_step_whose_crossing_is_the_other_way_round():
    over, under = _lifted(LOOP, later=True), _lifted(LOOP, later=False)
    planner = Planner([Scenario("straight", STRAIGHT), Scenario("loop over", over)])
    from ropecpd import similarity

    assert similarity(over, under) > 0.95  # the same plan view
    d = planner.plan(moved(over, 10, [0.02, 0.0, 0.0], noise=0.002))
    assert d.step == "loop over" and not d.needs_recovery and d.reason == ""
    mirrored = planner.plan(moved(under, 10, [0.02, 0.0, 0.0], noise=0.002))
    assert mirrored.needs_recovery and mirrored.step == "loop over"  # the most similar, not chosen
    assert "crosses otherwise" in mirrored.reason and "loop over" in mirrored.crossed_otherwise
    planner.add(Scenario("loop under", under, kind="recovery"))
    again = planner.plan(moved(under, -5, [0.0, 0.03, 0.0], noise=0.002, seed=3))
    assert again.step == "loop under" and not again.needs_recovery
    # without the rule, plain eq. (12): the plan view alone
    plain = Planner([Scenario("straight", STRAIGHT), Scenario("loop over", over)], crossing_height=None)
    assert not plain.plan(moved(under, 10, [0.02, 0.0, 0.0], noise=0.002)).needs_recovery


def test_strands_side_by_side_are_not_a_crossing():
    # a hairpin: the rope folded back on itself, its two strands 6 mm apart (a tracked chain of a
    # thin rope pressed together), so that 3 mm of noise per node makes the chains cross in plan view
    u = np.linspace(0.0, 1.0, 50)
    x = np.where(u < 0.5, u, 1.0 - u) * 0.9
    y = np.where(u < 0.5, 0.0, 0.006)
    fold = np.stack([x, y, np.zeros(50)], axis=1)
    planner = Planner([Scenario("fold", fold)])
    spurious = 0
    for seed in range(20):
        seen = moved(fold, -20, [0.05, 0.0, 0.0], seed=seed)
        d = planner.plan(seen)
        assert not d.needs_recovery, (seed, d.reason)
        spurious += bool(crossings(seen))
    assert spurious >= 5  # the noisy chains do cross in plan view


def test_a_crossing_seen_only_half_is_no_evidence_either_way():
    # a tracked chain sees a strand lying half on the other 3-6 mm above it where the taught
    # state had it 5 mm above, or not at all: the states still cross alike; a crossing that is
    # certain in one and the other way round in the other does not
    over = _lifted(LOOP, later=True, height=0.005)
    planner = Planner([Scenario("straight", STRAIGHT), Scenario("loop over", over)])
    for h in (0.0, 0.003, 0.006):
        seen = moved(_lifted(LOOP, later=True, height=h), 10, [0.02, 0.0, 0.0], noise=0.0005)
        d = planner.plan(seen)
        assert d.step == "loop over" and not d.needs_recovery, (h, d.reason)
    sure = Planner([Scenario("straight", STRAIGHT), Scenario("loop over", _lifted(LOOP, later=True))])
    mirrored = sure.plan(moved(_lifted(LOOP, later=False), 10, [0.02, 0.0, 0.0], noise=0.0005))
    assert mirrored.needs_recovery and "crosses otherwise" in mirrored.reason


def test_where_a_step_should_leave_the_rope_is_its_end_carried_through_the_warp():
    """``Decision.expected``: the taught end (here the next step's start) moved by the same
    registration as the trajectories: a rope turned and shifted on the table is expected to end
    turned and shifted alike."""
    G = Rotation.from_euler("z", 20, degrees=True)
    shift = np.array([0.05, -0.03, 0.0])
    d = Planner(steps()).plan(G.apply(STRAIGHT) + shift)
    assert d.step == "straight"
    np.testing.assert_allclose(d.expected(HOOK), G.apply(HOOK) + shift, atol=5e-3)


def test_off_course_is_how_far_each_expected_node_lies_from_the_tracked_rope():
    """``off_course``: zero for the rope itself, numbered either way or slid along itself; an
    end laid 8 cm to the side reads 8 cm at the end; bad input is named."""
    from ropecpd.planner import off_course

    assert np.allclose(off_course(LOOP, LOOP), 0.0)
    assert np.allclose(off_course(LOOP, LOOP[::-1]), 0.0)
    assert off_course(LOOP, np.r_[LOOP[1:], LOOP[-1:]])[1:].max() < 1e-9  # node 0 is past the slid end
    moved_end = STRAIGHT.copy()
    moved_end[:10, 1] += 0.08
    off = off_course(STRAIGHT, moved_end)
    assert off[:6] == pytest.approx(np.full(6, 0.08), abs=1e-6) and off[14:].max() < 1e-9
    with pytest.raises(ValueError, match="expected"):
        off_course(np.full_like(STRAIGHT, np.nan), STRAIGHT)
    with pytest.raises(ValueError, match="tracked"):
        off_course(STRAIGHT, STRAIGHT[:1])
