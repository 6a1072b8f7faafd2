"""Workspace limits, checked over a motion's whole sweep before anything moves (app.sim.limits)."""

from __future__ import annotations

import numpy as np
import pytest

from app.cell import LimitedCell, Waypoint
from app.sim import SimCell
from app.teaching import tool_down


@pytest.fixture(scope="module")
def cell() -> SimCell:
    c = SimCell(seed=2, shape="straight")
    yield c
    c.close()


def _grasp(node: np.ndarray, arm: str = "left", depth: float = 0.004) -> list[Waypoint]:
    R = tool_down(arm)
    return [
        Waypoint(arm, node + [0, 0, 0.08], R),
        Waypoint(arm, node + [0, 0, depth], R, "closed"),
        Waypoint(arm, node + [0, 0, 0.05], R, "closed"),
    ]


def test_a_grasp_of_the_rope_on_the_table_is_within_the_limits(cell: SimCell) -> None:
    assert isinstance(cell, LimitedCell)
    node = cell.ground_truth()[12]
    assert cell.check_motion({"left": _grasp(node)}) is None
    q = cell.joints("left").positions.copy()
    assert np.array_equal(cell.joints("left").positions, q)  # nothing moved


def test_a_waypoint_pushed_under_the_table_is_refused_with_the_limit_and_how_far(cell: SimCell) -> None:
    node = cell.ground_truth()[12]
    R = tool_down("left")
    under = [Waypoint("left", node + [0, 0, 0.08], R), Waypoint("left", node + [0, 0, -0.03], R)]
    refusal = cell.check_motion({"left": under})
    assert refusal is not None and refusal.limit == "table" and refusal.arm == "left"
    assert refusal.waypoint == 1
    assert refusal.by > 0.02  # the worst of the sweep: the hand some 2-3 cm too low
    assert "waypoint 1" in refusal.detail and "mm past" in refusal.detail
    # an open gripper may come down to the rope to grasp it, its fingertips not into the table
    to_rope = [Waypoint("left", node + [0, 0, 0.08], R), Waypoint("left", node + [0, 0, 0.002], R)]
    assert cell.check_motion({"left": to_rope}) is None
    into = [Waypoint("left", node + [0, 0, 0.08], R), Waypoint("left", node + [0, 0, -0.008], R)]
    refusal = cell.check_motion({"left": into})
    assert refusal.limit == "table" and "fingertips" in refusal.detail


def test_the_two_arms_are_checked_together_in_time(cell: SimCell) -> None:
    R_l, R_r = tool_down("left"), tool_down("right")
    meet = {
        "left": [Waypoint("left", [0.0, 0.04, 0.25], R_l)],
        "right": [Waypoint("right", [0.0, -0.04, 0.25], R_r)],
    }
    refusal = cell.check_motion(meet)
    assert refusal is not None and refusal.limit == "arms" and "cm apart" in refusal.detail
    # each alone is fine; one after the other, the first back out of the way, too
    assert cell.check_motion({"left": meet["left"]}) is None
    assert cell.check_motion({"right": meet["right"]}) is None


def test_an_unreachable_pose_is_refused_as_out_of_reach(cell: SimCell) -> None:
    far = [Waypoint("left", [0.0, -1.2, 0.1], tool_down("left"))]
    refusal = cell.check_motion({"left": far})
    assert refusal is not None and refusal.limit == "reach" and refusal.waypoint == 0


def test_teaching_refuses_a_waypoint_moved_under_the_table_and_keeps_it_where_it_was(
    cell: SimCell, tmp_path
) -> None:
    from app.teaching import Station, TeachSession
    from server.library import Library

    cell.reset(2, "straight")
    teach = TeachSession(Station(cell), Library(tmp_path).load())
    teach.start_step("t", "s")
    node = cell.ground_truth()[12]
    R = tool_down("left")
    assert teach.add_waypoint("left", node + [0, 0, 0.08], R, wait=True).ok
    r = teach.move_waypoint(0, node + [0, 0, -0.03])
    assert not r.ok and "mm past" in r.detail and "stays put" in r.detail
    np.testing.assert_allclose(teach.draft.waypoints[0].position, node + [0, 0, 0.08])
    r = teach.add_waypoint("left", node + [0, 0, -0.03], R)
    assert not r.ok and len(teach.draft.waypoints) == 1
    assert teach.move_waypoint(0, node + [0, 0, 0.004]).ok  # down to the rope, to grasp it


