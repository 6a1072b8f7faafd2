"""A rope that can be knotted: strands never pass through each other or through a gripper, and a
loose overhand knot lies still (``bench/rope_crossing.py`` explains the pass-through criterion
and measures it at other settings)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from app.cell import Sync, Waypoint
from app.sim import SimCell, SimConfig
from app.sim.shapes import overhand_knot
from app.teaching import tool_down
from bench.rope_crossing import MODES, CrossingWatch, Hold, draw_ends_apart, pulls, run
from ropecpd import topology


def _strands(z_upper: float) -> np.ndarray:
    """(20, 3) two straight strands crossing at the origin: nodes 0-9 along x at height 0, nodes
    10-19 along y at ``z_upper`` (joined end to end, as one chain)."""
    s = np.linspace(-0.09, 0.09, 10)
    a = np.column_stack([s, np.zeros(10), np.zeros(10)])
    b = np.column_stack([np.full(10, 0.003), s[::-1], np.full(10, z_upper)])
    return np.vstack([a, b])


def test_a_strand_pushed_down_through_another_counts_as_a_pass_through() -> None:
    watch = CrossingWatch()
    for z in np.linspace(0.02, -0.02, 9):  # the upper strand sinks through the lower one
        watch.see(_strands(z))
    assert watch.flips == 1
    lying = CrossingWatch()
    for z in np.linspace(0.02, 0.016, 9):  # it settles onto it
        lying.see(_strands(z))
    assert lying.flips == 0 and lying.followed == 8
    assert lying.min_height == pytest.approx(0.016)


def test_strands_dragged_over_and_under_one_another_never_pass_through() -> None:
    cfg = SimConfig()
    drags = run(cfg, 100, first_seed=0)
    assert {d.mode for d in drags} == set(MODES)
    assert sum(d.flips for d in drags) == 0
    # they met: a drag ends with a strand across another, and contact was made; a leg held less
    # than a centimetre up may push the strand ahead of it over the table instead of riding over
    # it (4 of the 100, lifts 5-9 mm), and every drag lifted more, or under a bridge, crosses
    assert all(d.end_crossings > 0 for d in drags if d.mode == "under" or d.lift >= 0.01)
    assert sum(d.end_crossings > 0 for d in drags) >= 90
    assert min(d.min_height for d in drags) < 2.5 * cfg.rope_radius
    # and no sphere went deeper into another than a quarter of their two radii (touching: 2 r)
    assert min(d.min_gap for d in drags) > 1.25 * cfg.rope_radius


def test_a_knot_pulled_tight_keeps_its_strands_on_one_another() -> None:
    # rope drawn through a crossing under tension: a strand colliding as spheres sank level with
    # the one under it through the gap between two of its spheres (seeds 0-7, 7.1-7.9 mm apart at
    # a crossing); as capsules no strand comes within a radius of level
    cfg = SimConfig()
    out = pulls(cfg, 3, first_seed=0)
    assert all(p.kept for p in out)
    assert sum(p.followed for p in out) > 0 and sum(p.sunk for p in out) == 0
    assert min(p.min_height for p in out) > 1.5 * cfg.rope_radius
    assert sum(p.flips for p in out) == 0


def test_a_loose_overhand_knot_lies_still_for_ten_seconds() -> None:
    cfg = SimConfig()
    nodes = overhand_knot(n_nodes=cfg.rope_nodes, length=cfg.rope_length, radius=cfg.rope_radius)
    assert topology.knot_type(nodes) == "trefoil"
    with SimCell(cfg) as cell:
        cell.reset(3, nodes=nodes)  # laid, then settled for settle_time
        start = cell.ground_truth()
        assert topology.knot_type(start) == "trefoil"
        for _ in range(9):
            cell.step(1.0)
            assert topology.knot_type(cell.ground_truth()) == "trefoil"
        before = cell.ground_truth()
        fastest = 0.0
        for _ in range(int(round(1.0 / cfg.time_step))):
            prev = cell.ground_truth()
            cell.step(cfg.time_step)
            fastest = max(fastest, float(np.linalg.norm(cell.ground_truth() - prev, axis=1).max()))
        end = cell.ground_truth()
        gaps = cell.link_gaps()
    assert topology.knot_type(end) == "trefoil"
    assert np.linalg.norm(end.mean(axis=0) - start.mean(axis=0)) < 0.01  # no drift
    assert np.linalg.norm(end - start, axis=1).max() < 0.02
    assert np.linalg.norm(end - before, axis=1).max() < 0.002  # still: under 2 mm/s over the last second
    assert fastest / cfg.time_step < 0.05  # no node jitters faster than 5 cm/s (no explosion)
    assert gaps.max() < 0.001
    assert end[:, 2].min() > cfg.rope_radius - 0.001 and end[:, 2].max() < 4 * cfg.rope_radius


def _into_fingers(gripper_contact: bool) -> tuple[np.ndarray, float]:
    """A straight strand along x, dragged 12 cm in +y at 0.2 m/s (held at nodes 12 and 37) into
    the left arm's closed fingers, which stand 6 cm beside it with their tips 5 mm above the
    table. Returns the final rope (50, 3) and the fingers' y."""
    cfg = SimConfig(gripper_contact=gripper_contact)
    n = cfg.rope_nodes
    xy = np.column_stack([(np.arange(n) + 0.5) / n - 0.5, np.zeros(n)])
    with SimCell(cfg) as cell:
        cell.reset(2, nodes=xy)
        kin = cell.kinematics("left")
        sol = kin.ik(np.array([0.0, 0.06, 0.012]), tool_down("left"), q0=cell.joints("left").positions)
        assert sol.success
        cell.close_gripper("left")  # closes on nothing: the arm is far from the rope
        cell.teleport("left", sol.q)
        cell.step(0.3)
        fingers_y = float(cell.pose("left").position[1])
        holds = [Hold(cell, 12), Hold(cell, 37)]
        steps = int(round(0.12 / 0.2 / cfg.time_step))
        for k in range(1, steps + 1):
            for h in holds:
                h.move(h.start + [0.0, 0.12 * k / steps, 0.0])
            cell.step(cfg.time_step)
        cell.step(0.3)
        return cell.ground_truth(), fingers_y


