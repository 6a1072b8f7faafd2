"""The console's state without a browser: scene updates, the arms' drawing, one action at a time,
the token, replaying a recovery and renaming or deleting it from Review."""

from __future__ import annotations

import sys
import threading
from types import SimpleNamespace

import numpy as np
import pytest

import ropecpd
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
    console.review_panel.refresh()
    return plan.failure


def test_scene_updates_carry_new_clouds_with_their_age(console) -> None:
    _until("a few scene updates", lambda: len(console.scene.updates) > 5)
    ups = list(console.scene.updates)[-5:]
    assert all(b.cell_time > a.cell_time for a, b in zip(ups, ups[1:], strict=False))
    assert all(u.points > 1000 and u.nodes == 50 for u in ups)  # the 680 x 510 camera's clouds
    assert all(u.age is not None and 0 < u.age < 5 for u in ups)


def _tool(drawing) -> np.ndarray:
    return drawing.link_pose("panda_grasptarget")


def test_the_drawn_arm_follows_the_cells_arm(console) -> None:
    cell = console.station.cell
    start = cell.pose("left")
    target = start.position + [0.06, -0.04, -0.08]
    with console.station.lock:
        assert cell.follow("left", target, start.rotation)
    # the scene loop steps the cell; the arm drawn in the scene goes where the cell's arm goes
    _until("the cell's arm at the target", lambda: np.linalg.norm(cell.pose("left").position - target) < 2e-3)
    _until(
        "the drawn tool at the cell's tool",
        lambda: np.linalg.norm(_tool(console.scene.arms["left"])[:3, 3] - cell.pose("left").position) < 1e-3,
    )
    T = _tool(console.scene.arms["left"])
    assert np.abs(T[:3, :3] - cell.pose("left").rotation).max() < 5e-3
    with console.station.lock:
        assert cell.follow("left", start.position, start.rotation)
    _until("the arm back", lambda: np.linalg.norm(cell.pose("left").position - start.position) < 2e-3)


def test_an_arm_posed_at_any_configuration_is_drawn_where_the_kinematics_put_it(console) -> None:
    import yourdfpy

    from app.console.arms import ArmDrawing
    from app.sim.cell import coarse_panda_urdf

    kin = console.station.cell.kinematics("right")
    drawing = ArmDrawing(console.server.scene, "/test/arm", kin.base, visible=False)
    reference = yourdfpy.URDF.load(coarse_panda_urdf(), load_meshes=False, build_scene_graph=True)
    rng = np.random.default_rng(1)
    for _ in range(3):
        q = np.concatenate([rng.uniform(kin.lower, kin.upper), [rng.uniform(0.0, 0.04)]])
        drawing.update(q)
        p, R = kin.fk(q[:7])  # the cell's kinematics (pinocchio, world frame)
        T = _tool(drawing)
        np.testing.assert_allclose(T[:3, 3], p, atol=1e-5)
        np.testing.assert_allclose(T[:3, :3], R, atol=1e-5)
        reference.update_cfg(q)  # every link, fingers too, as the URDF's own kinematics has it
        for link in ("panda_link3", "panda_link7", "panda_leftfinger", "panda_rightfinger"):
            expected = kin.base @ reference.get_transform(link, reference.base_link)
            np.testing.assert_allclose(drawing.link_pose(link), expected, atol=1e-5)
        gap = drawing.link_pose("panda_leftfinger")[:3, 3] - drawing.link_pose("panda_rightfinger")[:3, 3]
        assert abs(np.linalg.norm(gap) - 2 * q[7]) < 1e-6  # each finger slides by q[7]


def test_the_teach_panel_makes_a_waypoint_wait_for_the_other_arm_and_undoes_it(console) -> None:
    panel, session = console.teach_panel, console.teach
    session.start_step("demo", "two-arms")
    try:
        panel.add_waypoint("right")
        panel.add_waypoint("left")
        panel.waypoint_pick.value = "0"
        with pytest.raises(ValueError, match="no waypoint before"):  # the left arm has none before it
            panel.edit("wait")
        panel.waypoint_pick.value = "1"
        panel.edit("wait")
        assert session.draft.syncs() == (ropecpd.Sync("left", 0, "right", 0),)  # as it will be saved
        assert "waits for 0" in panel.waypoint_list.content
        panel.edit("undo")
        assert session.draft.syncs() == () and "waits" not in panel.waypoint_list.content
        panel.edit("redo")
        assert "waits for 0" in panel.waypoint_list.content
    finally:
        panel.discard()


@pytest.fixture
def actions():
    """The console's actions over a viser server no browser is connected to."""
    import viser

    from app.console.actions import Actions
    from app.console.auth import Auth
    from app.console.notices import Notices

    server = viser.ViserServer(host="127.0.0.1", port=_free_port(), verbose=False)
    a = Actions(Auth(""), Notices(server))
    yield a
    a.close()
    server.stop()


