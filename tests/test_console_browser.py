"""The operator console in a real browser: Playwright driving Debian's Chromium.

Opens the console, finds the scene and the panels, teaches a waypoint by dragging its gizmo with
the mouse (the gizmo's arrow found on screen from the browser's camera) and sees the arm's joints
change in the cell, repeats on a rope the step does not match and sees the recovery modal, teaches the
recovery, replays and renames it in Review. Then what an operator must be able to trust: typing a
task's name creates no task until Enter; a waypoint pushed under the table is refused and its
gizmo snaps back; Ctrl+Z and Ctrl+Shift+Z undo and redo a move; discarding a draft asks first;
while a step of a shipped task repeats, the action buttons are disabled and the status advances
part by part, and Escape stops it; Plan previews the motion (slider, ghost arms), which is the
README's screenshot (docs/console.png); ``/docs`` and ``/redoc`` render with no network.
"""

from __future__ import annotations

import io
import os
import shutil
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from app.console import HEADLESS_CHROMIUM_ARGS

ROOT = Path(__file__).resolve().parent.parent

CHROMIUM = os.environ.get("ROPECPD_CHROMIUM", "/usr/bin/chromium")
SCREENSHOT = Path(__file__).resolve().parent.parent / "docs" / "console.png"
# the screenshot goes to the README only when asked (ROPECPD_UPDATE_SCREENSHOT=1); otherwise to a
# temporary folder, so that a test run leaves the checkout as it found it
UPDATE_SCREENSHOT = os.environ.get("ROPECPD_UPDATE_SCREENSHOT") == "1"

pytestmark = pytest.mark.skipif(
    not os.path.exists(CHROMIUM),
    reason=f"no Chromium at {CHROMIUM} (set ROPECPD_CHROMIUM, or apt-get install chromium)",
)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _until(what: str, check: Callable[[], object], timeout: float = 30.0) -> object:
    """Poll ``check`` until it returns something truthy (a condition, not a timing assertion)."""
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        value = check()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"gave up waiting for: {what}")


@pytest.fixture(scope="module")
def console(tmp_path_factory: pytest.TempPathFactory) -> Iterator[object]:
    from app.console import Console

    lib = tmp_path_factory.mktemp("lib")
    shutil.copy(ROOT / "recordings" / "z_shape.mcap", lib)  # a shipped task to repeat
    c = Console.start(
        port=_free_port(), service_port=_free_port(), recordings=lib, seed=2, shape="bent", task="demo"
    )
    yield c
    c.close()


@pytest.fixture(scope="module")
def page(console: object) -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=HEADLESS_CHROMIUM_ARGS, headless=True)
        pg = browser.new_page(viewport={"width": 1100, "height": 680})
        # software WebGL on a loaded 2-core machine can hold the page's frames for over 30 s
        # (Playwright's default wait for an element to be stable before a click)
        pg.set_default_timeout(120_000)
        pg.goto(console.url)
        yield pg
        browser.close()


@pytest.fixture(autouse=True)
def _no_modal_left_open(console: object, page: object) -> Iterator[None]:
    """A test that fails with a modal open would leave its overlay over every button of the tests
    after it (they share the page): after each test, what the page shows is printed if a modal is
    still open, and the console's modals are closed."""
    yield
    from playwright.sync_api import Error as PlaywrightError

    modal = page.locator(".mantine-Modal-content")
    if modal.count():
        try:  # a modal on its way out (its closing animation) is gone before it can be read
            text = modal.first.inner_text(timeout=2_000)[:500]
        except PlaywrightError:
            text = "(it closed before it could be read)"
        print("a modal was left open:", text)
    rp = console.repeat_panel
    if rp.recovery_modal is not None and not rp.recovery_modal.closed:
        rp.recovery_modal.close()
        rp.recovery_modal = None
    console.actions.answer(False)
    _until("the modals to close", lambda: not page.locator(".mantine-Modal-overlay").count())