def test_a_strand_dragged_into_a_gripper_does_not_pass_through_it() -> None:
    rope, fingers_y = _into_fingers(gripper_contact=True)
    middle = np.abs(rope[:, 0]) < 0.03
    assert rope[middle, 1].max() < fingers_y  # caught behind the fingers
    ghost, _ = _into_fingers(gripper_contact=False)  # the shipped tasks' setting: fingers pass through
    assert ghost[np.abs(ghost[:, 0]) < 0.03, 1].min() > fingers_y


# --------------------------------------------------------------------------------------------
# The moves a knot needs: grasp, lift, place, and one arm holding a strand up while the other
# passes the free end under it, through cell.execute with syncs.

HOLD, END = 19, 47  # the node the left arm holds up, the node near the free end the right arm takes
LIFT = 0.25  # how high the left arm holds its strand, metres


def _corner_rope(n: int = 50) -> np.ndarray:
    """(n, 2) a rope along +x at y = 0.2, turning down along -y at x = -0.1, then along +x at
    y = -0.2 to its free end: the strand along y is the one held up."""
    pts = np.array([[-0.42, 0.2], [-0.15, 0.2], [-0.1, 0.15], [-0.1, -0.15], [-0.05, -0.2], [0.5, -0.2]])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(pts, axis=0), axis=1))]
    at = (np.arange(n) + 0.5) / n
    return np.column_stack([np.interp(at, s, pts[:, 0]), np.interp(at, s, pts[:, 1])])


