"""The console's camera path (app/sim/mirror.py): the mirror renderer gives the tiny renderer's
image and the same rope cloud as the cell's own camera, and the pinhole model matches the
renderer's pixels."""

from __future__ import annotations

import time
import typing

import numpy as np
import pybullet as pb
import pytest
from scipy.spatial import cKDTree

import app.cell
from app.cell import Waypoint
from app.sim.camera import CameraModel, RopeColour, render, rope_cloud
from app.sim.cell import SimCell
from app.sim.mirror import MirrorCamera, MirrorRenderer
from app.teaching import tool_down


@pytest.fixture(scope="module")
def cell() -> SimCell:
    c = SimCell(seed=3, shape="bent")
    yield c
    c.close()


def _protocols() -> list[type]:
    """app.cell's runtime-checkable Protocols (the cell's capabilities)."""
    out = []
    for value in vars(app.cell).values():
        if isinstance(value, type) and typing.Protocol in value.__bases__:
            try:
                isinstance(None, value)
            except TypeError:  # not runtime-checkable (IKSolution, Kinematics)
                continue
            out.append(value)
    return out


def _same_cloud(cell: SimCell, camera: MirrorCamera) -> int:
    """Assert the mirror camera's noise-free cloud is the cell camera's; returns its size."""
    rgb, depth = render(cell.config.camera, cell.client)
    direct, _ = rope_cloud(cell.config.camera, rgb, depth, None, target=None)
    mirrored = camera.cloud(None).points
    assert mirrored.shape == direct.shape
    gap, match = cKDTree(direct).query(mirrored)
    assert gap.max() < 1e-4  # metres: the same pixels, depth up to float rounding
    assert len(np.unique(match)) == len(direct)  # one to one
    return len(direct)


def test_mirror_render_is_the_tiny_renderers_image(cell: SimCell) -> None:
    cam = cell.config.camera
    renderer = MirrorRenderer(cell.client)
    try:
        rgb, depth = render(cam, cell.client)
        rgb2, depth2 = renderer.render(cam)
        differ = (rgb != rgb2).any(axis=-1)
        assert differ.mean() < 1e-3  # a few edge pixels at most (float rounding of the poses)
        assert np.abs(depth2 - depth)[~differ].max() < 1e-4  # metres
        assert renderer.window == (0, 0, cam.width, cam.height)
    finally:
        renderer.close()


def test_mirror_camera_cloud_is_the_cells_while_an_arm_hides_the_rope(cell: SimCell) -> None:
    cell.reset(3, "bent")
    camera = MirrorCamera(cell.client, cell.config.camera, lambda: cell.time, None)
    try:
        free = _same_cloud(cell, camera)
        u0, v0, w, h = camera.renderer.window
        assert w * h < 0.8 * cell.config.camera.width * cell.config.camera.height  # only the rope's part
        # the arm comes down over the middle of the rope: fewer points, the same in both
        node = cell.ground_truth()[25]
        R = tool_down("left")
        out = cell.execute(
            {"left": [Waypoint("left", node + [0, 0, 0.12], R), Waypoint("left", node + [0, 0, 0.03], R)]}
        )
        assert out.ok
        hidden = _same_cloud(cell, camera)
        assert hidden < free - 50
        # a new rope (pybullet's world rebuilt): the mirror follows
        cell.reset(5, "s")
        _same_cloud(cell, camera)
        assert camera.cloud(None).time == cell.time
    finally:
        camera.close()
        cell.reset(3, "bent")


def test_an_unchanged_scene_is_not_rendered_again(cell: SimCell) -> None:
    renderer = MirrorRenderer(cell.client)
    try:
        focus = RopeColour()
        a = renderer.render(cell.config.camera, focus=focus)
        n = renderer.rendered
        b = renderer.render(cell.config.camera, focus=focus)
        assert renderer.rendered == n and b[0] is a[0]
        cell.step(0.05)  # the arms hold still, but the rope settles: a new frame
        renderer.render(cell.config.camera, focus=focus)
        moved = renderer.rendered
        assert moved in (n, n + 1)
    finally:
        renderer.close()


def test_pinhole_model_matches_the_renderers_pixels() -> None:
    """A sphere's image centre lies where CameraModel projects the sphere's centre (the tiny
    renderer puts the optical axis on column W / 2 and row H / 2 - 1)."""
    cam = CameraModel(width=640, height=480)
    client = pb.connect(pb.DIRECT)
    try:
        world_to_cam = np.linalg.inv(cam.camera_to_world())
        vis = pb.createVisualShape(
            pb.GEOM_SPHERE, radius=0.03, rgbaColor=[1, 0, 0, 1], physicsClientId=client
        )
        body = pb.createMultiBody(0, -1, vis, [0.0, 0.0, 0.1], physicsClientId=client)
        for p in ([0.0, 0.0, 0.1], [0.0, -0.05, 0.3], [0.02, -0.03, 0.2]):  # near the axis
            pb.resetBasePositionAndOrientation(body, p, [0, 0, 0, 1], physicsClientId=client)
            rgb, depth = render(cam, client)
            v, u = np.nonzero((rgb[..., 1] < 100) & (depth < cam.far * 0.999))
            c = world_to_cam[:3, :3] @ np.asarray(p) + world_to_cam[:3, 3]
            assert abs(u.mean() - (cam.cx + cam.fx * c[0] / c[2])) < 0.15
            assert abs(v.mean() - (cam.cy + cam.fy * c[1] / c[2])) < 0.15
    finally:
        pb.disconnect(client)


