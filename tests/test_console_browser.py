"""The operator console in a real browser: Playwright driving Debian's Chromium.

Opens the console, finds the scene and the panels, teaches a waypoint by dragging its gizmo with
the mouse (the gizmo's arrow found on screen from the browser's camera) and sees the arm's joints
change in the cell, repeats on a rope the step does not match and sees the recovery modal, teaches the
recovery, replays and renames it in Review, and saves the README's screenshot (docs/console.png).
"""

from __future__ import annotations

import io
import os
import socket
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import numpy as np
import pytest

from app.console import HEADLESS_CHROMIUM_ARGS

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

    c = Console.start(
        port=_free_port(),
        service_port=_free_port(),
        recordings=tmp_path_factory.mktemp("lib"),
        seed=2,
        shape="bent",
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
    time.sleep(1.0)  # let the software renderer draw a frame for the picture
    shot = _save_screenshot(page.screenshot(), tmp_path)
    assert shot.stat().st_size > 10_000  # a rendered page, not a blank one

    # a rope the step does not match: Repeat stops and the recovery modal opens
    page.get_by_text("Rope", exact=True).click()
    page.get_by_role("button", name="Reset rope and arms").click()
    _until("the reset to finish", lambda: "Resetting" in console.actions.finished)
    page.get_by_role("button", name="Repeat one step").click()
    page.get_by_text("Recovery needed").wait_for(timeout=60_000)
    page.get_by_text("Teach recovery now").wait_for(timeout=5_000)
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
    _text_input(page, "Recovery name").fill("loosen")
    _until("the name typed", lambda: review.relabel.value == "loosen")
    page.get_by_role("button", name="relabel").click()
    _until("the recovery renamed", lambda: console.library.failure("demo", fid).recovery == "loosen")
    assert SCREENSHOT.stat().st_size < 300_000