def _pass_under(cell: SimCell, place_x: float = -0.25) -> tuple[dict[str, list[Waypoint]], list[Sync]]:
    """The left arm grasps node HOLD and lifts it LIFT; once it is up, the right arm, holding node
    END 3 cm up, passes it along -x under the lifted strand (2 cm on the table's -y side of the
    grasp) to ``place_x``, lays it down, lets go and slides back out the way it came (its fingers
    turned to straddle the strand it drags); then the left arm lays its strand down over it."""
    X = cell.ground_truth()
    down_l = tool_down("left")
    down_r = tool_down("right") @ Rotation.from_euler("z", np.pi / 2).as_matrix()
    g, e = X[HOLD] + [0, 0, 0.004], X[END] + [0, 0, 0.004]
    low, y, start = 0.03, -0.02, 0.05

    def left(p: np.ndarray, gripper: str = "closed") -> Waypoint:
        return Waypoint("left", p, down_l, gripper)

    def right(p: np.ndarray | list[float], gripper: str = "closed") -> Waypoint:
        return Waypoint("right", np.asarray(p, dtype=float), down_r, gripper)

    moves = {
        "left": [
            left(g + [0, 0, 0.08], "open"),
            left(g, "open"),
            left(g),  # 2: grasp
            left(g + [0, 0, LIFT]),  # 3: lift, and hold
            left(g + [0, 0, 0.02]),  # 4: lower (waits for the right arm to be out)
            left(g, "open"),  # 5: place
            left(g + [0, 0, 0.15], "open"),
        ],
        "right": [
            right(e + [0, 0, 0.08], "open"),
            right(e, "open"),
            right(e),  # 2: grasp
            right(e + [0, 0, low]),  # 3: lift
            right([start, y, low]),  # 4: beside the lifted strand (waits for the lift)
            right([place_x, y, low]),  # 5: under it, beyond
            right([place_x, y, e[2]]),
            right([place_x, y, e[2]], "open"),  # 7: place
            right([start, y, low], "open"),  # 8: back out
            right([start, y - 0.05, 0.2], "open"),
        ],
    }
    syncs = [Sync("right", 4, "left", 3), Sync("left", 4, "right", 8)]
    return moves, syncs


def test_one_arm_holds_a_strand_up_while_the_other_passes_the_free_end_under_it() -> None:
    with SimCell(SimConfig(gripper_contact=True)) as cell:
        cell.reset(1, nodes=_corner_rope())
        moves, syncs = _pass_under(cell)
        assert cell.check_motion(moves, syncs) is None  # within reach, the arms apart, above the table
        lying = cell.ground_truth()[:, 2].max()  # the rope's centres, lying on the table
        lifted = cell.ground_truth()[HOLD, 2] + 0.004 + LIFT
        watch, early = CrossingWatch(), []
        up: set[int] = set()  # nodes held clear of the table (two diameters) while the end passed

        def tick() -> None:
            rope = cell.ground_truth()
            watch.see(rope)
            tool = cell.pose("right").position
            passing = tool[0] < 0.04 and tool[1] > -0.1 and tool[2] < 0.1
            if passing and cell.pose("left").position[2] < lifted - 0.01:
                early.append(cell.time)  # the right arm went under before the strand was up
            if passing:
                up.update(np.flatnonzero(rope[:, 2] > lying + 4 * cell.config.rope_radius).tolist())

        out = cell.execute(moves, syncs=syncs, on_tick=tick, tick_every=cell.config.time_step)
        final = cell.ground_truth()
    assert out.status == "reached", out.detail
    grasps = [(e.arm, e.grasped) for e in out.events if e.gripper == "closed"]
    assert grasps == [("left", True), ("right", True)]
    assert not early
    assert watch.flips == 0  # nothing passed through anything on the way
    # the strand the right arm dragged now lies under the one the left arm held up: a crossing
    # whose upper segment was held clear of the table while the end passed, whose lower one lies
    # beyond the held strand, towards the free end
    assert HOLD in up
    under = [c for c in topology.crossings(final) if {c.over, c.over + 1} & up and c.under >= HOLD + 12]
    assert under, (topology.crossings(final), sorted(up))


def test_a_two_arm_move_out_of_reach_is_refused_before_anything_moves() -> None:
    with SimCell(SimConfig(gripper_contact=True)) as cell:
        cell.reset(1, nodes=_corner_rope())
        moves, syncs = _pass_under(cell, place_x=-0.95)  # the right arm cannot reach that far
        refusal = cell.check_motion(moves, syncs)
        assert refusal is not None and refusal.limit == "reach"
        assert (refusal.arm, refusal.waypoint) == ("right", 5)
        rope, time = cell.ground_truth(), cell.time
        joints = {arm: cell.joints(arm).positions for arm in cell.arms}
        out = cell.execute(moves, syncs=syncs)
        assert (out.status, out.arm, out.waypoint) == ("ik_failed", "right", 5)
        assert "waypoint 5" in out.detail
        assert cell.time == time and not out.events
        np.testing.assert_array_equal(cell.ground_truth(), rope)
        for arm in cell.arms:
            np.testing.assert_array_equal(cell.joints(arm).positions, joints[arm])


