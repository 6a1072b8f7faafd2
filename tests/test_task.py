"""ropecpd.task: Waypoint, Trajectory, Scenario values and their JSON form."""

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation, Slerp

from ropecpd import Scenario, Sync, Trajectory, Waypoint


def wp(pos, yaw=0.0, gripper="open", arm="left"):
    return Waypoint(arm, pos, Rotation.from_euler("z", yaw, degrees=True).as_matrix(), gripper)


def test_waypoint_validates_its_fields():
    R = np.eye(3)
    with pytest.raises(ValueError, match="arm"):
        Waypoint("middle", [0, 0, 0], R)
    with pytest.raises(ValueError, match="gripper"):
        Waypoint("left", [0, 0, 0], R, "half")
    with pytest.raises(ValueError, match="NaN"):
        Waypoint("left", [0, np.nan, 0], R)
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        Waypoint("left", [0, 0], R)
    with pytest.raises(ValueError, match="orthonormal"):
        Waypoint("left", [0, 0, 0], 2 * R)
    with pytest.raises(ValueError, match="reflection"):
        Waypoint("left", [0, 0, 0], np.diag([1.0, 1.0, -1.0]))


def test_waypoint_accepts_a_scalar_last_quaternion():
    q = Rotation.from_euler("x", 30, degrees=True).as_quat()  # [x, y, z, w]
    w = Waypoint("right", [0.1, 0.2, 0.3], q, "closed")
    np.testing.assert_allclose(w.rotation, Rotation.from_quat(q).as_matrix(), atol=1e-12)
    np.testing.assert_allclose(w.to_dict()["rotation"], q, atol=1e-12)


def test_values_are_immutable():
    w = wp([0.1, 0.0, 0.2])
    with pytest.raises(ValueError):
        w.position[0] = 1.0
    s = Scenario("s", np.zeros((5, 3)) + np.arange(5)[:, None], metadata={"a": 1})
    with pytest.raises(ValueError):
        s.state[0, 0] = 3.0
    with pytest.raises(TypeError):
        s.metadata["a"] = 2  # type: ignore[index]


def test_trajectory_interpolates_linearly_and_slerps():
    tr = Trajectory([wp([0, 0, 0], 0), wp([0.1, 0, 0], 90)])
    s = tr.sample(spacing=0.025)
    assert len(s) == 5
    np.testing.assert_allclose(s.positions[:, 0], [0, 0.025, 0.05, 0.075, 0.1], atol=1e-12)
    ref = Slerp([0, 1], Rotation.from_euler("z", [[0], [90]], degrees=True))([0.5]).as_matrix()[0]
    np.testing.assert_allclose(s.rotations[2], ref, atol=1e-12)
    assert list(s.waypoint) == [0, -1, -1, -1, 1]


def test_gripper_events_happen_at_their_waypoints():
    tr = Trajectory(
        [
            wp([0, 0, 0.2]),
            wp([0, 0, 0.0], gripper="closed"),
            wp([0.2, 0, 0.1], gripper="closed"),
            wp([0.2, 0, 0.0], gripper="open"),
        ]
    )
    s = tr.sample(spacing=0.05)
    changes = [i for i in range(1, len(s)) if s.grippers[i] != s.grippers[i - 1]]
    assert all(s.waypoint[i] >= 0 for i in changes)
    assert [s.waypoint[i] for i in changes] == [1, 3]


def test_sample_by_count_shares_samples_by_length():
    tr = Trajectory([wp([0, 0, 0]), wp([0.3, 0, 0]), wp([0.4, 0, 0])])
    s = tr.sample(count=11)
    assert len(s) == 11
    assert (s.waypoint >= 0).sum() == 3
    # the 8 samples beyond the waypoints go 6 : 2 to the 0.3 m and the 0.1 m segment
    k = list(s.waypoint).index(1)
    assert k == 7 and len(s) - 1 - k == 3
    with pytest.raises(ValueError, match="at least the number of waypoints"):
        tr.sample(count=2)
    with pytest.raises(ValueError, match="not both"):
        tr.sample(spacing=0.1, count=5)


def test_trajectory_needs_one_arm_and_some_waypoints():
    with pytest.raises(ValueError, match="at least one"):
        Trajectory([])
    with pytest.raises(ValueError, match="arm"):
        Trajectory([wp([0, 0, 0]), wp([0, 0, 0], arm="right")])