def test_the_pipeline_returns_the_previous_calls_frame_rendered_in_a_child(cell: SimCell) -> None:
    cell.reset(3, "bent")
    camera = MirrorCamera(cell.client, cell.config.camera, lambda: cell.time, None, seed=None)
    try:
        end = time.monotonic() + 60.0  # the child starts (imports) meanwhile: frames come from here
        while camera.streamed < 3:
            assert time.monotonic() < end and not camera.broken, camera.broken
            before = cell.time
            cell.step(0.05)
            got = camera.stream(None)
            assert got.time in (before, cell.time)  # the previous call's poses, or now (no child yet)
        # the cell holds still: the frame in flight is this state, the same cloud as rendered here
        streamed = camera.streamed
        piped = camera.stream(None)
        assert camera.streamed == streamed + 1
        fresh = camera.cloud(None)  # renders now; the frame sent meanwhile is no longer the latest
        gap, match = cKDTree(fresh.points).query(piped.points)
        assert len(piped.points) == len(fresh.points) and gap.max() < 1e-9
        cell.step(0.05)
        after = camera.stream(None)
        assert camera.streamed == streamed + 1 and after.time == cell.time  # rendered afresh
        # the child dies: the camera renders in this process from then on
        camera._worker[0].kill()
        camera._worker[0].wait()
        cell.step(0.05)
        last = camera.stream(None)
        assert camera.broken and len(last.points) > 100
        assert camera.stream(None).time == cell.time
    finally:
        camera.close()


def test_the_mirror_cameras_depth_view_hides_the_nodes_the_cells_own_view_hides(cell: SimCell) -> None:
    from app.console import CameraCell
    from app.sim.mirror import VIEW_STEP
    from app.teaching import Station

    cell.reset(3, "bent")
    node = cell.ground_truth()[25]
    R = tool_down("left")
    assert cell.execute(
        {"left": [Waypoint("left", node + [0, 0, 0.12], R), Waypoint("left", node + [0, 0, 0.03], R)]}
    ).ok
    truth = cell.ground_truth()
    margin = cell.config.rope_radius + 0.005
    _, full = cell.cloud_and_view(None)
    expected = full.visibility(truth, margin) < 0.5
    assert 2 <= expected.sum() <= 20  # the hand hides the middle of the rope, not all of it
    wrapped = CameraCell(cell, np.random.default_rng(0))
    try:
        cloud, view = wrapped.cloud_and_view(None)
        H, W = cell.config.camera.height, cell.config.camera.width
        assert view.depth.shape == (-(-H // VIEW_STEP), -(-W // VIEW_STEP)) and len(cloud.points) > 100
        hidden = view.visibility(truth, margin) < 0.5
        assert (hidden != expected).sum() <= 1  # a node at the hand's edge may fall either way
        # the pipeline's frames carry their view too, and the station asks for them
        with wrapped.streaming():
            end = time.monotonic() + 60.0
            while wrapped.camera.streamed < 2:
                assert time.monotonic() < end and not wrapped.camera.broken, wrapped.camera.broken
                cell.step(0.02)
                _, streamed = wrapped.cloud_and_view(None)
        assert (streamed.visibility(cell.ground_truth(), margin) < 0.5).sum() >= 2
        # it offers what its cell offers, each of app.cell's Protocols, the depth image its own
        offered = [p for p in _protocols() if isinstance(cell, p)]
        assert {p.__name__ for p in offered} >= {"Cell", "DepthCell", "GraspCell", "LimitedCell"}
        own = {app.cell.StreamingCell}  # its camera's pipeline, which the cell has not
        assert not any(isinstance(cell, p) for p in own)
        assert [p for p in _protocols() if isinstance(wrapped, p)] == [
            p for p in _protocols() if p in offered or p in own
        ]
        station = Station(wrapped)
        calls: list[int] = []
        original = wrapped.cloud_and_view
        wrapped.cloud_and_view = lambda target=200: calls.append(1) or original(target)  # type: ignore[method-assign]
        station.observe()
        station.observe()
        assert calls == [1, 1]
        # frames that follow a motion come through the pipeline; outside, the cell as it is now
        streamed = wrapped.camera.streamed
        with station.following():
            for _ in range(3):
                cell.step(0.02)
                station.observe()
        assert wrapped.camera.streamed > streamed
        cell.step(0.02)
        assert station.observe().time == cell.time
    finally:
        wrapped.camera.close()
        cell.reset(3, "bent")