def test_a_planned_motion_shows_where_the_arms_are_and_where_grippers_act_before_anything_moves(
    cell: SimCell,
) -> None:
    cell.reset(2, "straight")
    node = cell.ground_truth()[12]
    q = cell.joints("left").positions.copy()
    motion = cell.plan_motion({"left": _grasp(node)})
    assert motion.refusal is None and set(motion.arms) == {"left", "right"}
    left = motion.arms["left"]
    assert left.joints.shape == (len(left.waypoint), 7) and motion.duration > 1.0
    (event,) = motion.events  # the gripper closes once, at waypoint 1, on the rope
    assert event.arm == "left" and event.waypoint == 1 and event.gripper == "closed"
    np.testing.assert_allclose(event.position, node + [0, 0, 0.004])
    tool, _ = cell.kinematics("left").fk(left.joints[int(round(event.time / motion.dt))])
    assert np.linalg.norm(tool - event.position) < 0.005  # the ghost arm is at the grasp then
    assert np.array_equal(cell.joints("left").positions, q)  # nothing moved


class _Floor:
    """A cell whose table check refuses the first waypoint below its floor (m, per waypoint)."""

    def __init__(self, floor: list[float]) -> None:
        self.floor = floor

    def plan_motion(self, trajectories: object, syncs: object = (), check: bool = False) -> object:
        raise NotImplementedError

    def check_motion(self, trajectories: dict[str, list[Waypoint]], syncs: object = ()) -> object:
        from app.cell import Refusal

        for arm, wps in trajectories.items():
            for k, w in enumerate(wps):
                if w.position[2] < self.floor[k] - 1e-12:
                    by = self.floor[k] - w.position[2]
                    return Refusal("table", by, arm, k, 0.0, f"waypoint {k} {by * 1000:.1f} mm under")
        return None


@pytest.mark.parametrize(
    ("at", "by", "raised"),
    [
        (4, 0.019, True),  # where the gripper lets go: raised by up to MAX_RELEASE_LIFT
        (1, 0.019, False),  # where it closes on the rope: a grasp raised 2 cm would miss it
        (1, 0.005, True),  # within MAX_LIFT: height noise of the warp
    ],
)
def test_fit_table_raises_where_a_gripper_lets_go_further_than_where_it_grasps(
    at: int, by: float, raised: bool
) -> None:
    from app.reach import MAX_LIFT, MAX_RELEASE_LIFT, fit_table

    R = tool_down("right")
    path = [
        (0.09, "open"),
        (0.012, "closed"),
        (0.06, "closed"),
        (0.06, "closed"),
        (0.014, "open"),
        (0.09, "open"),
    ]
    wps = [Waypoint("right", (0.3, 0.1 * k, z), R, g) for k, (z, g) in enumerate(path)]
    floor = [0.0] * len(wps)
    floor[at] = path[at][0] + by
    fitted, lifts = fit_table(_Floor(floor), {"right": wps})  # type: ignore[arg-type]
    assert MAX_LIFT < by < MAX_RELEASE_LIFT or by < MAX_LIFT
    if raised:
        assert fitted["right"][at].position[2] >= floor[at] and lifts["right"] == pytest.approx(by + 0.001)
        assert fitted["right"][at - 1].position[2] == pytest.approx(path[at - 1][0] + by + 0.001)
        assert [w.gripper for w in fitted["right"]] == [g for _, g in path]
    else:
        assert fitted["right"][at].position[2] == path[at][0] and lifts["right"] == 0.0


def test_a_one_arm_move_out_of_its_arms_reach_is_made_by_the_other_arm(cell: SimCell) -> None:
    """A right-arm move warped onto the left arm's side of the table (no IK solution for the
    right arm) is made by the left arm: the same positions and grippers, the tool turned half a
    turn about the vertical, within the cell's limits; a move by both arms is left alone."""
    from app.reach import by_the_other_arm

    R = tool_down("right")
    g, p = np.array([0.35, 0.3, 0.012]), np.array([0.35, 0.4, 0.014])
    path = [(g + [0, 0, 0.08], "open"), (g, "closed"), (g + [0, 0, 0.05], "closed")]
    path += [(p + [0, 0, 0.05], "closed"), (p, "open"), (p + [0, 0, 0.08], "open")]
    wps = [Waypoint("right", q, R, s) for q, s in path]
    assert cell.check_motion({"right": wps}) is not None
    swapped = by_the_other_arm(cell, {"right": wps})
    assert swapped is not None
    out, tilts, lifts = swapped
    assert list(out) == ["left"] and cell.check_motion(out) is None
    np.testing.assert_allclose([w.position for w in out["left"]], [q for q, _ in path], atol=0.011)
    assert [w.gripper for w in out["left"]] == [s for _, s in path]
    np.testing.assert_allclose(out["left"][0].rotation, tool_down("left"), atol=1e-9)
    assert by_the_other_arm(cell, {"right": wps, "left": out["left"]}) is None
