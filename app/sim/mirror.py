"""A faster render of the simulated camera's image: a mirror pybullet client, and a pipeline.

:class:`MirrorRenderer` gives the image ``app.sim.camera.render`` gives (pybullet's tiny renderer)
from a mirror client holding copies of the visual shapes: the table drawn once, each frame only
the window around the rope. :class:`MirrorCamera` turns it into the rope cloud
``app.sim.camera.rope_cloud`` gives, rendered now or in a child process while the caller works.
"""

from __future__ import annotations

import os
import pickle
import select
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import astuple, dataclass
from typing import Any

import numpy as np
import numpy.typing as npt
import pybullet as pb
from scipy.spatial.transform import Rotation

from app.cell import Cloud
from app.sim.camera import CameraModel, RopeColour, render, rope_cloud
from ropecpd import perception
from ropecpd.tracker import DepthImage

FloatArray = npt.NDArray[np.float64]
ROPE = RopeColour()
"""The cell's rope colour box."""


def _shape_arguments(geom: int, dims: tuple[float, ...], mesh: bytes) -> dict[str, object]:
    """createVisualShape keywords re-creating a shape from its getVisualShapeData record."""
    if geom == pb.GEOM_BOX:
        return {"halfExtents": [0.5 * d for d in dims]}  # the record holds full extents
    if geom == pb.GEOM_SPHERE:
        return {"radius": dims[0]}
    if geom in (pb.GEOM_CAPSULE, pb.GEOM_CYLINDER):
        return {"length": dims[0], "radius": dims[1]}
    if geom == pb.GEOM_MESH:
        return {"fileName": mesh.decode(), "meshScale": list(dims)}
    raise _Unmirrorable(f"visual geometry type {geom}")


def _bounding_radius(geom: int, dims: tuple[float, ...]) -> float | None:
    """Radius of a sphere about the visual frame's origin holding the shape (None: unknown)."""
    if geom == pb.GEOM_BOX:
        return 0.5 * float(np.linalg.norm(dims[:3]))
    if geom == pb.GEOM_SPHERE:
        return float(dims[0])
    if geom == pb.GEOM_CAPSULE:
        return 0.5 * float(dims[0]) + float(dims[1])
    if geom == pb.GEOM_CYLINDER:
        return float(np.hypot(0.5 * dims[0], dims[1]))
    return None


def _part_keys(signature: tuple[object, ...]) -> list[tuple[int, int, bool, list[tuple]]]:
    """(body, link, static, visible visuals) of every link with something to draw, in order:
    static when the body has no joints and no mass (the table)."""
    keys = []
    for b, joints, mass, visuals in signature:  # type: ignore[misc]
        links: dict[int, list[tuple]] = {}
        for v in visuals:
            if v[7][3] != 0.0:  # alpha 0: invisible
                links.setdefault(v[1], []).append(v)
        for link, vs in links.items():
            keys.append((b, link, joints == 0 and mass == 0.0, vs))
    return keys


@dataclass(frozen=True)
class Snapshot:
    """What a client's camera would see at one moment: its scene (bodies and visual shapes, as
    ``MirrorRenderer`` reads them) and the world pose (position, xyzw quaternion) of each link
    frame that carries visuals. Plain data: it pickles, so another process can render it."""

    signature: tuple[object, ...]
    poses: tuple[tuple[tuple[float, ...], tuple[float, ...]], ...]


class _Unmirrorable(Exception):
    """The scene holds something the mirror cannot copy: render the source client directly."""


@dataclass
class _Part:
    """One link's visuals, copied into a mirror client as a body without mass or collision."""

    client: int  # the mirror client holding the copy
    body: int  # the copy's id there
    visuals: list[tuple[FloatArray, float | None, tuple[float, ...]]]  # (offset, radius, rgba)


