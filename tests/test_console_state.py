"""The console's state without a browser: scene updates, the arms' drawing, replaying a recovery
and renaming or deleting it from Review."""

from __future__ import annotations

import time
from types import SimpleNamespace

import numpy as np
import pytest
from viser import transforms as tf

from server.library import LibraryError
from tests.test_console_browser import _free_port, _until


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory):
    from app.console import Console

    c = Console.start(
        port=_free_port(), service_port=_free_port(), recordings=tmp_path_factory.mktemp("lib"), seed=2
    )
    yield c
    c.close()


def _tangle() -> np.ndarray:
    t = np.linspace(0, 2 * np.pi, 50)
    return np.stack([0.1 * np.cos(t), 0.1 * np.sin(2 * t), 0.01 + 0.05 * np.sin(t)], axis=1)


@pytest.fixture(scope="module")
def failure(console) -> str:
    """A taught step 's1' of 'demo', a failure on a tangled rope, and a recovery taught for it
    (two left waypoints, the gripper closing at the second); the failure's id."""
    teach = console.teach
    teach.start_step("demo", "s1")
    here = console.station.cell.pose("left")
    assert teach.add_waypoint("left", here.position + [0, 0, -0.05], here.rotation).ok
    teach.save()
    plan = console.library.plan("demo", _tangle())
    assert plan.needs_recovery and plan.failure
    teach.start_recovery("demo", plan.failure, name="untangle")
    assert teach.add_waypoint("left", here.position + [0.05, 0, -0.05], here.rotation).ok
    assert teach.add_waypoint("left", here.position + [0.1, -0.05, -0.12], here.rotation, "closed").ok
    assert teach.wait_arms()  # the arm there and holding still
    teach.save()
    console._refresh_review()
    return plan.failure


def test_scene_updates_carry_new_clouds_with_their_age(console) -> None:
    _until("a few scene updates", lambda: len(console.updates) > 5)
    ups = list(console.updates)[-5:]
    assert all(b.cell_time > a.cell_time for a, b in zip(ups, ups[1:], strict=False))
    assert all(u.points > 1000 and u.nodes == 50 for u in ups)  # the 680 x 510 camera's clouds
    assert all(u.age is not None and 0 < u.age < 5 for u in ups)


def test_arm_drawing_poses_each_link_as_the_urdf_does(console) -> None:
    drawing = console._arm_drawing["left"]
    urdf = console.urdf["left"]
    rng = np.random.default_rng(1)
    q = np.concatenate([rng.uniform(-1, 1, 7), [0.02]])
    drawing.update(q)
    urdf._urdf.update_cfg(q)
    for joint, frame in zip(urdf._joint_map_values, urdf._joint_frames, strict=True):
        T = urdf._urdf.get_transform(joint.child, joint.parent, collision_geometry=False)
        np.testing.assert_allclose(frame.position, T[:3, 3], atol=1e-9)
        R = tf.SO3(np.asarray(frame.wxyz)).as_matrix()
        np.testing.assert_allclose(R, T[:3, :3], atol=1e-9)


def test_a_recovery_is_replayed_by_the_arms_in_the_scene(console, failure) -> None:
    cell = console.station.cell
    q_before = cell.joints("left").positions.copy()
    summary = console.replay(failure, speed=1.0)
    assert "untangle" in summary
    frames = console.replaying
    assert set(frames.joints) == {"left"} and frames.missed["left"] == 0
    assert console.replay_frame == len(frames.times) - 1  # every frame drawn
    kin = cell.kinematics("left")
    reached = np.array([kin.fk(q[:7])[0] for q in frames.joints["left"]])
    assert np.abs(reached - frames.tools["left"]).max() < 2e-3  # the arm follows the trajectory
    step = console.library.recovery("demo", "untangle")
    P = step.waypoints["left"][0]
    assert np.linalg.norm(reached[-1] - P[-1]) < 2e-3  # and ends at the last waypoint
    assert min(np.linalg.norm(reached - P[0], axis=1)) < 5e-3  # through the first
    assert frames.joints["left"][0, 7] > 0 and frames.joints["left"][-1, 7] == 0  # closes at the end
    np.testing.assert_allclose(console._ghost["left"]._last, frames.joints["left"][-1])  # drawn
    assert not console._ghost_root["left"].visible  # hidden again afterwards
    # the cell did not move: the replay's poses are tens of centimetres away, while the live arm,
    # held under position control as the scene loop steps, settles by about 1e-3 rad
    assert np.abs(cell.joints("left").positions - q_before).max() < 1e-2
    assert np.abs(frames.joints["left"][:, :7] - q_before[:7]).max() > 0.1  # which the replay would show


def test_review_renames_and_deletes_a_recovery_through_the_library(console, failure) -> None:
    console.failure_pick.value = failure
    console.relabel.value = "loosen"
    console._recovery_edit("relabel")
    assert console.library.failure("demo", failure).recovery == "loosen"
    assert "loosen" in console.failure_text.content
    console.relabel.value = "s1"  # taken by the step
    with pytest.raises(LibraryError, match="already"):
        console._recovery_edit("relabel")
    console.relabel.value = ""
    with pytest.raises(ValueError, match="new name"):
        console._recovery_edit("relabel")
    # through the GUI's guard: a notification, never an exception
    console._guard(lambda _: console._recovery_edit("relabel"))(SimpleNamespace(client=None))
    assert "new name" in console.last_error
    console._recovery_edit("delete")
    assert console.library.failure("demo", failure).recovery is None
    assert console.library.task("demo").recoveries == []
    with pytest.raises(ValueError, match="no recovery"):
        console.replay(failure)
    console._guard(lambda _: console._review("replay"))(SimpleNamespace(client=None))
    _until("the replay action to end", lambda: "Replaying the recovery" in console.finished)
    time.sleep(0.1)
    assert "no recovery" in console.last_error