def _screen_point(console: object, box: dict, point: np.ndarray) -> np.ndarray:
    """Where a world point appears in the page: the browser's camera (pose and vertical field of
    view as its client reports them, OpenCV axes: x right, y down, z forward) over the canvas."""
    from viser import transforms as tf

    client = next(iter(console.server.get_clients().values()))
    cam = client.camera
    R = tf.SO3(np.asarray(cam.wxyz)).as_matrix()  # world from camera
    c = R.T @ (np.asarray(point, float) - np.asarray(cam.position))
    f = 0.5 * box["height"] / np.tan(0.5 * cam.fov)
    return np.array(
        [box["x"] + 0.5 * box["width"] + f * c[0] / c[2], box["y"] + 0.5 * box["height"] + f * c[1] / c[2]]
    )


def _drag_gizmo(console: object, page: object, i: int, pixels: float = 40.0) -> np.ndarray:
    """Drag waypoint i's gizmo with the mouse by its arrow along the tool axis (the local axis
    nearest the vertical): press near the arrow's tip, move along it on screen, release. Returns
    the arrow's world direction."""
    from app.console import GIZMO_SCALE

    w = console.teach.draft.waypoints[i]
    k = int(np.argmax(np.abs(w.rotation[2, :])))  # the local axis nearest the vertical
    axis = w.rotation[:, k]
    box = page.locator("canvas").first.bounding_box()
    a = _screen_point(console, box, w.position + 0.9 * GIZMO_SCALE * axis)  # clear of the rings
    b = _screen_point(console, box, w.position + GIZMO_SCALE * axis)
    d = (b - a) / np.linalg.norm(b - a)
    page.mouse.move(*a)
    page.mouse.down()
    for step in range(1, 21):
        page.mouse.move(*(a + d * pixels * step / 20))
    page.mouse.up()
    return axis


def _text_input(page: object, label: str) -> object:
    """The text box of a viser GUI row (its label's ``for`` does not name the input, so
    get_by_label finds nothing): the input in the innermost row that holds the label."""
    row = page.locator("div.mantine-Flex-root", has=page.get_by_text(label, exact=True)).last
    return row.locator("input").first


def _save_screenshot(png: bytes, folder: Path) -> Path:
    from PIL import Image

    img = Image.open(io.BytesIO(png)).convert("RGB")
    img = img.quantize(colors=192, method=Image.Quantize.MEDIANCUT)
    target = SCREENSHOT if UPDATE_SCREENSHOT else folder / "console.png"
    target.parent.mkdir(exist_ok=True)
    img.save(target, optimize=True)
    return target