class MirrorRenderer:
    """The image ``pb.getCameraImage(..., renderer=ER_TINY_RENDERER)`` gives for a client, in
    less time: the same up to float rounding of the copied poses (a handful of silhouette pixels
    per frame; depth within 0.1 mm elsewhere; ``tests/test_camera_mirror.py``).

    The tiny renderer is a software rasteriser whose time goes into pixels: each triangle's
    screen bounding box is scanned and shaded, so the table top, two triangles over the whole
    image, costs more than everything else together. Here:

    - the static bodies (mass 0, no joints: the table, the floor) are rendered once into a cached
      layer, again only when one of them moves or the camera changes;
    - the other bodies are copied as visual shapes into a mirror client (the pybullet client of
      the cell is never touched: no physics state changes), their poses copied each frame, and
      rendered there; the two layers are merged per pixel by depth, as the z-buffer would;
    - ``focus``: only the window of the image covering the visuals whose colour lies in the box
      (with a margin of colour and of pixels) is rendered; outside it the image holds the static
      layer only. A cloud segmented by that colour is the same as from the whole image; the
      arms outside the window are not drawn;
    - a frame whose poses are all bit for bit those of the last one is not rendered again.

    A scene the mirror cannot copy (geometry other than boxes, spheres, capsules, cylinders and
    meshes) is rendered directly in the source client. Visual textures are not copied (the
    cell's bodies have none); colours are.
    """

    def __init__(self, client: int | None):
        self.source = client  # None: render snapshots taken elsewhere (another process)
        self._lock = threading.Lock()
        self._read_signature: object = None  # source side: the scene last read
        self._read_keys: list[tuple[int, int, tuple[list[float], list[float]] | None]] = []
        self._mirrors: tuple[int, int] | None = None  # (dynamic, static) clients
        self._signature: object = None
        self._parts: list[_Part] = []
        self._focus_cache: dict[RopeColour, tuple[list[int], FloatArray, FloatArray] | None] = {}
        self._direct = False
        self._static_key: object = None
        self._static: tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32], FloatArray] | None = None
        self._last_key: object = None
        self._last: tuple[npt.NDArray[np.uint8], FloatArray] | None = None
        self.window: tuple[int, int, int, int] | None = None
        """The last frame's rendered window (u0, v0, width, height), pixels; None: no visual of the
        focus colour in view (only the static layer)."""
        self.rendered = 0
        """Frames rendered (a frame equal to the last one is not counted)."""

    @property
    def static_layer(self) -> tuple[npt.NDArray[np.uint8], FloatArray] | None:
        """The static bodies' image as last rendered: (H, W, 3) RGB and (H, W) metric depth;
        None before the first frame or when the scene is rendered directly."""
        return None if self._static is None or self._direct else (self._static[0], self._static[2])

    def close(self) -> None:
        with self._lock:
            self._drop_mirrors()

    def __del__(self) -> None:
        try:
            self._drop_mirrors()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass

    def _drop_mirrors(self) -> None:
        if self._mirrors is not None:
            for c in self._mirrors:
                pb.disconnect(c)
            self._mirrors = None
        self._parts, self._signature, self._static_key, self._last_key = [], None, None, None
        self._focus_cache = {}

    # ---- building the mirror

    def _scene_signature(self) -> tuple[object, ...]:
        src, out = self.source, []
        assert src is not None
        for i in range(pb.getNumBodies(physicsClientId=src)):
            b = pb.getBodyUniqueId(i, physicsClientId=src)
            out.append(
                (
                    b,
                    pb.getNumJoints(b, physicsClientId=src),
                    pb.getDynamicsInfo(b, -1, physicsClientId=src)[0],
                    tuple(pb.getVisualShapeData(b, physicsClientId=src)),
                )
            )
        return tuple(out)

    def _build(self, signature: tuple[object, ...]) -> None:
        self._drop_mirrors()
        self._direct = False
        dynamic, static = pb.connect(pb.DIRECT), pb.connect(pb.DIRECT)
        self._mirrors = (dynamic, static)
        try:
            for _, _, is_static, visuals in _part_keys(signature):
                self._add_part(static if is_static else dynamic, visuals)
        except _Unmirrorable:
            self._drop_mirrors()
            self._direct = True
        self._signature = signature

    def _add_part(self, client: int, visuals: list[tuple]) -> None:
        shapes, kept = [], []
        for v in visuals:
            geom, dims, mesh, pos, orn, rgba = v[2], v[3], v[4], v[5], v[6], v[7]
            shapes.append((geom, _shape_arguments(geom, dims, mesh), pos, orn, rgba))
            kept.append((np.asarray(pos, float), _bounding_radius(geom, dims), tuple(rgba)))
        ids = [
            pb.createVisualShape(
                geom,
                rgbaColor=rgba,
                visualFramePosition=pos,
                visualFrameOrientation=orn,
                physicsClientId=client,
                **kw,
            )
            for geom, kw, pos, orn, rgba in shapes
        ]
        if len(ids) > 1:  # several visuals on one link: one shape array
            ids = [
                pb.createVisualShapeArray(
                    shapeTypes=[s[0] for s in shapes],
                    halfExtents=[s[1].get("halfExtents", [0, 0, 0]) for s in shapes],
                    radii=[s[1].get("radius", 0.0) for s in shapes],
                    lengths=[s[1].get("length", 0.0) for s in shapes],
                    fileNames=[s[1].get("fileName", "") for s in shapes],
                    meshScales=[s[1].get("meshScale", [1, 1, 1]) for s in shapes],
                    rgbaColors=[s[4] for s in shapes],
                    visualFramePositions=[s[2] for s in shapes],
                    visualFrameOrientations=[s[3] for s in shapes],
                    physicsClientId=client,
                )
            ]
        body = pb.createMultiBody(0.0, -1, ids[0], physicsClientId=client)
        self._parts.append(_Part(client, body, kept))

    # ---- rendering

    def snapshot(self) -> Snapshot:
        """Read the source client's scene and link poses now (about 1 ms; nothing rendered)."""
        if self.source is None:
            raise RuntimeError("this renderer has no client to read: it renders snapshots only")
        src = self.source
        with self._lock:
            signature = self._scene_signature()
            if signature != self._read_signature:
                keys = []
                for b, link, _, _ in _part_keys(signature):
                    inertial = None
                    if link < 0:  # getBasePositionAndOrientation gives the inertial frame
                        info = pb.getDynamicsInfo(b, -1, physicsClientId=src)
                        inertial = pb.invertTransform(info[3], info[4])
                    keys.append((b, link, inertial))
                self._read_signature, self._read_keys = signature, keys
            poses = []
            for b, link, inertial in self._read_keys:
                if inertial is not None:  # the base: visuals hang on the link frame
                    p, q = pb.getBasePositionAndOrientation(b, physicsClientId=src)
                    p, q = pb.multiplyTransforms(p, q, *inertial)
                else:
                    s = pb.getLinkState(b, link, computeForwardKinematics=1, physicsClientId=src)
                    p, q = s[4], s[5]
                poses.append((tuple(p), tuple(q)))
            return Snapshot(signature, tuple(poses))

    def _focus_visuals(self, focus: RopeColour) -> tuple[list[int], FloatArray, FloatArray] | None:
        """The moving visuals that may show in the focus colour: their parts' indices, offsets
        (K, 3) in the part's frame and bounding radii (K,). None: one has no known bound."""
        if focus in self._focus_cache:
            return self._focus_cache[focus]
        index, offsets, radii = [], [], []
        for i, part in enumerate(self._parts):
            if part.client != self._mirrors[0]:  # type: ignore[index]
                continue
            for offset, radius, rgba in part.visuals:
                if focus.may_show(rgba):
                    if radius is None:
                        self._focus_cache[focus] = None
                        return None
                    index.append(i)
                    offsets.append(offset)
                    radii.append(radius)
        found = (index, np.asarray(offsets, float).reshape(-1, 3), np.asarray(radii, float))
        self._focus_cache[focus] = found
        return found

    def _window(
        self,
        camera: CameraModel,
        poses: list[tuple[tuple[float, ...], tuple[float, ...]]],
        focus: RopeColour | None,
    ) -> tuple[int, int, int, int] | None:
        """The pixel window (u0, v0, w, h) covering every visual that may show in the focus
        colour (the whole image without focus, or when one is unbounded); None: no such visual."""
        W, H = camera.width, camera.height
        found = None if focus is None else self._focus_visuals(focus)
        if found is None:
            return (0, 0, W, H)
        index, offsets, radii = found
        if not index:
            return None
        p = np.array([poses[i][0] for i in index])
        R = Rotation.from_quat([poses[i][1] for i in index])
        world_to_cam = np.linalg.inv(camera.camera_to_world())
        c = (p + R.apply(offsets)) @ world_to_cam[:3, :3].T + world_to_cam[:3, 3]
        z = c[:, 2] - radii
        if np.any(z <= camera.near):
            return (0, 0, W, H)
        u = camera.cx + camera.fx * c[:, 0] / c[:, 2]
        v = camera.cy + camera.fy * c[:, 1] / c[:, 2]
        # a point (x + a, z + b) of the sphere, a^2 + b^2 <= r^2, projects within
        # f r sqrt(x^2 + z^2) / (z (z - r)) of the centre's image; then a margin
        ru = camera.fx * radii * np.hypot(c[:, 0], c[:, 2]) / (c[:, 2] * z) + _WINDOW_MARGIN
        rv = camera.fy * radii * np.hypot(c[:, 1], c[:, 2]) / (c[:, 2] * z) + _WINDOW_MARGIN
        u0, v0 = max(0, int(np.floor((u - ru).min()))), max(0, int(np.floor((v - rv).min())))
        u1, v1 = min(W, int(np.ceil((u + ru).max())) + 1), min(H, int(np.ceil((v + rv).max())) + 1)
        if u1 <= u0 or v1 <= v0:
            return None
        return (u0, v0, u1 - u0, v1 - v0)

    def render(
        self, camera: CameraModel, focus: RopeColour | None = None
    ) -> tuple[npt.NDArray[np.uint8], FloatArray]:
        """(H, W, 3) uint8 RGB and (H, W) metric depth, metres, noise-free, of the source client
        now: as :func:`render`. focus: render only where visuals of this colour may show (see
        the class docstring)."""
        snap = self.snapshot()
        with self._lock:
            if snap.signature != self._signature:
                self._build(snap.signature)
            if self._direct:
                return render(camera, self.source)  # type: ignore[arg-type]
        return self.render_snapshot(snap, camera, focus)

    def render_snapshot(
        self, snap: Snapshot, camera: CameraModel, focus: RopeColour | None = None
    ) -> tuple[npt.NDArray[np.uint8], FloatArray]:
        """The image of a snapshot (taken by this renderer or another one, in any process).
        Raises ``ValueError`` for a scene the mirror cannot copy (only :meth:`render` can then
        fall back to the source client)."""
        with self._lock:
            if snap.signature != self._signature:
                self._build(snap.signature)
            if self._direct:
                raise ValueError("the mirror cannot copy this scene: render the client directly")
            poses = list(snap.poses)
            key = (camera, focus, snap.poses)
            if key == self._last_key and self._last is not None:
                return self._last
            dynamic, static = self._mirrors  # type: ignore[misc]
            for part, (p, q) in zip(self._parts, poses, strict=True):
                pb.resetBasePositionAndOrientation(part.body, p, q, physicsClientId=part.client)
            static_key = (
                camera,
                [pq for part, pq in zip(self._parts, poses, strict=True) if part.client == static],
            )
            if static_key != self._static_key or self._static is None:
                rgb, buf = _tiny(camera, static, camera.projection_matrix(), camera.width, camera.height)
                metric = perception.depth_buffer_to_metric(buf, camera.near, camera.far)
                self._static, self._static_key = (np.ascontiguousarray(rgb), buf, metric), static_key
            rgb, buf, depth = self._static[0].copy(), self._static[1], self._static[2].copy()
            window = self._window(camera, poses, focus)
            if window is not None:
                u0, v0, w, h = window
                wrgb, wbuf = _tiny(camera, dynamic, _window_projection(camera, u0, v0, w, h), w, h)
                near = wbuf <= buf[v0 : v0 + h, u0 : u0 + w]  # the later-drawn moving bodies win ties
                rgb[v0 : v0 + h, u0 : u0 + w][near] = wrgb[near]
                wdepth = perception.depth_buffer_to_metric(wbuf, camera.near, camera.far)
                depth[v0 : v0 + h, u0 : u0 + w][near] = wdepth[near]
            rgb.flags.writeable = False  # handed out again while nothing moves
            depth.flags.writeable = False
            self.window = window
            self.rendered += 1
            self._last, self._last_key = (rgb, depth), key
            return rgb, depth