def _clicks_at_once(actions, fn, clicks: int = 6) -> list[object]:
    """``clicks`` threads start an action running ``fn`` at the same moment; the futures of the
    actions that started."""
    barrier = threading.Barrier(clicks)
    futures: list[object] = [None] * clicks

    def click(k: int) -> None:
        barrier.wait()
        futures[k] = actions.start(f"click {k}", fn, drives_cell=False)

    threads = [threading.Thread(target=click, args=(k,)) for k in range(clicks)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    return [f for f in futures if f is not None]


def test_clicks_while_an_action_runs_start_nothing(actions) -> None:
    release, ran = threading.Event(), []
    first = actions.start("long", lambda: release.wait(10) and "done")
    assert first is not None and actions.running and actions.driving.is_set()
    assert _clicks_at_once(actions, lambda: ran.append(1)) == []  # each told "Busy"
    release.set()
    first.result(timeout=10)
    assert not actions.running and not actions.driving.is_set() and actions.finished == ["long"]
    again = actions.start("short", lambda: ran.append(1))
    assert again is not None
    again.result(timeout=10)
    assert ran == [1]


def test_only_one_of_simultaneous_clicks_starts_an_action(actions) -> None:
    # threads switched as often as possible: the console's old check-then-set (`if busy or
    # acting: ...; acting.set()`) let two of six simultaneous clicks in on 11 of 300 such rounds
    rounds, old = 300, sys.getswitchinterval()
    started = []
    sys.setswitchinterval(1e-6)
    try:
        for _ in range(rounds):
            clicked = threading.Event()  # the action lasts until every click has been answered
            now = _clicks_at_once(actions, lambda e=clicked: e.wait(10))
            clicked.set()
            started.append(len(now))
            for f in now:
                f.result(timeout=10)
    finally:
        sys.setswitchinterval(old)
    assert started == [1] * rounds


def test_a_console_beyond_loopback_obeys_only_browsers_that_entered_the_token(monkeypatch) -> None:
    from app.console.auth import Auth, console_token
    from server.settings import TOKEN_ENV

    monkeypatch.delenv(TOKEN_ENV, raising=False)
    assert console_token("127.0.0.1") == ""
    with pytest.raises(ValueError, match=TOKEN_ENV):
        console_token("0.0.0.0")
    monkeypatch.setenv(TOKEN_ENV, "s3cret")
    assert console_token("0.0.0.0") == "s3cret"

    told: list[str] = []
    browser = SimpleNamespace(client_id=7, add_notification=lambda title, *a, **kw: told.append(title))
    auth = Auth("s3cret")
    assert not auth.allowed(browser) and told == ["Locked"]
    assert not auth.allowed(None)
    assert not auth.unlock(browser, "s3cre") and not auth.allowed(browser)
    assert auth.unlock(browser, "s3cret") and auth.allowed(browser)
    assert Auth("").allowed(None)  # on loopback without a token every click counts


def test_a_recovery_is_replayed_by_the_arms_in_the_scene(console, failure) -> None:
    cell = console.station.cell
    review = console.review_panel
    q_before = cell.joints("left").positions.copy()
    summary = review.replay(failure, speed=1.0)
    assert "untangle" in summary
    frames = review.replaying
    assert set(frames.joints) == {"left"} and frames.missed["left"] == 0
    assert review.replay_frame == len(frames.times) - 1  # every frame drawn
    kin = cell.kinematics("left")
    reached = np.array([kin.fk(q[:7])[0] for q in frames.joints["left"]])
    assert np.abs(reached - frames.tools["left"]).max() < 2e-3  # the arm follows the trajectory
    step = console.library.recovery("demo", "untangle")
    P = step.trajectories["left"].positions
    assert np.linalg.norm(reached[-1] - P[-1]) < 2e-3  # and ends at the last waypoint
    assert min(np.linalg.norm(reached - P[0], axis=1)) < 5e-3  # through the first
    assert frames.joints["left"][0, 7] > 0 and frames.joints["left"][-1, 7] == 0  # closes at the end
    ghost = console.scene.ghosts["left"]
    assert np.linalg.norm(_tool(ghost)[:3, 3] - P[-1]) < 2e-3  # the ghost drawn at the last waypoint
    assert not ghost.visible  # and hidden again afterwards
    # the cell did not move: the replay's poses are tens of centimetres away, while the live arm,
    # held under position control as the scene loop steps, settles by about 1e-3 rad
    assert np.abs(cell.joints("left").positions - q_before).max() < 1e-2
    assert np.abs(frames.joints["left"][:, :7] - q_before[:7]).max() > 0.1  # which the replay would show


def test_review_renames_and_deletes_a_recovery_through_the_library(console, failure) -> None:
    review = console.review_panel
    review.failure_pick.value = failure
    review.relabel.value = "loosen"
    review.edit_recovery("relabel")
    assert console.library.failure("demo", failure).recovery == "loosen"
    assert "loosen" in review.failure_text.content
    review.relabel.value = "s1"  # taken by the step
    with pytest.raises(LibraryError, match="already"):
        review.edit_recovery("relabel")
    review.relabel.value = ""
    with pytest.raises(ValueError, match="new name"):
        review.edit_recovery("relabel")
    # through the GUI's guard: a notification, never an exception
    console.actions.guard(lambda _: review.edit_recovery("relabel"))(SimpleNamespace(client=None))
    assert "new name" in console.notices.last_error
    review.edit_recovery("delete")  # asks first: nothing is deleted until the operator says yes
    assert console.actions.asked is not None
    assert console.library.failure("demo", failure).recovery == "loosen"
    console.actions.answer(False)
    assert console.library.failure("demo", failure).recovery == "loosen"
    review.edit_recovery("delete")
    console.actions.answer(True)
    assert console.actions.asked is None
    assert console.library.failure("demo", failure).recovery is None
    assert console.library.task("demo").recoveries == []
    with pytest.raises(ValueError, match="no recovery"):
        review.replay(failure)
    console.actions.guard(lambda _: review.review("replay"))(SimpleNamespace(client=None))
    _until("the replay action to end", lambda: "Replaying the recovery" in console.actions.finished)
    assert "no recovery" in console.notices.last_error