def test_console_teach_repeat_recover(console: object, page: object, tmp_path: Path) -> None:
    # the scene and the panels are there
    page.wait_for_selector("canvas", timeout=60_000)
    for tab in ("Teach", "Repeat", "Review"):
        page.get_by_role("tab", name=tab).wait_for(timeout=30_000)
    _until("the browser to connect", lambda: console.server.get_clients())

    # Teach: start a step, add a waypoint, move it; the arm follows in the cell
    page.get_by_role("tab", name="Teach").click()
    page.get_by_role("button", name="Start step").click()
    _until("the draft to start", lambda: console.teach.draft is not None)
    page.get_by_role("button", name="Add left waypoint").click()
    _until("a waypoint", lambda: console.teach.draft and len(console.teach.draft.waypoints) == 1)
    page.get_by_text("left · (").first.wait_for(timeout=15_000)  # listed in the panel
    # the browser's camera is where the console put it (_screen_point reads it back)
    client = next(iter(console.server.get_clients().values()))
    _until("the browser's camera", lambda: np.allclose(client.camera.position, (1.3, -0.9, 1.05), atol=1e-3))
    console.teach.wait_arms()  # the arm is at its waypoint: what moves next is the drag's doing
    q0 = console.station.cell.joints("left").positions.copy()
    p0 = console.teach.draft.waypoints[0].position.copy()

    def dragged() -> bool:  # one mouse drag of the gizmo (again if the gizmo was not drawn yet)
        axis = _drag_gizmo(console, page, 0)
        moved = console.teach.draft.waypoints[0].position - p0
        return float(moved @ axis) > 0.03  # along the dragged arrow, metres

    _until("the gizmo drag to move the waypoint", dragged, timeout=20.0)
    _until(
        "the arm's joints to follow",
        lambda: np.abs(console.station.cell.joints("left").positions - q0).max() > 0.02,
    )
    _until(
        "the arm's tool at the dragged waypoint",
        lambda: (
            np.linalg.norm(
                console.station.cell.pose("left").position - console.teach.draft.waypoints[0].position
            )
            < 0.01
        ),
    )
    page.get_by_role("button", name="Save step").click()
    _until(
        "the step in the library",
        lambda: "demo" in console.library.tasks and console.library.tasks["demo"].steps,
    )

    # Repeat on the same rope: a decision with its similarity bars and the warped trajectory
    page.get_by_role("tab", name="Repeat").click()
    page.get_by_role("button", name="Plan (show warped trajectory)").click()
    page.locator(".ropecpd-similarities").first.wait_for(timeout=30_000)
    _until("the warped trajectory to be drawn", lambda: console.scene.warped.visible)
    _until("the planning to finish", lambda: "Planning" in console.actions.finished)
    plan = console.repeat_panel.last_plan
    assert plan is not None and not plan.plan.needs_recovery
    assert not console.library.failures("demo")  # Plan is a preview: nothing recorded

    # a rope the step does not match: Repeat stops and the recovery modal opens
    page.get_by_text("Rope", exact=True).click()
    page.get_by_role("button", name="Reset, random rope").click()
    _until("the reset to finish", lambda: "Resetting" in console.actions.finished)
    page.get_by_role("button", name="Repeat one step").click()
    page.get_by_text("Recovery needed").wait_for(timeout=60_000)
    # the modal's title can come several seconds before its buttons on a loaded machine (each
    # element is a message of its own, and software WebGL holds the page's frames)
    page.get_by_role("button", name="Teach recovery now").wait_for()
    assert console.library.failures("demo"), "the failure was not recorded"
    page.get_by_role("button", name="Teach recovery now").click()
    _until(
        "a recovery draft", lambda: console.teach.draft is not None and console.teach.draft.kind == "recovery"
    )
    fid = console.teach.draft.failure

    # teach it (one waypoint), then Review: replay it in the scene and rename it
    page.get_by_role("tab", name="Teach").click()
    page.get_by_role("button", name="Add left waypoint").click()
    _until("the recovery's waypoint", lambda: len(console.teach.draft.waypoints) == 1)
    # a recovery is kept only when it leaves the rope nearer a taught step: the rope laid again as
    # the step was taught stands in for the demonstration that would straighten it
    page.get_by_role("tab", name="Repeat").click()
    console.repeat_panel.shape.value, console.repeat_panel.seed.value = "bent", 2
    page.get_by_role("button", name="Reset rope and arms").click()
    _until("the second reset to finish", lambda: console.actions.finished.count("Resetting") == 2)
    page.get_by_role("tab", name="Teach").click()
    page.get_by_role("button", name="Save step").click()
    _until("the recovery in the library", lambda: console.library.failure("demo", fid).recovery is not None)
    page.get_by_role("tab", name="Review").click()
    page.get_by_role("button", name="replay").click()
    _until("the replay to end", lambda: "Replaying the recovery" in console.actions.finished)
    review = console.review_panel
    assert review.replaying is not None and review.replay_frame == len(review.replaying.times) - 1
    assert not console.scene.failure_rope.visible  # in the scene while replayed, not after
    _text_input(page, "Recovery name").fill("loosen")
    _until("the name typed", lambda: review.relabel.value == "loosen")
    page.get_by_role("button", name="relabel").click()
    _until("the recovery renamed", lambda: console.library.failure("demo", fid).recovery == "loosen")
    if os.environ.get("ROPECPD_SHOTS"):  # a folder to look at the panel in, when asked
        page.screenshot(path=str(Path(os.environ["ROPECPD_SHOTS"]) / "review.png"))