_WINDOW_MARGIN = 3.0
"""Pixels added around each focus visual's projected bounding circle."""


def _tiny(
    camera: CameraModel, client: int, projection: list[float], width: int, height: int
) -> tuple[npt.NDArray[np.uint8], npt.NDArray[np.float32]]:
    """One tiny-renderer frame: (h, w, 3) RGB and the (h, w) non-linear depth buffer."""
    _, _, rgba, buf, _ = pb.getCameraImage(
        width,
        height,
        camera.view_matrix(),
        projection,
        renderer=pb.ER_TINY_RENDERER,
        flags=pb.ER_NO_SEGMENTATION_MASK,
        shadow=0,
        physicsClientId=client,
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(height, width, 4)[..., :3]
    return rgb, np.asarray(buf, dtype=np.float32).reshape(height, width)


def _window_projection(camera: CameraModel, u0: int, v0: int, w: int, h: int) -> list[float]:
    """The projection matrix of the camera's frustum cut to the pixel window (u0, v0, w, h):
    the window's pixels see exactly the rays they see in the whole image."""
    n, W, H = camera.near, camera.width, camera.height
    top = n * np.tan(np.deg2rad(camera.fov_y) / 2.0)
    right = top * W / H
    left2 = -right + 2.0 * right * u0 / W
    right2 = -right + 2.0 * right * (u0 + w) / W
    top2 = top - 2.0 * top * v0 / H
    bottom2 = top - 2.0 * top * (v0 + h) / H
    return list(pb.computeProjectionMatrix(left2, right2, bottom2, top2, n, camera.far))


class _Segmenter:
    """A rendered frame -> the rope cloud, looking only where the renderer drew moving bodies
    (its window) unless the static layer itself holds the rope's colour."""

    def __init__(self, camera: CameraModel, colour: RopeColour, rng: np.random.Generator | None):
        self.camera, self.colour, self.rng = camera, colour, rng
        self._static_mask: tuple[object, npt.NDArray[np.bool_]] | None = None

    def cloud(
        self, r: MirrorRenderer, rgb: npt.NDArray[np.uint8], depth: FloatArray, target: int | None
    ) -> tuple[FloatArray, npt.NDArray[np.uint8] | None]:
        cam = self.camera
        layer = r.static_layer
        if layer is None:  # rendered directly: segment the whole image
            return rope_cloud(cam, rgb, depth, self.rng, colour=self.colour, target=target)
        if self._static_mask is None or self._static_mask[0] is not layer[0]:
            self._static_mask = (layer[0], perception.hsv_mask(layer[0], *astuple(self.colour)))
        mask = self._static_mask[1]
        win = r.window
        if win is not None:
            u0, v0, w, h = win
            outside = mask.copy()
            outside[v0 : v0 + h, u0 : u0 + w] = False
        else:
            outside = mask
        if outside.any():  # a static body of the rope's colour: segment the whole image
            return rope_cloud(cam, rgb, depth, self.rng, colour=self.colour, target=target)
        if win is None:
            return np.zeros((0, 3)), np.zeros((0, 3), np.uint8)
        u0, v0, w, h = win
        return rope_cloud(
            cam,
            rgb[v0 : v0 + h, u0 : u0 + w],
            depth[v0 : v0 + h, u0 : u0 + w],
            self.rng,
            colour=self.colour,
            target=target,
            window=(u0, v0),
        )


def _worker_main(read_fd: int, write_fd: int) -> None:
    """The child process of a pipelined :class:`MirrorCamera` (``python -c``, so that nothing of
    the parent's main module runs again): pickles in, pickles out over two pipes.

    In: (camera, colour, seed) once, then (snapshot, target, image_step) per frame, None to stop.
    Out: ("ready",) once, then ("ok", points, colours, view depth, image) or ("error", why) per
    frame; image: every image_step-th pixel of every image_step-th row of the colour image (None
    for image_step 0)."""
    try:
        _serve(os.fdopen(read_fd, "rb"), os.fdopen(write_fd, "wb"))
    except (BrokenPipeError, EOFError):  # the parent stopped listening: nothing more to do
        pass


def _serve(inp: Any, out: Any) -> None:
    with inp, out:
        camera, colour, seed = pickle.load(inp)
        renderer = MirrorRenderer(None)
        segment = _Segmenter(camera, colour, None if seed is None else np.random.default_rng(seed))
        pickle.dump(("ready",), out)
        out.flush()
        while True:
            try:
                msg = pickle.load(inp)
            except EOFError:  # the parent is gone
                return
            if msg is None:
                return
            snap, target, image_step = msg
            try:
                rgb, depth = renderer.render_snapshot(snap, camera, colour)
                points, colours = segment.cloud(renderer, rgb, depth, target)
                image = None if not image_step else np.ascontiguousarray(rgb[::image_step, ::image_step])
                reply: tuple[object, ...] = ("ok", points, colours, _view_depth(depth), image)
            except Exception as exc:  # noqa: BLE001 - reported to the parent, which renders itself
                reply = ("error", f"{type(exc).__name__}: {exc}")
            pickle.dump(reply, out, protocol=pickle.HIGHEST_PROTOCOL)
            out.flush()


VIEW_STEP = 2
"""The depth images :class:`MirrorCamera` gives with its clouds hold every VIEW_STEP-th pixel of
every VIEW_STEP-th row (a quarter of the bytes to pass from the render process; a tracker asks
the depth only where its nodes project)."""


def _view_depth(depth: FloatArray) -> npt.NDArray[np.float32]:
    """The subsampled depth of a frame's view (:data:`VIEW_STEP`), float32 metres."""
    return np.ascontiguousarray(depth[::VIEW_STEP, ::VIEW_STEP], dtype=np.float32)


RENDER_TIMEOUT = 10.0
"""Seconds the pipeline waits for a frame from its render process before giving it up."""


@dataclass
class _Pending:
    time: float  # the cell clock of the snapshot
    captured: float  # time.monotonic() when it was read
    generation: int


class MirrorCamera:
    """A simulated cell's camera rendered through a :class:`MirrorRenderer` focused on the rope:
    the clouds :func:`render` and :func:`rope_cloud` give, from a fraction of the work.

    client: the cell's pybullet client. camera: its model. clock: the cell's time, seconds.
    rng: depth noise (None: noise-free). colour: the rope's colour box.

    Only the window of the image that can hold rope pixels is rendered and segmented; outside it
    the image is the static layer (table), which holds no rope pixels unless a static body has
    the rope's colour (then the whole image is segmented, as before).

    :meth:`cloud` renders the cell as it is now. :meth:`stream` is a pipeline for a loop that
    draws what the camera sees: the cell's poses are read at once (about 1 ms) and rendered and
    segmented in a child process while the caller tracks, draws and steps the cell; each call
    returns the cloud of the previous call's poses (``captured`` says when they were read). A
    :meth:`cloud` in between, or a frame older than ``max_age`` seconds, makes the next
    :meth:`stream` render afresh rather than return what no longer is. ``seed``: the child's
    depth noise (None: noise-free).
    """

    def __init__(
        self,
        client: int,
        camera: CameraModel,
        clock: Callable[[], float],
        rng: np.random.Generator | None,
        colour: RopeColour = ROPE,
        *,
        seed: int | None = 1,
        max_age: float = 0.5,
    ):
        self.camera = camera
        self.clock = clock
        self.rng = rng
        self.colour = colour
        self.renderer = MirrorRenderer(client)
        self.seed = seed
        self.max_age = max_age
        self.captured: float | None = None
        """time.monotonic() when the poses of the last returned cloud were read."""
        self.streamed = 0
        """Clouds :meth:`stream` returned from the child process."""
        self.image_step = 0
        """0: the pipeline's frames come without their colour image; k: with every k-th pixel of
        every k-th row of it (what it costs to pass is then paid only while someone looks)."""
        self.image: npt.NDArray[np.uint8] | None = None
        """The (H, W, 3) colour image of the last cloud returned (read-only): whole when rendered
        in this process, as ``image_step`` says when it came through the pipeline, None when it
        came without one."""
        self._segment = _Segmenter(camera, colour, rng)
        self._lock = threading.RLock()
        self._generation = 0
        self._worker: tuple[subprocess.Popen, Any, Any] | None = None  # process, its in, its out
        self._ready = False
        self._broken = ""
        self._pending: _Pending | None = None

    def close(self) -> None:
        with self._lock:
            self._stop_worker()
            self.renderer.close()

    def _stop_worker(self) -> None:
        if self._worker is None:
            return
        proc, out, inp = self._worker
        self._worker, self._pending, self._ready = None, None, False
        try:
            pickle.dump(None, out)
            out.flush()
        except (OSError, ValueError):
            pass
        for f in (out, inp):
            try:
                f.close()
            except OSError:
                pass
        try:
            proc.wait(timeout=2.0)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=2.0)

    def cloud(self, target: int | None = 200) -> Cloud:
        """World points of the rope as the cell is now, downsampled to about ``target`` (None:
        every rope pixel); the time is the cell clock's when its poses were read."""
        return self._render_now(target)[0]

    def cloud_and_view(self, target: int | None = 200) -> tuple[Cloud, DepthImage]:
        """:meth:`cloud` and the depth image of the same frame (:data:`VIEW_STEP`), which tells a
        tracker what the arms hide from the camera."""
        cloud, depth = self._render_now(target)
        return cloud, self.camera.depth_view(depth, VIEW_STEP)

    def _render_now(self, target: int | None) -> tuple[Cloud, npt.NDArray[np.float32]]:
        with self._lock:
            self._generation += 1  # a frame in flight is no longer the latest
            t, captured = self.clock(), time.monotonic()
            rgb, depth = self.renderer.render(self.camera, focus=self.colour)
            points, colours = self._segment.cloud(self.renderer, rgb, depth, target)
            self.captured = captured
            self.image = rgb
            return Cloud(points, colours, t), _view_depth(depth)

    def stream(self, target: int | None = 200) -> Cloud:
        """The newest frame of the pipeline (see the class docstring); renders in this process
        until the child is ready, or for good if it fails (``broken`` says why)."""
        return self._stream(target)[0]

    def stream_and_view(self, target: int | None = 200) -> tuple[Cloud, DepthImage]:
        """:meth:`stream` and the depth image of that frame (see :meth:`cloud_and_view`)."""
        cloud, depth = self._stream(target)
        return cloud, self.camera.depth_view(depth, VIEW_STEP)

    def _stream(self, target: int | None) -> tuple[Cloud, npt.NDArray[np.float32]]:
        with self._lock:
            if self._worker is None and not self._broken:
                self._start_worker()
            if self._worker is not None and not self._ready:
                self._ready = self._poll_ready()
            if self._worker is None or not self._ready:
                return self._render_now(target)
            out = None if self._pending is None else self._receive(self._pending, target)
            if out is None:  # nothing in flight, or it no longer is the latest: render now
                out = self._render_now(target)
            if self._worker is None:  # it failed meanwhile
                return out
            pending = _Pending(self.clock(), time.monotonic(), self._generation)
            try:
                out_pipe = self._worker[1]
                request = (self.renderer.snapshot(), target, self.image_step)
                pickle.dump(request, out_pipe, protocol=pickle.HIGHEST_PROTOCOL)
                out_pipe.flush()  # type: ignore[attr-defined]
                self._pending = pending
            except (OSError, ValueError) as exc:
                self._fail(f"the render process is gone: {exc}")
            return out

    @property
    def broken(self) -> str:
        """Why the pipeline's child process is not used ('' while it is)."""
        return self._broken

    def _start_worker(self) -> None:
        to_child, from_parent = os.pipe()
        from_child, to_parent = os.pipe()
        code = f"from app.sim.mirror import _worker_main; _worker_main({to_child}, {to_parent})"
        try:
            proc = subprocess.Popen(
                [sys.executable, "-c", code],
                pass_fds=(to_child, to_parent),
                stdin=subprocess.DEVNULL,
                stdout=subprocess.DEVNULL,  # pybullet prints its build time there
            )
        except OSError as exc:
            for fd in (to_child, from_parent, from_child, to_parent):
                os.close(fd)
            self._fail(f"could not start the render process: {exc}")
            return
        os.close(to_child)
        os.close(to_parent)
        out, inp = os.fdopen(from_parent, "wb"), os.fdopen(from_child, "rb")
        self._worker = (proc, out, inp)
        try:
            pickle.dump((self.camera, self.colour, self.seed), out)
            out.flush()
        except OSError as exc:
            self._fail(f"the render process is gone: {exc}")

    def _readable(self, timeout: float) -> bool:
        return bool(select.select([self._worker[2]], [], [], timeout)[0])  # type: ignore[index]

    def _poll_ready(self) -> bool:
        try:
            if self._readable(0.0):
                return pickle.load(self._worker[2]) == ("ready",)  # type: ignore[index]
        except (EOFError, OSError, pickle.UnpicklingError) as exc:
            self._fail(f"the render process ended: {exc}")
        return False

    def _receive(self, pending: _Pending, target: int | None) -> tuple[Cloud, npt.NDArray[np.float32]] | None:
        """The pending frame's cloud and view depth, or None when it is stale (or the child failed)."""
        self._pending = None
        try:
            if not self._readable(RENDER_TIMEOUT):
                self._fail(f"the render process gave no frame in {RENDER_TIMEOUT:.0f} s")
                return None
            msg = pickle.load(self._worker[2])  # type: ignore[index]
        except (EOFError, OSError, pickle.UnpicklingError) as exc:
            self._fail(f"the render process ended: {exc}")
            return None
        if msg[0] != "ok":
            self._fail(str(msg[1]))
            return None
        stale = pending.generation != self._generation or time.monotonic() - pending.captured > self.max_age
        if stale:
            return None
        self.captured = pending.captured
        self.streamed += 1
        self.image = msg[4]
        return Cloud(msg[1], msg[2], pending.time), msg[3]

    def _fail(self, why: str) -> None:
        import logging

        logging.getLogger(__name__).warning("camera pipeline off, rendering in process: %s", why)
        self._broken = why
        self._stop_worker()