def pull_ends_apart(cell: SimCell, distance: float, speed: float = 0.05) -> np.ndarray:
    """Hold the rope's two end capsules and draw them ``distance`` metres further apart along the
    line through them, on the table, at ``speed`` m/s each; let go, settle. The final rope (N, 3)."""
    steps = int(np.ceil(0.5 * distance / speed / cell.config.time_step))
    draw_ends_apart(cell, 0.5 * distance, np.arange(1, steps + 1) / steps)
    cell.step(0.5)
    return cell.ground_truth()


def test_a_loose_overhand_knot_stays_a_trefoil_when_its_ends_are_pulled_ten_centimetres_apart() -> None:
    cfg = SimConfig()
    nodes = overhand_knot(n_nodes=cfg.rope_nodes, length=cfg.rope_length, radius=cfg.rope_radius)
    with SimCell(cfg) as cell:
        cell.reset(3, nodes=nodes)
        before = cell.ground_truth()
        after = pull_ends_apart(cell, 0.10)
    assert np.linalg.norm(after[-1] - after[0]) >= np.linalg.norm(before[-1] - before[0]) + 0.08
    assert topology.knot_type(after) == "trefoil"


def test_a_knot_task_is_judged_by_topology_alone() -> None:
    from app.tasks import TaskSpec, judge

    knot = overhand_knot()
    spec = TaskSpec("tie", (), knot="trefoil", tracker="crossing")
    far = np.column_stack([np.linspace(-0.5, 0.5, 50), np.zeros(50), np.full(50, 0.008)])
    tied = judge(spec, far, knot, tol=0.01)  # far from the goal's shape, yet tied
    assert tied.success and tied.knot == "trefoil" and "not judged" in tied.detail
    untied = judge(spec, knot, far, tol=10.0)
    assert not untied.success and untied.knot == "unknot"


def test_the_knot_tasks_moves_tie_a_trefoil_that_stays_one_with_its_ends_pulled_apart() -> None:
    from app.scenes import training_rope
    from app.tasks import move_waypoints, spec

    with SimCell(SimConfig()) as cell:
        cell.reset(0, nodes=training_rope(cell.config.rope_nodes, cell.config.rope_length))
        for move in spec("knot").moves:  # each move from the simulator's rope, as the teacher's
            wps = [Waypoint(move.arm, p, R, g) for p, R, g in move_waypoints(move, cell.ground_truth())]
            trajectories = {move.arm: wps}
            assert cell.check_motion(trajectories) is None  # within the cell's limits
            assert cell.execute(trajectories).status == "reached"
            cell.park()
        tied = cell.ground_truth()
        pulled = pull_ends_apart(cell, 0.10)
    for X in (tied, pulled):
        assert topology.knot_type(X) == "trefoil"
        found = topology.crossings(X)
        assert len(found) == 3  # the knot's own three crossings, one strand lying on the other
        assert min(c.height for c in found) > 0.5 * SimConfig().rope_radius


def test_a_grasp_counted_along_the_rope_takes_the_nearer_of_the_two_nodes_so_far_in() -> None:
    from app.scenes import to_table
    from app.tasks import Move, grasp_node

    # a rope folded back on itself: nodes 0-29 along x, 30-49 back beside them; node 17 lies
    # nearer the end at node 49 than the end at node 0, yet it is node 17 that lies there
    X = np.zeros((50, 3))
    X[:30, 0] = 0.02 * np.arange(30)
    X[30:, 0], X[30:, 1] = 0.58 - 0.02 * np.arange(20), 0.05
    train = np.linalg.inv(to_table(np.eye(2)))  # table to training frame
    for k, other in ((17, 32), (32, 17)):
        p = tuple(X[k, :2] @ train)
        assert grasp_node(Move("m", "left", grasp=p, place=p, from_end=17), X) == k != other
