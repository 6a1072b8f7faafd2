"""A rope that can be knotted: strands never pass through each other or through a gripper, and a
loose overhand knot lies still (``bench/rope_crossing.py`` explains the pass-through criterion
and measures it at other settings)."""

from __future__ import annotations

import numpy as np
import pytest

from app.sim import SimCell, SimConfig
from app.sim.shapes import overhand_knot
from app.teaching import tool_down
from bench.rope_crossing import MODES, CrossingWatch, Hold, run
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
    # they met: every drag ends with a strand across another, and contact was made
    assert all(d.end_crossings > 0 for d in drags)
    assert min(d.min_height for d in drags) < 2.5 * cfg.rope_radius
    # and no sphere went deeper into another than a quarter of their two radii (touching: 2 r)
    assert min(d.min_gap for d in drags) > 1.25 * cfg.rope_radius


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