def _scenario():
    state = np.column_stack([np.linspace(-0.5, 0.5, 50), np.zeros(50), np.zeros(50)])
    return Scenario(
        name="left bend",
        state=state,
        trajectories={
            "left": Trajectory([wp([0.3, 0, 0.1], 10), wp([0.3, 0, 0.0], 10, "closed")]),
            "right": Trajectory([wp([-0.3, 0, 0.1], -45, arm="right")]),
        },
        kind="step",
        index=1,
        metadata={"task": "knot", "taught_at": "2026-12-13T00:00:00Z"},
        syncs=(Sync("right", 0, "left", 1),),
        time=1.8e9,
    )


def test_scenario_round_trips_through_json():
    s = _scenario()
    d = json.loads(json.dumps(s.to_dict()))
    assert d["rotation_format"] == "quaternion_xyzw"
    back = Scenario.from_dict(d)
    assert back == s
    np.testing.assert_array_equal(back.state, s.state)
    left, left_back = s.trajectories["left"], back.trajectories["left"]
    np.testing.assert_allclose(left_back.rotations, left.rotations, atol=1e-12)


def test_scenario_from_dict_accepts_matrices():
    s = _scenario()
    d = s.to_dict()
    for tr in d["trajectories"].values():
        for w in tr["waypoints"]:
            w["rotation"] = Rotation.from_quat(w["rotation"]).as_matrix().tolist()
    d["rotation_format"] = "matrix"
    assert Scenario.from_dict(d) == s


def test_scenario_rejects_bad_input():
    with pytest.raises(ValueError, match="name"):
        Scenario("", np.zeros((3, 3)))
    with pytest.raises(ValueError, match="kind"):
        Scenario("a", np.ones((3, 3)), kind="other")
    with pytest.raises(ValueError, match="NaN"):
        Scenario("a", np.full((3, 3), np.nan))
    with pytest.raises(ValueError, match="holds waypoints of arm"):
        Scenario("a", np.ones((3, 3)), trajectories={"right": Trajectory([wp([0, 0, 0])])})
    with pytest.raises(ValueError, match="JSON"):
        Scenario("a", np.ones((3, 3)), metadata={"x": object()})
    with pytest.raises(ValueError, match="index"):
        Scenario("a", np.ones((3, 3)), index=-1)
    with pytest.raises(ValueError, match="missing"):
        Scenario.from_dict({"name": "a"})


def _two_arms(syncs, left=3, right=2):
    state = np.column_stack([np.linspace(-0.5, 0.5, 10), np.zeros(10), np.zeros(10)])
    trajectories = {
        "left": Trajectory([wp([0.3, 0, 0.1 * k]) for k in range(left)]),
        "right": Trajectory([wp([-0.3, 0, 0.1 * k], arm="right") for k in range(right)]),
    }
    return Scenario("two arms", state, trajectories, syncs=syncs)


def test_a_sync_joins_two_arms_and_names_existing_waypoints():
    s = _two_arms((Sync("right", 1, "left", 2), Sync("left", 2, "right", 0)))
    assert s.syncs[0].after_waypoint == 2
    with pytest.raises(ValueError, match="both are"):
        Sync("left", 0, "left", 1)
    with pytest.raises(ValueError, match="integer"):
        Sync("left", -1, "right", 0)
    with pytest.raises(ValueError, match="no waypoint 2"):
        _two_arms((Sync("right", 2, "left", 0),))
    with pytest.raises(ValueError, match="no waypoint 0"):
        Scenario(
            "one arm",
            np.ones((3, 3)),
            {"left": Trajectory([wp([0, 0, 0])])},
            syncs=(Sync("left", 0, "right", 0),),
        )


def test_syncs_that_wait_in_a_circle_are_refused():
    # right 1 waits for left 1, left 1 waits for right 1: neither can start
    with pytest.raises(ValueError, match="circle"):
        _two_arms((Sync("right", 1, "left", 1), Sync("left", 1, "right", 1)))
    # through the order of an arm's own waypoints: left 1 waits for right 1, right 0 for left 2
    with pytest.raises(ValueError, match="circle"):
        _two_arms((Sync("left", 1, "right", 1), Sync("right", 0, "left", 2)))
    # waiting one way after the other is fine: right 1 after left 0, left 2 after right 1
    _two_arms((Sync("right", 1, "left", 0), Sync("left", 2, "right", 1)))


def test_a_scenario_without_syncs_or_time_reads_as_before():
    d = _scenario().to_dict()
    for key in ("syncs", "failure", "time"):
        del d[key]
    back = Scenario.from_dict(d)
    assert back.syncs == () and back.time is None and back.failure is None
