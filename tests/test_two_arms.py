"""Two arms in time: a step says where one arm waits for the other (``ropecpd.Sync``); the cell
honours it, the task loop keeps it when it warps and cuts the motion into parts, and teaching
makes it from the operator's "wait for the other arm"."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.cell import Sync, Waypoint
from app.loop import Repeater
from app.sim import SimCell
from app.teaching import Station, TeachSession, tool_down
from server.library import Library, read_task


@pytest.fixture(scope="module")
def cell() -> SimCell:
    c = SimCell(seed=4, shape="straight")
    yield c
    c.close()


def _wps(arm: str, points: list[list[float]], grippers: list[str]) -> list[Waypoint]:
    R = tool_down(arm)
    return [Waypoint(arm, p, R, g) for p, g in zip(points, grippers, strict=True)]


def _moves() -> dict[str, list[Waypoint]]:
    """The left arm goes a long way and closes at its end; the right arm is near its first
    waypoint and closes at its second."""
    return {
        "left": _wps("left", [[0.3, 0.1, 0.3], [-0.3, 0.1, 0.3]], ["open", "closed"]),
        "right": _wps("right", [[0.05, -0.15, 0.4], [0.05, -0.15, 0.35]], ["open", "closed"]),
    }


def _event_time(outcome, arm: str) -> float:
    return next(e.time for e in outcome.events if e.arm == arm)


def test_the_cell_holds_an_arm_until_the_waypoint_it_waits_for_is_reached(cell: SimCell) -> None:
    cell.reset(4, "straight")
    free = cell.execute(_moves())
    assert free.ok, free.detail
    assert _event_time(free, "right") < _event_time(free, "left")  # each arm on its own time
    cell.reset(4, "straight")
    synced = cell.execute(_moves(), syncs=[Sync("right", 1, "left", 1)])
    assert synced.ok, synced.detail
    gripper = cell.config.gripper_time
    # the right arm starts towards its waypoint 1 only once the left one is there, gripper acted
    assert _event_time(synced, "right") >= _event_time(synced, "left") + gripper
    assert synced.duration > free.duration


def test_the_cell_refuses_syncs_that_name_no_waypoint_or_wait_in_a_circle(cell: SimCell) -> None:
    cell.reset(4, "straight")
    with pytest.raises(ValueError, match="no waypoint 2"):
        cell.execute(_moves(), syncs=[Sync("right", 2, "left", 0)])
    with pytest.raises(ValueError, match="circle"):
        cell.execute(_moves(), syncs=[Sync("right", 1, "left", 1), Sync("left", 1, "right", 1)])


def test_a_wait_taught_by_the_operator_is_saved_warped_and_repeated(cell: SimCell, tmp_path: Path) -> None:
    cell.reset(4, "straight")
    station = Station(cell)
    library = Library(tmp_path).load()
    teach = TeachSession(station, library)
    teach.start_step("pair", "hand-over")
    R_left, R_right = tool_down("left"), tool_down("right")
    assert teach.add_waypoint("left", [0.3, 0.1, 0.3], R_left).ok
    assert teach.add_waypoint("left", [-0.3, 0.1, 0.3], R_left, "closed").ok
    assert teach.add_waypoint("right", [0.05, -0.15, 0.4], R_right).ok
    assert not teach.set_wait(0).ok  # the right arm has nothing before the left's first waypoint
    assert teach.add_waypoint("right", [0.05, -0.15, 0.35], R_right, "closed").ok
    assert teach.set_wait(3).ok  # the right arm's second waypoint waits for the left's last one
    teach.wait_arms()
    scenario = teach.save()
    assert scenario.syncs == (Sync("right", 1, "left", 1),)
    # the file keeps it (format 2) and loads it back
    assert read_task(tmp_path / "pair.mcap").steps[0].syncs == scenario.syncs

    cell.reset(4, "straight")
    station.restart_tracking()
    repeater = Repeater(station, library)
    rp = repeater.plan("pair")
    assert rp.plan.syncs == scenario.syncs and not rp.plan.needs_recovery
    (y,) = rp.syncs  # on the sampled trajectories: the same waypoints, as samples
    np.testing.assert_allclose(
        rp.trajectories["left"][y.after_waypoint].position, rp.plan.trajectories["left"].positions[1]
    )
    np.testing.assert_allclose(
        rp.trajectories["right"][y.waypoint].position, rp.plan.trajectories["right"].positions[1]
    )
    # run as one motion, the rope tracked as it runs
    events: list = []
    execute = cell.execute

    def spy(*args, **kwargs):
        out = execute(*args, **kwargs)
        events.extend(out.events)
        return out

    cell.execute = spy  # type: ignore[method-assign]
    try:
        report = repeater.execute(rp)
    finally:
        del cell.execute
    assert report.status == "done", report.detail
    times = {e.arm: e.time for e in events}
    assert times["right"] >= times["left"] + cell.config.gripper_time  # the right arm still waited