def test_typing_a_name_creates_no_task_until_it_is_confirmed(console: object, page: object) -> None:
    field = _text_input(page, "New task")
    field.click()
    field.press_sequentially("knot", delay=80)
    _until("the name typed", lambda: console.new_task.value == "knot")
    time.sleep(0.5)
    assert console.task == "demo" and not {"k", "kn", "kno", "knot"} & set(console.task_dropdown.options)
    field.press("Enter")
    _until("the task created", lambda: console.task == "knot")
    _until("the field emptied", lambda: console.new_task.value == "")
    assert not {"k", "kn", "kno"} & set(console.task_dropdown.options)
    console.choose_task("demo")


def _table_top(console: object) -> float:
    return console.station.cell.table.top


def test_a_waypoint_under_the_table_is_refused_and_undo_restores_a_move(
    console: object, page: object
) -> None:
    teach = console.teach
    home = console.actions.start("Sending the arms home", console.repeat_panel.send_home)
    assert home is not None
    home.result(timeout=120)  # parked: a waypoint added now is at the arm's rest pose
    page.get_by_role("tab", name="Teach").click()
    page.get_by_role("button", name="Start step").click()
    _until("the draft to start", lambda: teach.draft is not None and not teach.draft.waypoints)
    page.get_by_role("button", name="Add left waypoint").click()
    _until("a waypoint", lambda: teach.draft and len(teach.draft.waypoints) == 1)
    p0 = teach.draft.waypoints[0].position.copy()

    # pushed 2 cm into the table top, halfway towards the rope (within reach): refused, named,
    # and the gizmo back where the waypoint is
    target = p0 + 0.5 * (console.station.latest.nodes.mean(axis=0) - p0)
    target[2] = _table_top(console) - 0.02
    console.teach_panel.offset.value = tuple(target - p0)
    errors = console.notices.last_error
    page.get_by_role("button", name="Move by offset").click()
    _until("the refusal", lambda: console.notices.last_error != errors)
    said = console.notices.last_error
    assert "table top" in said and "mm past" in said, said
    page.get_by_text("Refused:").first.wait_for(timeout=30_000)
    np.testing.assert_allclose(teach.draft.waypoints[0].position, p0)
    np.testing.assert_allclose(console.scene.gizmos[0].position, p0, atol=1e-6)

    # a move that is allowed, then Ctrl+Z takes it back and Ctrl+Shift+Z does it again
    console.teach_panel.offset.value = (0.05, 0.0, 0.0)
    page.get_by_role("button", name="Move by offset").click()
    moved = p0 + [0.05, 0.0, 0.0]
    _until("the move", lambda: np.allclose(teach.draft.waypoints[0].position, moved, atol=1e-6))
    page.keyboard.press("Control+z")
    _until("the undo", lambda: np.allclose(teach.draft.waypoints[0].position, p0, atol=1e-6))
    page.keyboard.press("Control+Shift+z")
    _until("the redo", lambda: np.allclose(teach.draft.waypoints[0].position, moved, atol=1e-6))

    # discarding the draft asks first
    page.get_by_role("button", name="Discard draft").click()
    page.get_by_role("button", name="Cancel").click()
    assert teach.draft is not None
    page.get_by_role("button", name="Discard draft").click()
    page.get_by_role("button", name="Discard it").click()
    _until("the draft discarded", lambda: teach.draft is None)


def test_buttons_are_disabled_while_a_step_repeats_and_the_status_advances(
    console: object, page: object
) -> None:
    panel = console.repeat_panel
    console.choose_task("z_shape")
    page.get_by_role("tab", name="Repeat").click()
    reset = console.actions.start("Resetting", lambda: panel.reset(0, "trial"))  # the first step matches it
    assert reset is not None
    reset.result(timeout=120)
    seen: list[str] = []
    shown = panel.show_progress
    panel_progress = []

    def progress(p: object) -> None:
        panel_progress.append(p)
        shown(p)

    console.repeater.on_progress = progress
    runs = console.actions.finished.count("Repeating one step")
    try:
        page.get_by_role("button", name="Repeat one step").click()
        plan = page.get_by_role("button", name="Plan (show warped trajectory)")
        _until("Plan disabled in the browser", plan.is_disabled, timeout=60)
        assert not page.get_by_role("button", name="Stop").is_disabled()
        page.get_by_text("step 1 of 2").first.wait_for(timeout=120_000)  # the page says where the loop is

        def parts() -> bool:
            seen.append(panel.progress.content)
            done = [p.part for p in panel_progress if p.phase == "executing"]
            return len(done) >= 2 and done[-1] > done[0]

        _until("the parts to advance", parts, timeout=120)
        page.keyboard.press("Escape")  # stops the arms
        _until(
            "the step to stop",
            lambda: console.actions.finished.count("Repeating one step") == runs + 1,
            timeout=60,
        )
    finally:
        console.repeater.on_progress = shown
    assert "stopped" in panel.text.content
    _until("Plan enabled again", lambda: not plan.is_disabled(), timeout=60)
    assert any("part" in s for s in seen)


def test_repeat_whole_task_ends_with_what_the_camera_says_of_the_goal(
    console: object, page: object, tmp_path: Path
) -> None:
    """'Repeat whole task' on a trial rope runs the shipped task to its end, and the page says
    the verdict and how like the goal the camera sees the rope (the loop's goal check)."""
    panel = console.repeat_panel
    console.choose_task("z_shape")
    page.get_by_role("tab", name="Repeat").click()
    reset = console.actions.start("Resetting", lambda: panel.reset(1, "trial"))
    assert reset is not None
    reset.result(timeout=120)
    runs = console.actions.finished.count("Repeating the task")
    page.get_by_role("button", name="Repeat whole task").click()
    _until(
        "the whole task to run",
        lambda: console.actions.finished.count("Repeating the task") == runs + 1,
        timeout=400,
    )
    end = console.repeater.end
    assert end is not None and end.reached, end
    page.get_by_text("like the goal").first.wait_for(timeout=60_000)
    said = panel.text.content
    assert "Task done: success" in said and f"{end.similarity:.0%} like the goal" in said
    if os.environ.get("ROPECPD_SHOTS"):
        page.screenshot(path=str(Path(os.environ["ROPECPD_SHOTS"]) / "whole_task.png"))
    # leave a rope the first step matches for the tests after this one (a finished Z matches none)
    again = console.actions.start("Resetting", lambda: panel.reset(0, "trial"))
    assert again is not None
    again.result(timeout=120)


def test_plan_previews_the_motion_with_ghost_arms(console: object, page: object, tmp_path: Path) -> None:
    panel = console.repeat_panel
    page.get_by_role("button", name="Send arms home").click()
    _until("the arms home", lambda: "Sending the arms home" in console.actions.finished, timeout=120)
    page.get_by_role("button", name="Plan (show warped trajectory)").click()
    _until("the preview", lambda: panel.motion is not None and panel.preview.visible, timeout=120)
    page.get_by_text("Time (s)").first.wait_for(timeout=60_000)
    assert all(g.visible for g in console.scene.ghosts.values()) and console.scene.marks.visible
    time.sleep(2.0)  # let the software renderer draw a frame for the picture
    shot = _save_screenshot(page.screenshot(), tmp_path)
    assert 10_000 < shot.stat().st_size < 300_000  # a rendered page, not a blank one


def test_docs_and_redoc_render_with_no_network(console: object, page: object) -> None:
    context = page.context.browser.new_context()
    page2 = context.new_page()
    outside: list[str] = []

    def local_only(route: object) -> None:
        url = route.request.url
        if url.startswith(("http://127.0.0.1", "ws://127.0.0.1", "data:", "blob:")):
            route.continue_()
        else:  # nothing, not even ReDoc's footer logo (the service's page policy refuses it)
            outside.append(url)
            route.abort()

    page2.route("**/*", local_only)
    try:
        page2.goto(console.service_url + "/docs")
        page2.locator(".swagger-ui .opblock").first.wait_for(timeout=60_000)
        assert page2.locator(".swagger-ui .opblock").count() > 5
        page2.goto(console.service_url + "/redoc")
        page2.get_by_text("RopeCPD").first.wait_for(timeout=60_000)
        page2.locator("[data-section-id]").first.wait_for(timeout=60_000)
    finally:
        context.close()
    assert not outside, outside
