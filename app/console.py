"""The operator console: the cell, the service and a viser UI in one process (``ropecpd console``).

::

    console = Console.start(host="127.0.0.1", port=8080, service_port=8081, task=None)
    console.url        # the address to open
    console.rate       # scene updates per second over the last second
    console.close()

The scene is built once and its handles updated in place by one background thread (step the
cell, take a cloud, track, draw). Everything the buttons do goes through :mod:`app.teaching`
(state) and ``server.library`` (files); long actions run on a worker thread with a progress
notification, and every error becomes a notification. The service (FastAPI, OpenAPI at
``/docs``) runs in a uvicorn thread on ``service_port`` and shares the console's task library.

Like the service, the console binds 127.0.0.1 unless told otherwise; another host needs
``$ROPECPD_TOKEN``, which each browser must enter before its clicks are obeyed.
"""

from __future__ import annotations

import argparse
import contextlib
import html
import logging
import os
import secrets
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import viser
from scipy.spatial.transform import Rotation

import ropecpd
from app.cell import ARMS, TABLE, Cloud, TableCell
from app.sim.camera import CameraModel, MirrorCamera
from app.sim.cell import SimCell, SimConfig, coarse_panda_urdf
from app.sim.kinematics import PANDA_URDF
from app.sim.shapes import SHAPES
from app.teaching import (
    Observation,
    Repeater,
    RepeatPlan,
    Station,
    StepReport,
    TeachSession,
)
from server.library import LibraryError, Step
from server.security import check_name
from server.settings import TOKEN_ENV, Settings, is_loopback

log = logging.getLogger("ropecpd.console")

COLOURS = {
    "rope": (230, 40, 40),
    "nodes": (255, 220, 0),
    "taught": (40, 110, 255),
    "warped": (255, 140, 0),
    "grid": (150, 150, 160),
    "goal": (30, 200, 80),
    "failure": (170, 60, 220),
    "table": (140, 128, 115),
}
DEFAULT_TASK = "demo"
RATE_LOG_SECONDS = 5.0
STATUS_SECONDS = 1.0
GIZMO_SCALE = 0.2
"""Length of a waypoint gizmo's arrows, metres."""
CAMERA = CameraModel(width=680, height=510)
HEADLESS_CHROMIUM_ARGS = [  # a headless Chromium showing the console: software WebGL, no background traffic
    "--no-sandbox",
    "--use-angle=swiftshader",
    "--enable-unsafe-swiftshader",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]
"""The console's simulated camera: about 5,000 rope points per cloud (the cell's default 320 x 240
gives about 1,200)."""


def _wxyz(R: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def _matrix(wxyz: np.ndarray) -> np.ndarray:
    w, x, y, z = wxyz
    return Rotation.from_quat([x, y, z, w]).as_matrix()


def _polyline(points: np.ndarray) -> np.ndarray:
    """(P, 3) polyline -> (P - 1, 2, 3) segments (at least one, degenerate if needed)."""
    P = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(P) < 2:
        P = np.zeros((2, 3), np.float32) if len(P) == 0 else np.repeat(P, 2, axis=0)
    return np.stack([P[:-1], P[1:]], axis=1)


def _segments(lines: list[np.ndarray]) -> np.ndarray:
    return np.concatenate([_polyline(x) for x in lines]) if lines else _polyline(np.zeros((0, 3)))


def similarity_html(similarities: dict[str, float], threshold: float, chosen: str | None = None) -> str:
    """Similarities as horizontal bars with a line at the threshold (green above, red below)."""
    if not similarities:
        return "<p style='font-size:0.8em'>No decision yet.</p>"
    rows = []
    t = 100 * threshold
    for name, eta in similarities.items():
        pct = max(0.0, min(100.0, 100 * eta))
        colour = "#2e9e55" if eta >= threshold else "#d9534f"
        bold = "font-weight:bold;" if name == chosen else ""
        rows.append(
            f"<div style='font-size:0.75em;{bold}'>{html.escape(name)} {pct:.0f} %</div>"
            "<div style='position:relative;height:10px;background:#ddd;border-radius:2px;margin:0 0 4px 0'>"
            f"<div style='width:{pct:.1f}%;height:100%;background:{colour};border-radius:2px'></div>"
            f"<div style='position:absolute;left:{t:.0f}%;top:-2px;width:2px;height:14px;"
            "background:#222'></div>"
            "</div>"
        )
    return (
        f"<div class='ropecpd-similarities' style='padding:0 12px'>{''.join(rows)}"
        f"<div style='font-size:0.7em'>line: {t:.0f} % threshold</div></div>"
    )


REPLAY_SPEED = 0.25
"""Tool speed of a replayed recovery, m/s (the simulated cell's ``move_speed``)."""
REPLAY_FPS = 20.0
FINGER_OPEN = 0.04
"""Finger joint of an open Panda gripper, metres (each finger; closed: 0)."""


@dataclass(frozen=True)
class ReplayFrames:
    """A taught scenario's trajectories as the arms move along them, frame by frame.

    times: (T,) seconds from the start. joints: {arm: (T, 8)} the URDF configuration (7 joints,
    then the finger) of each frame. tools: {arm: (T, 3)} the tool position each frame aims at,
    metres. missed: {arm: frames where IK found no solution (the arm holds its last pose)}.
    Arms without waypoints are not in the dicts.
    """

    times: np.ndarray
    joints: dict[str, np.ndarray]
    tools: dict[str, np.ndarray]
    missed: dict[str, int]


def replay_frames(
    waypoints: dict[str, tuple[np.ndarray, np.ndarray, list[str]]],
    kinematics: Callable[[str], Any],
    start: dict[str, np.ndarray],
    *,
    speed: float = REPLAY_SPEED,
    fps: float = REPLAY_FPS,
    spacing: float = 0.005,
) -> ReplayFrames:
    """Frames of both arms moving along their waypoints at once, as the cell runs a scenario:
    positions interpolated linearly and rotations slerped between waypoints
    (``ropecpd.Trajectory.sample``), the tool at ``speed`` m/s, gripper commands from the
    waypoint on; joint angles by inverse kinematics from ``start`` {arm: (7,)} on.

    kinematics(arm) must have ``ik(position, rotation, q0=...)`` returning ``.q`` and
    ``.success`` (``app.sim.kinematics.PandaKinematics``)."""
    arms = {arm: w for arm, w in waypoints.items() if len(w[0])}
    if not arms:
        raise ValueError("the scenario has no waypoints to replay")
    samples, lengths = {}, {}
    for arm, (P, R, grippers) in arms.items():
        s = ropecpd.Trajectory.from_poses(arm, P, R, grippers).sample(spacing=spacing)
        along = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(s.positions, axis=0), axis=1))])
        samples[arm], lengths[arm] = s, along
    duration = max(max(a[-1] for a in lengths.values()) / speed, 0.5)
    times = np.arange(0.0, duration + 0.5 / fps, 1.0 / fps)
    joints, tools, missed = {}, {}, {}
    for arm, s in samples.items():
        kin, along = kinematics(arm), lengths[arm]
        q = np.asarray(start[arm], float)
        qs, ps, miss = [], [], 0
        for t in times:
            k = int(np.clip(np.searchsorted(along, speed * t, side="right") - 1, 0, len(along) - 1))
            nxt = min(k + 1, len(along) - 1)
            gap = along[nxt] - along[k]
            u = 0.0 if gap <= 0 else float(np.clip((speed * t - along[k]) / gap, 0.0, 1.0))
            p = (1 - u) * s.positions[k] + u * s.positions[nxt]
            R = s.rotations[nxt] if u > 0.5 else s.rotations[k]
            sol = kin.ik(p, R, q0=q)
            if sol.success:
                q = np.asarray(sol.q, float)
            else:
                miss += 1
            finger = FINGER_OPEN if s.grippers[k] == "open" else 0.0
            qs.append(np.concatenate([q, [finger]]))
            ps.append(p)
        joints[arm], tools[arm], missed[arm] = np.array(qs), np.array(ps), miss
    return ReplayFrames(times, joints, tools, missed)


class _Note:
    """The same notification in several browsers; ``update`` changes them all."""

    def __init__(self, handles: list[Any]):
        self.handles = handles

    def update(self, **props: Any) -> None:
        for h in self.handles:
            for k, v in props.items():
                try:
                    setattr(h, k, v)
                except Exception:  # noqa: BLE001 - a client that left
                    pass


@dataclass(frozen=True)
class SceneUpdate:
    """One frame put in the scene: when it was drawn and when its cell state was read (both
    ``time.monotonic()``, seconds), the cell clock of its cloud, and its sizes."""

    drawn: float
    captured: float | None  # None: taken outside the console's camera (unknown)
    cell_time: float
    points: int
    nodes: int

    @property
    def age(self) -> float | None:
        """Seconds from reading the cell's state to the frame being in the scene."""
        return None if self.captured is None else self.drawn - self.captured


class CameraCell:
    """A simulated cell whose camera cloud is rendered through ``app.sim.camera.MirrorCamera``
    (the same clouds as ``SimCell.cloud``, in a fraction of the time: only the window around the
    rope is rendered, the table once); every other attribute is the cell's own.

    Inside ``with cell.streaming():`` (the console's scene loop) a cloud comes from the camera's
    pipeline: the cell's poses are read at once and rendered in a child process while the loop
    tracks, draws and steps, so each call returns the frame read at the previous one. Everywhere
    else (teaching, planning, repeating) a cloud shows the cell as it is at the call.

    ``captured(cell_time)`` gives the wall-clock time (``time.monotonic()``) at which the poses
    of the cloud of that cell time were read, for the last few hundred clouds."""

    def __init__(self, cell: SimCell, rng: np.random.Generator | None = None, *, pipeline: bool = True):
        self.cell = cell
        self.camera = MirrorCamera(
            cell.client, cell.config.camera, lambda: cell.time, rng or np.random.default_rng(0)
        )
        self.pipeline = pipeline
        self._captured: dict[float, float] = {}
        self._local = threading.local()

    def __getattr__(self, name: str) -> Any:
        return getattr(self.cell, name)

    @contextlib.contextmanager
    def streaming(self) -> Iterator[None]:
        """Clouds taken in this block, on this thread, come from the camera's pipeline."""
        self._local.streaming = True
        try:
            yield
        finally:
            self._local.streaming = False

    def cloud(self, target: int | None = 200) -> Cloud:
        cloud = self.camera.stream(target) if self._streaming else self.camera.cloud(target)
        self._note(cloud)
        return cloud

    def cloud_and_view(self, target: int | None = 200) -> tuple[Cloud, ropecpd.DepthImage]:
        """:meth:`cloud` and the depth image of the same frame (``app.cell.DepthCell``: the
        station's tracker is told what the arms hide from the camera)."""
        cam = self.camera
        cloud, view = cam.stream_and_view(target) if self._streaming else cam.cloud_and_view(target)
        self._note(cloud)
        return cloud, view

    @property
    def _streaming(self) -> bool:
        return self.pipeline and getattr(self._local, "streaming", False)

    def _note(self, cloud: Cloud) -> None:
        if self.camera.captured is not None:
            self._captured[cloud.time] = self.camera.captured
        if len(self._captured) > 512:
            for k in list(self._captured)[:256]:
                del self._captured[k]

    def captured(self, cell_time: float) -> float | None:
        return self._captured.get(cell_time)

    def close(self) -> None:
        self.camera.close()
        self.cell.close()


class _ArmDrawing:
    """An arm's URDF in the scene, posed from joint angles.

    ``viser.extras.ViserUrdf.update_cfg`` recomputes every link's transform and resends all of
    them (about 10 ms an arm here); the Panda's moving joints only turn about (or slide along)
    their axes, so this sends the rotation of each revolute joint's frame and the position of each
    prismatic one, and only for the joints that moved."""

    def __init__(self, urdf: Any):
        self.urdf = urdf
        frames = getattr(urdf, "_joint_frames", None)
        joints = getattr(urdf, "_joint_map_values", None)
        self._moving: list[tuple[Any, Any, int, float, float]] = []  # frame, joint, index, mimic
        self._fast = frames is not None and joints is not None
        if self._fast:
            names = list(urdf._urdf.actuated_joint_names)
            for frame, joint in zip(frames, joints, strict=True):
                source, mult, offset = joint.name, 1.0, 0.0
                if joint.mimic is not None:
                    source = joint.mimic.joint
                    mult, offset = float(joint.mimic.multiplier), float(joint.mimic.offset or 0.0)
                if joint.type in ("revolute", "continuous", "prismatic") and source in names:
                    self._moving.append((frame, joint, names.index(source), mult, offset))
        self._last: np.ndarray | None = None

    def update(self, q: np.ndarray) -> None:
        if not self._fast or self._last is None:
            self.urdf.update_cfg(q)  # the first time: every frame, fixed joints too
            self._last = q.copy()
            return
        for frame, joint, k, mult, offset in self._moving:
            if abs(q[k] - self._last[k]) <= 1e-6:
                continue
            value = mult * q[k] + offset
            origin = joint.origin if joint.origin is not None else np.eye(4)
            axis = np.asarray(joint.axis, float)
            if joint.type == "prismatic":
                frame.position = origin[:3, 3] + origin[:3, :3] @ (axis * value)
            else:
                R = origin[:3, :3] @ Rotation.from_rotvec(axis * value).as_matrix()
                frame.wxyz = _wxyz(R)
        self._last = q.copy()


@dataclass
class _Controls:
    """Transform controls of the draft's waypoints (rebuilt when the list changes)."""

    handles: list[viser.TransformControlsHandle]
    labels: list[viser.LabelHandle]


class Console:
    """The viser console over one station (cell + tracker), one task library and the service."""

    def __init__(
        self,
        server: viser.ViserServer,
        station: Station,
        service: Any,
        *,
        task: str | None = None,
        token: str = "",
        url: str = "",
    ):
        self.server = server
        self.station = station
        self.service = service
        self.library = service.library
        self.token = token
        self.url = url
        self.authorized: set[int] = set()
        self.teach = TeachSession(station, self.library)
        self.repeater = Repeater(station, self.library, on_frame=self._on_frame, on_plan=self._on_plan)
        self.task = task or next(iter(sorted(self.library.tasks)), DEFAULT_TASK)
        self._worker = ThreadPoolExecutor(max_workers=1, thread_name_prefix="console-action")
        self._busy = threading.Event()  # the scene loop pauses: an action drives the cell
        self._acting = threading.Event()  # an action runs (one at a time)
        self._stop = threading.Event()
        self._draw_lock = threading.Lock()
        self._ui_lock = threading.RLock()
        self._controls = _Controls([], [])
        self.updates: deque[SceneUpdate] = deque(maxlen=2000)
        """The last frames put in the scene (cloud, tracked rope, arms), oldest first."""
        self._last_q: dict[str, np.ndarray] = {}
        self._last_plan: RepeatPlan | None = None
        self._failure_view: str | None = None
        self.replaying: ReplayFrames | None = None  # the last replay's frames (Review)
        self.replay_frame = -1  # and the last frame of it drawn
        self.last_error: str = ""
        self.finished: list[str] = []  # titles of the long actions that have ended, in order
        self.recovery_modal: viser.GuiModalHandle | None = None
        self._build_scene()
        self._build_gui()
        self.server.on_client_connect(self._on_connect)
        self._loop = threading.Thread(target=self._run_loop, name="console-loop", daemon=True)
        self._loop.start()

    # ================================================================ life cycle

    @classmethod
    def start(
        cls,
        *,
        host: str = "127.0.0.1",
        port: int = 8080,
        service_port: int | None = None,
        task: str | None = None,
        recordings: Path | None = None,
        cell: SimCell | None = None,
        seed: int = 0,
        shape: str = "bent",
        mirror_camera: bool = True,
        camera_pipeline: bool = True,
    ) -> Console:
        """Start the cell, the service (uvicorn thread) and the viser server; raises
        ``ValueError`` for a host beyond loopback without ``$ROPECPD_TOKEN``.

        cell: default a ``SimCell`` with the console's camera (``CAMERA``). mirror_camera: take a
        simulated cell's clouds through :class:`CameraCell` (False: ``SimCell.cloud`` itself);
        camera_pipeline: the scene loop's clouds rendered in a child process meanwhile."""
        import uvicorn

        from server.app import create_app
        from server.service import Service

        token = os.environ.get(TOKEN_ENV, "")
        if not is_loopback(host) and not token:
            raise ValueError(
                f"host {host!r} is reachable from other machines: set {TOKEN_ENV}, or bind 127.0.0.1"
            )
        service_port = port + 1 if service_port is None else service_port
        settings = Settings.from_env(host=host, port=service_port, recordings_dir=recordings)
        service = Service.start(settings)
        if task is not None and task not in service.library.tasks:
            log.warning("task %r is not in the library yet: teaching it creates it", task)
        app = create_app(settings, service)
        config = uvicorn.Config(
            app, host=host, port=service_port, log_level="warning", ws="websockets-sansio"
        )
        api = uvicorn.Server(config)
        api.install_signal_handlers = lambda: None  # type: ignore[method-assign]
        threading.Thread(target=api.run, name="service", daemon=True).start()
        cell = cell or SimCell(SimConfig(camera=CAMERA), seed=seed, shape=shape)  # type: ignore[arg-type]
        if mirror_camera and isinstance(cell, SimCell):
            cell = CameraCell(cell, pipeline=camera_pipeline)
        station = Station(cell)
        station.observe()
        server = viser.ViserServer(host=host, port=port, label="RopeCPD", verbose=False)
        shown = "127.0.0.1" if host in ("0.0.0.0", "::") else host
        console = cls(server, station, service, task=task, token=token, url=f"http://{shown}:{port}")
        console._api = api
        console.service_url = f"http://{shown}:{service_port}"
        return console

    def close(self) -> None:
        self._stop.set()
        self.repeater.stop()
        self._loop.join(timeout=5)
        self._worker.shutdown(wait=False, cancel_futures=True)
        api = getattr(self, "_api", None)
        if api is not None:
            api.should_exit = True
        self.server.stop()
        self.service.close()
        close = getattr(self.station.cell, "close", None)
        with self.station.lock:
            if close is not None:
                close()

    # ================================================================ scene

    def _build_scene(self) -> None:
        import yourdfpy
        from viser.extras import ViserUrdf

        scene = self.server.scene
        scene.set_up_direction("+z")
        cell = self.station.cell
        table = cell.table if isinstance(cell, TableCell) else TABLE
        (hx, hy), depth = table.half, table.thickness
        scene.add_box(
            "/table",
            color=COLOURS["table"],
            dimensions=(2 * hx, 2 * hy, depth),
            position=(0, 0, table.top - 0.5 * depth - 0.001),
        )
        scene.add_grid("/floor", width=2.0, height=2.0, cell_size=0.1, position=(0, 0, -0.05), plane="xy")
        root = os.path.dirname(PANDA_URDF)

        def meshes(fname: str) -> str:
            return fname.replace("package://", root + os.sep)

        urdf = yourdfpy.URDF.load(coarse_panda_urdf(), filename_handler=meshes, load_meshes=True)
        self.urdf: dict[str, ViserUrdf] = {}
        self._arm_drawing: dict[str, _ArmDrawing] = {}
        self._ghost: dict[str, _ArmDrawing] = {}
        self._ghost_root: dict[str, viser.FrameHandle] = {}
        kinematics = getattr(self.station.cell, "kinematics", None)
        for arm in ARMS:
            base = kinematics(arm).base if kinematics is not None else np.eye(4)
            scene.add_frame(f"/{arm}", position=base[:3, 3], wxyz=_wxyz(base[:3, :3]), show_axes=False)
            self.urdf[arm] = ViserUrdf(self.server, urdf, root_node_name=f"/{arm}")
            self._arm_drawing[arm] = _ArmDrawing(self.urdf[arm])
            # the arm as a replayed recovery moves it, drawn over the real one (Review)
            self._ghost_root[arm] = scene.add_frame(
                f"/review/ghost_{arm}",
                position=base[:3, 3],
                wxyz=_wxyz(base[:3, :3]),
                show_axes=False,
                visible=False,
            )
            ghost = ViserUrdf(
                self.server,
                urdf,
                root_node_name=f"/review/ghost_{arm}",
                mesh_color_override=(0.67, 0.24, 0.86, 0.45),
            )
            self._ghost[arm] = _ArmDrawing(ghost)
        self._draw_arms(force=True)
        empty = np.zeros((1, 3), np.float32)
        self.cloud_handle = scene.add_point_cloud(
            "/cloud", empty, colors=(200, 200, 200), point_size=0.004, precision="float32"
        )
        self.rope_handle = scene.add_line_segments(
            "/rope", _polyline(empty), COLOURS["rope"], thickness=0.008
        )
        self.nodes_handle = scene.add_point_cloud(
            "/rope_nodes", empty, colors=COLOURS["nodes"], point_size=0.012, precision="float32"
        )
        self.grid_handle = scene.add_line_segments(
            "/warp/grid", _polyline(empty), COLOURS["grid"], thickness=0.003, visible=False
        )
        self.taught_handle = scene.add_line_segments(
            "/trajectory/taught", _polyline(empty), COLOURS["taught"], thickness=0.005, visible=False
        )
        self.warped_handle = scene.add_line_segments(
            "/trajectory/warped", _polyline(empty), COLOURS["warped"], thickness=0.006, visible=False
        )
        self.goal_handle = scene.add_line_segments(
            "/goal", _polyline(empty), COLOURS["goal"], thickness=0.006, visible=False
        )
        self.failure_rope = scene.add_line_segments(
            "/review/rope", _polyline(empty), COLOURS["failure"], thickness=0.008, visible=False
        )
        self.failure_cloud = scene.add_point_cloud(
            "/review/cloud",
            empty,
            colors=COLOURS["failure"],
            point_size=0.004,
            precision="float32",
            visible=False,
        )
        self.replay_markers = {
            arm: scene.add_icosphere(
                f"/review/tool_{arm}", radius=0.015, color=COLOURS["failure"], visible=False
            )
            for arm in ARMS
        }
        self._draw_goal()

    def _draw_arms(self, force: bool = False) -> None:
        cell = self.station.cell
        with self.station.lock:
            joints = {arm: cell.joints(arm) for arm in ARMS}
        for arm, js in joints.items():
            q = np.concatenate([js.positions, [js.gripper_width / 2]])
            last = self._last_q.get(arm)
            if force or last is None or np.abs(q - last).max() > 1e-4:
                self._arm_drawing[arm].update(q)
                self._last_q[arm] = q

    def _draw_goal(self) -> None:
        task = self.library.tasks.get(self.task)
        goal = None if task is None else task.goal
        if goal is not None:
            self.goal_handle.points = _polyline(goal)
        self.goal_handle.visible = goal is not None

    def draw_observation(self, obs: Observation) -> None:
        """Put a frame in the scene: cloud, tracked rope (line and nodes), arms."""
        with self._draw_lock:
            pts = obs.cloud.points.astype(np.float32)
            self.cloud_handle.points = pts if len(pts) else np.zeros((1, 3), np.float32)
            if obs.cloud.colours is not None and len(pts):
                self.cloud_handle.colors = obs.cloud.colours
            nodes = obs.nodes.astype(np.float32)
            self.rope_handle.points = _polyline(nodes)
            self.nodes_handle.points = nodes
            self._draw_arms()
            captured = getattr(self.station.cell, "captured", None)
            self.updates.append(
                SceneUpdate(
                    time.monotonic(),
                    None if captured is None else captured(obs.cloud.time),
                    obs.cloud.time,
                    len(obs.cloud.points),
                    len(obs.nodes),
                )
            )

    def _draw_plan(self, rp: RepeatPlan | None) -> None:
        if rp is None:
            for h in (self.taught_handle, self.warped_handle, self.grid_handle):
                h.visible = False
            return
        self.taught_handle.points = _segments(list(rp.taught.values()))
        self.warped_handle.points = _segments(list(rp.warped.values()))
        grid = [g + [0.0, 0.0, 0.004] for g in (rp.plan.grid or [])]  # just above the table top
        self.grid_handle.points = _segments(grid)
        for h in (self.taught_handle, self.warped_handle):
            h.visible = True
        self.grid_handle.visible = bool(grid)

    def _draw_draft(self) -> None:
        """Transform controls and a taught-path line for the draft's waypoints (the controls are
        rebuilt: call when the list changes, not while one is dragged)."""
        with self._ui_lock:
            for lab in self._controls.labels:  # children first: removing a gizmo removes them too
                lab.remove()
            for h in self._controls.handles:
                h.remove()
            self._controls = _Controls([], [])
            draft = self.teach.draft
            if draft is None:
                self.taught_handle.visible = False
                self._refresh_teach()
                return
            for i, w in enumerate(draft.waypoints):
                h = self.server.scene.add_transform_controls(
                    f"/waypoints/{i}",
                    scale=GIZMO_SCALE,
                    position=w.position,
                    wxyz=_wxyz(w.rotation),
                    line_width=4.0,
                    depth_test=False,  # drawn over the arm it sits in
                )
                lab = self.server.scene.add_label(
                    f"/waypoints/{i}/label", f"{i} {w.arm} {w.gripper}", position=(0, 0, 0.03)
                )
                h.on_update(self._drag_callback(i))
                self._controls.handles.append(h)
                self._controls.labels.append(lab)
            self._draw_path()
            self._refresh_teach()

    def _draw_path(self) -> None:
        """The taught-path line through the draft's waypoints, per arm."""
        draft = self.teach.draft
        if draft is None:
            self.taught_handle.visible = False
            return
        lines = [
            np.array([w.position for w in draft.waypoints if w.arm == arm]).reshape(-1, 3) for arm in ARMS
        ]
        lines = [x for x in lines if len(x)]
        self.taught_handle.points = _segments(lines)
        self.taught_handle.visible = bool(lines)

    def _drag_callback(self, i: int) -> Callable[[Any], None]:
        def on_drag(event: Any) -> None:
            # callbacks run in a thread pool, perhaps out of order: each reads the gizmo's pose
            # as it is now (the latest the browser sent), so the last to run applies the last pose
            if not self._allowed(event.client):
                return
            try:
                self.drag_waypoint(
                    i, np.asarray(event.target.position), np.asarray(event.target.wxyz), event.phase
                )
            except Exception as exc:  # noqa: BLE001 - shown to the operator
                self._error("Could not move the waypoint", exc)

        return on_drag

    # ================================================================ loop

    def _run_loop(self) -> None:
        last_log = last_status = time.monotonic()
        last = time.monotonic()
        while not self._stop.is_set():
            now = time.monotonic()
            dt, last = min(now - last, 0.1), now
            if self._busy.is_set():  # a long action drives the cell and draws its own frames
                time.sleep(0.02)
                continue
            try:
                if not self.station.lock.acquire(timeout=0.2):
                    continue
                try:
                    self.station.cell.step(dt)
                    streaming = getattr(self.station.cell, "streaming", None)
                    with streaming() if streaming is not None else contextlib.nullcontext():
                        obs = self.station.observe()
                finally:
                    self.station.lock.release()
                self.draw_observation(obs)
                if now - last_status >= STATUS_SECONDS:  # for people: a steady line, not a flicker
                    self.status_rate.content = self._status_text(obs)
                    last_status = now
            except Exception as exc:  # noqa: BLE001 - the loop must live on
                self._error("Scene update failed", exc)
                time.sleep(0.5)
            if now - last_log > RATE_LOG_SECONDS:
                log.info(
                    "scene updates: %.1f /s (cloud %d points)",
                    self.rate,
                    len(self.station.latest.cloud.points),
                )
                last_log = now

    @property
    def rate(self) -> float:
        """Scene updates per second over the last second."""
        now = time.monotonic()
        return float(sum(1 for u in self.updates if now - u.drawn <= 1.0))

    def _status_text(self, obs: Observation) -> str:
        q = obs.quality
        fit = "" if q is None else (" · fit ok" if q.ok else f" · fit poor: {q.reason}")
        return (
            f"**Task** `{self.task}` · {self.rate:.0f} updates/s · cloud {len(obs.cloud.points)} pts"
            f" · t = {obs.time:.1f} s{fit}"
        )

    def _on_frame(self, obs: Observation) -> None:
        self.draw_observation(obs)

    def _on_plan(self, rp: RepeatPlan) -> None:
        self._last_plan = rp
        self._draw_plan(rp)
        p = rp.plan
        self.similarity_html.content = similarity_html(p.similarities, p.threshold, p.step)

    # ================================================================ GUI

    def _build_gui(self) -> None:
        gui = self.server.gui
        gui.configure_theme(control_width="large", dark_mode=False, show_logo=False)
        self.status_rate = gui.add_markdown("**RopeCPD** starting…")
        names = sorted(set(self.library.tasks) | {self.task})
        self.task_dropdown = gui.add_dropdown("Task", options=names, initial_value=self.task)
        self.new_task = gui.add_text("New task", initial_value="")
        self.new_task.on_update(self._guard(self._on_new_task))
        self.task_dropdown.on_update(self._guard(self._on_task))
        tabs = gui.add_tab_group()
        with tabs.add_tab("Teach"):
            self.step_name = gui.add_text("Step name", initial_value=self._next_step_name())
            self.start_button = gui.add_button("Start step")
            self.start_button.on_click(self._guard(lambda _: self.start_step()))
            with gui.add_folder("Waypoints"):
                self.add_left = gui.add_button("Add left waypoint")
                self.add_right = gui.add_button("Add right waypoint")
                self.add_left.on_click(self._guard(lambda _: self.add_waypoint("left")))
                self.add_right.on_click(self._guard(lambda _: self.add_waypoint("right")))
                self.waypoint_pick = gui.add_dropdown("Waypoint", options=["-"], initial_value="-")
                self.offset = gui.add_vector3("Offset (m)", initial_value=(0.0, 0.0, -0.05), step=0.01)
                self.nudge = gui.add_button("Move by offset")
                self.nudge.on_click(self._guard(lambda _: self.nudge_waypoint()))
                self.gripper_buttons = gui.add_button_group("Gripper", options=["open", "closed"])
                self.gripper_buttons.on_click(self._guard(lambda e: self.set_gripper(e.target.value)))
                self.order_buttons = gui.add_button_group("Order", options=["up", "down", "go to", "delete"])
                self.order_buttons.on_click(self._guard(lambda e: self.edit_waypoint(e.target.value)))
            self.waypoint_list = gui.add_markdown("No step being taught.")
            self.save_button = gui.add_button("Save step", color="green")
            self.save_button.on_click(self._guard(lambda _: self.save()))
            self.cancel_button = gui.add_button("Discard draft")
            self.cancel_button.on_click(self._guard(lambda _: self.discard()))
        with tabs.add_tab("Repeat"):
            self.plan_button = gui.add_button("Plan (show warped trajectory)")
            self.plan_button.on_click(self._guard(lambda _: self.action("Planning", self._plan_only)))
            self.one_button = gui.add_button("Repeat one step", color="blue")
            self.one_button.on_click(
                self._guard(lambda _: self.action("Repeating one step", self._repeat_one))
            )
            self.all_button = gui.add_button("Repeat whole task")
            self.all_button.on_click(
                self._guard(lambda _: self.action("Repeating the task", self._repeat_all))
            )
            self.stop_button = gui.add_button("Stop", color="red")
            self.stop_button.on_click(self._guard(lambda _: self.stop()))
            self.progress = gui.add_progress_bar(0.0, visible=False, animated=True)
            gui.add_markdown("**Similarity to each step**")
            self.similarity_html = gui.add_html(similarity_html({}, 0.8))
            self.repeat_text = gui.add_markdown("")
            with gui.add_folder("Rope", expand_by_default=False):
                self.shape = gui.add_dropdown("Shape", options=list(SHAPES), initial_value="random")
                self.seed = gui.add_number("Seed", initial_value=1, step=1)
                self.reset_button = gui.add_button("Reset rope and arms")
                self.reset_button.on_click(
                    self._guard(
                        lambda _: self.action(
                            "Resetting", lambda: self.reset(int(self.seed.value), self.shape.value)
                        )
                    )
                )
                self.show_grid = gui.add_checkbox("Show warped grid", initial_value=True)
                self.show_grid.on_update(self._guard(lambda _: self._toggle_grid()))
        with tabs.add_tab("Review"):
            self.failure_pick = gui.add_dropdown("Failure", options=["-"], initial_value="-")
            self.failure_pick.on_update(self._guard(lambda _: self.show_failure()))
            self.failure_text = gui.add_markdown("No failures.")
            self.review_buttons = gui.add_button_group("", options=["show", "teach recovery", "replay"])
            self.review_buttons.on_click(self._guard(lambda e: self._review(e.target.value)))
            self.relabel = gui.add_text("Recovery name", initial_value="")
            self.recovery_buttons = gui.add_button_group("Recovery", options=["relabel", "delete"])
            self.recovery_buttons.on_click(self._guard(lambda e: self._recovery_edit(e.target.value)))
        self.tabs = tabs
        self._refresh_teach()
        self._refresh_review()

    def _on_connect(self, client: viser.ClientHandle) -> None:
        client.camera.position = (1.3, -0.9, 1.05)
        client.camera.look_at = (0.0, 0.0, 0.05)
        client.camera.up_direction = (0.0, 0.0, 1.0)
        if not self.token:
            self.authorized.add(client.client_id)
            return
        with client.gui.add_modal("Token required") as modal:
            client.gui.add_markdown(f"This console listens beyond this machine: enter `${TOKEN_ENV}`.")
            entry = client.gui.add_text("Token", initial_value="")
            go = client.gui.add_button("Unlock")

            @go.on_click
            def _(_: Any) -> None:
                if secrets.compare_digest(entry.value.encode(), self.token.encode()):
                    self.authorized.add(client.client_id)
                    modal.close()
                else:
                    client.add_notification(
                        "Wrong token", "The console stays locked.", color="red", auto_close_seconds=4
                    )

    def _allowed(self, client: viser.ClientHandle | None) -> bool:
        if not self.token:
            return True
        if client is not None and client.client_id in self.authorized:
            return True
        if client is not None:
            client.add_notification("Locked", f"Enter ${TOKEN_ENV} first.", color="red", auto_close_seconds=4)
        return False

    def _guard(self, fn: Callable[[Any], None]) -> Callable[[Any], None]:
        """A GUI callback that checks the token and turns exceptions into notifications."""

        def callback(event: Any) -> None:
            if not self._allowed(getattr(event, "client", None)):
                return
            try:
                fn(event)
            except Exception as exc:  # noqa: BLE001 - shown to the operator
                self._error("Could not do that", exc)

        return callback

    def notify(
        self,
        title: str,
        body: str,
        *,
        color: str | None = None,
        seconds: float | None = 5.0,
        loading: bool = False,
    ) -> _Note:
        """A notification in every connected browser (viser's are per client)."""
        handles = []
        for client in list(self.server.get_clients().values()):
            try:
                handles.append(
                    client.add_notification(
                        title,
                        body,
                        color=color,
                        auto_close_seconds=seconds,
                        loading=loading,
                        with_close_button=not loading,
                    )
                )
            except Exception:  # noqa: BLE001 - a client that just left
                pass
        return _Note(handles)

    def _error(self, title: str, exc: BaseException | str) -> None:
        text = str(exc) if isinstance(exc, str) else f"{exc}" or type(exc).__name__
        self.last_error = text
        log.warning("%s: %s", title, text)
        try:
            self.notify(title, text, color="red", seconds=8.0)
        except Exception:  # noqa: BLE001 - no client, or the server is closing
            pass

    # ---- long actions

    def action(self, title: str, fn: Callable[[], str | None], *, drives_cell: bool = True) -> Any:
        """Run ``fn`` on the worker thread with a progress notification; returns the future.
        drives_cell: the action steps the cell and draws its own frames, so the scene loop
        pauses meanwhile (False: the loop goes on, e.g. while a recovery is replayed)."""
        if self._busy.is_set() or self._acting.is_set():
            self.notify("Busy", "Another action is running: wait, or press Stop.", color="yellow")
            return None
        self._acting.set()
        if drives_cell:
            self._busy.set()
        note = self.notify(title, "working…", loading=True, seconds=None)
        self.progress.visible = True
        self.progress.value = 100.0

        def run() -> None:
            try:
                result = fn()
                note.update(
                    title=title,
                    body=result or "done",
                    loading=False,
                    with_close_button=True,
                    auto_close_seconds=5.0,
                )
            except Exception as exc:  # noqa: BLE001 - shown to the operator
                self.last_error = str(exc) or type(exc).__name__
                note.update(
                    title=f"{title} failed",
                    body=self.last_error,
                    loading=False,
                    with_close_button=True,
                    color="red",
                )
                log.warning("%s failed: %s", title, exc)
            finally:
                self.progress.visible = False
                self._busy.clear()
                self._acting.clear()
                self.finished.append(title)

        return self._worker.submit(run)

    # ================================================================ teach

    def _next_step_name(self) -> str:
        task = self.library.tasks.get(self.task)
        n = 0 if task is None else len(task.steps)
        return f"step-{n + 1}"

    def _on_task(self, _: Any) -> None:
        self.task = self.task_dropdown.value
        self.step_name.value = self._next_step_name()
        self._draw_goal()
        self._refresh_review()

    def _on_new_task(self, _: Any) -> None:
        name = self.new_task.value.strip()
        if not name:
            return
        check_name(name, "task name")
        options = list(self.task_dropdown.options)
        if name not in options:
            self.task_dropdown.options = [*options, name]
        self.task_dropdown.value = name
        self.task = name
        self.step_name.value = self._next_step_name()

    def start_step(self) -> None:
        name = self.step_name.value.strip()
        self.teach.start_step(self.task, name)
        self.notify("Teaching", f"step {name!r} of {self.task!r}: rope state recorded. Add waypoints.")
        self._draw_draft()

    def add_waypoint(self, arm: str) -> None:
        r = self.teach.add_waypoint(arm)
        self._draw_draft()
        if r.index is not None:
            self.waypoint_pick.value = str(r.index)
        self.notify("Waypoint added", r.detail, seconds=3.0)

    def _picked(self) -> int:
        if self.teach.draft is None or not self.teach.draft.waypoints:
            raise ValueError("no waypoint to act on: start a step and add one")
        v = self.waypoint_pick.value
        return int(v) if v.isdigit() else len(self.teach.draft.waypoints) - 1

    def drag_waypoint(self, i: int, position: np.ndarray, wxyz: np.ndarray, phase: str = "end") -> bool:
        """The path of a gizmo drag (phase 'start', 'update', 'end'): the arm follows; an
        unreachable pose is refused visibly and the gizmo snaps back to the last reachable pose.
        Returns whether the pose was accepted. The gizmos are not rebuilt here (a rebuilt gizmo
        would end the operator's drag): the path line and the list follow."""
        if self.teach.draft is None or i >= len(self.teach.draft.waypoints):
            return False
        if phase == "start":  # grabbed: nothing has moved yet
            return True
        r = self.teach.move_waypoint(i, position, _matrix(wxyz))
        w = self.teach.draft.waypoints[i]
        if not r.ok:
            if i < len(self._controls.handles):
                h = self._controls.handles[i]
                h.position, h.wxyz = w.position, _wxyz(w.rotation)
            if phase != "update":
                self._error("Out of reach", r.detail)
            self.waypoint_list.content = self._waypoint_text(refused=r.detail)
            return False
        with self._ui_lock:
            if i < len(self._controls.handles):  # a move from the panel: the gizmo goes there too
                h = self._controls.handles[i]
                h.position, h.wxyz = w.position, _wxyz(w.rotation)
            self._draw_path()
        if phase != "update":
            self._refresh_teach()
        return True

    def nudge_waypoint(self) -> None:
        i = self._picked()
        w = self.teach.draft.waypoints[i]
        self.drag_waypoint(i, w.position + np.asarray(self.offset.value), _wxyz(w.rotation))

    def set_gripper(self, gripper: str) -> None:
        r = self.teach.set_gripper(self._picked(), gripper)
        self._draw_draft()
        self.notify("Gripper", r.detail, seconds=3.0)

    def edit_waypoint(self, what: str) -> None:
        i = self._picked()
        n = len(self.teach.draft.waypoints)
        if what == "delete":
            self.teach.delete_waypoint(i)
        elif what == "up" and i > 0:
            self.teach.reorder(i, i - 1)
            self.waypoint_pick.value = str(i - 1)
        elif what == "down" and i < n - 1:
            self.teach.reorder(i, i + 1)
            self.waypoint_pick.value = str(i + 1)
        elif what == "go to":
            r = self.teach.go_to(i)
            if not r.ok:
                self._error("Out of reach", r.detail)
        self._draw_draft()

    def save(self) -> None:
        draft = self.teach.draft
        scenario = self.teach.save()
        kind = "recovery" if scenario.kind == "recovery" else "step"
        self.notify(
            "Saved", f"{kind} {scenario.name!r} of {draft.task!r} is in the library and planning with it."
        )
        if draft.task not in self.task_dropdown.options:
            self.task_dropdown.options = [*self.task_dropdown.options, draft.task]
        self.step_name.value = self._next_step_name()
        self._draw_draft()
        self._refresh_review()

    def discard(self) -> None:
        self.teach.cancel()
        self._draw_draft()

    def _waypoint_text(self, refused: str = "") -> str:
        d = self.teach.draft
        if d is None:
            return "No step being taught."
        head = f"**Teaching {d.kind} `{d.name}`** of `{d.task}` · {len(d.waypoints)} waypoint(s)"
        rows = [
            f"{i}. {w.arm} · ({w.position[0]:+.2f}, {w.position[1]:+.2f}, {w.position[2]:+.2f}) · {w.gripper}"
            for i, w in enumerate(d.waypoints)
        ]
        warn = f"\n\n**Refused:** {refused}" if refused else ""
        return head + ("\n\n" + "\n".join(rows) if rows else "") + warn

    def _refresh_teach(self) -> None:
        d = self.teach.draft
        n = 0 if d is None else len(d.waypoints)
        options = [str(i) for i in range(n)] or ["-"]
        current = self.waypoint_pick.value
        self.waypoint_pick.options = options
        self.waypoint_pick.value = current if current in options else options[-1]
        self.waypoint_list.content = self._waypoint_text()

    # ================================================================ repeat

    def _plan_only(self) -> str:
        rp = self.repeater.plan(self.task)
        p = rp.plan
        self.repeat_text.content = self._plan_text(rp)
        if p.needs_recovery:
            self.open_recovery(rp)
        return f"{p.step} at {p.similarity:.0%}"

    def _repeat_one(self) -> str:
        self.repeater._stop.clear()
        rp = self.repeater.plan(self.task)  # drawn (warped trajectory, grid) before anything moves
        self.repeat_text.content = self._plan_text(rp)
        report = self.repeater.execute(rp)
        return self._after(report)

    def _repeat_all(self) -> str:
        reports = self.repeater.run_task(self.task)
        if not reports:
            return "nothing ran"
        for r in reports[:-1]:
            log.info("repeat: %s %s", r.plan.plan.step, r.status)
        return self._after(reports[-1], count=len(reports))

    def _after(self, report: StepReport, count: int = 1) -> str:
        self.repeat_text.content = self._plan_text(report.plan) + f"\n\n**{report.status}**: {report.detail}"
        if report.status == "needs_recovery":
            self.open_recovery(report.plan)
            self._refresh_review()
        elif report.status == "failed":
            raise RuntimeError(report.detail)
        return f"{count} decision(s); last: {report.plan.plan.step} {report.status}"

    def _plan_text(self, rp: RepeatPlan) -> str:
        p = rp.plan
        verdict = "needs a recovery" if p.needs_recovery else "ready"
        took = f"planned in {p.seconds * 1000:.0f} ms"
        return f"Chose **{p.step}** ({p.kind}) at {p.similarity:.0%} · {verdict} · {took}"

    def stop(self) -> None:
        self.repeater.stop()
        self.notify("Stopping", "the arms stop after the current part of the trajectory", color="yellow")

    def reset(self, seed: int, shape: str) -> str:
        with self.station.lock:
            self.station.cell.reset(seed=seed, shape=shape)
            self.station.restart_tracking()
            obs = self.station.observe()
        self._last_q.clear()
        self.draw_observation(obs)
        self._draw_plan(None)
        self.similarity_html.content = similarity_html({}, 0.8)
        return f"{shape} rope, seed {seed}"

    def _toggle_grid(self) -> None:
        self.grid_handle.visible = bool(self.show_grid.value and self._last_plan is not None)

    # ================================================================ recovery

    def open_recovery(self, rp: RepeatPlan) -> None:
        """The modal that asks for a recovery demonstration for the plan's failure."""
        p = rp.plan
        if self.recovery_modal is not None:
            self.recovery_modal.close()
        gui = self.server.gui
        with gui.add_modal("Recovery needed") as modal:
            gui.add_markdown(
                f"The rope matches no step well enough: best **{p.step}** at **{p.similarity:.0%}**, "
                f"below the {p.threshold:.0%} threshold. The failure `{p.failure}` is in Review."
            )
            gui.add_html(similarity_html(p.similarities, p.threshold, p.step))
            gui.add_markdown(
                "Teach a recovery: add waypoints in **Teach** that bring the rope back to a taught shape, "
                "then **Save step**. It is planned with at once. A recovery of several moves is taught "
                "a move at a time (Review, *teach recovery* again): each starts from the rope as the "
                "previous one left it, and repeating re-plans after every move."
            )
            teach = gui.add_button("Teach recovery now", color="green")
            later = gui.add_button("Later")

            @teach.on_click
            def _(event: Any) -> None:
                if self._allowed(event.client):
                    modal.close()
                    self._guard(lambda _: self.start_recovery(p.failure))(event)

            @later.on_click
            def _(_: Any) -> None:
                modal.close()

        self.recovery_modal = modal

    def start_recovery(self, failure_id: str | None) -> None:
        if failure_id is None:
            raise ValueError("this decision recorded no failure")
        draft = self.teach.start_recovery(self.task, failure_id)
        self.show_failure(failure_id)
        self._draw_draft()
        moves = len(self.library.failure(self.task, failure_id).recoveries)
        where = "from the failure's rope" if not moves else f"move {moves + 1}, from the rope as it lies now"
        self.notify(
            "Teaching a recovery",
            f"{draft.name} for {failure_id} ({where}): add waypoints, then Save step. Teach one "
            "grasp-and-place per recovery move; the next move is taught from where it leaves the rope.",
        )

    # ================================================================ review

    def _refresh_review(self) -> None:
        task = self.library.tasks.get(self.task)
        failures = [] if task is None else list(task.failures.values())
        options = [f.id for f in reversed(failures)] or ["-"]
        self.failure_pick.options = options
        if self.failure_pick.value not in options:
            self.failure_pick.value = options[0]
        self.failure_text.content = self._failure_text()

    def _failure_text(self) -> str:
        task = self.library.tasks.get(self.task)
        failures = [] if task is None else list(task.failures.values())
        if not failures:
            return "No failures."
        rows = ["| time | step | best | recovery |", "|---|---|---|---|"]
        for f in reversed(failures[-12:]):
            when = datetime.fromtimestamp(f.time).strftime("%H:%M:%S")
            moves = ", ".join(f.recoveries) or "—"
            rows.append(f"| {when} | {f.best_step} | {f.best_similarity:.0%} | {moves} |")
        return f"**{len(failures)} failure(s)** of `{self.task}`\n\n" + "\n".join(rows)

    def show_failure(self, failure_id: str | None = None) -> None:
        fid = failure_id or self.failure_pick.value
        if fid == "-":
            for h in (self.failure_rope, self.failure_cloud, *self.replay_markers.values()):
                h.visible = False
            return
        f = self.library.failure(self.task, fid)
        self.failure_rope.points = _polyline(f.state)
        self.failure_rope.visible = True
        if f.cloud is not None and len(f.cloud):
            self.failure_cloud.points = f.cloud.astype(np.float32)
            self.failure_cloud.visible = True
        self._failure_view = fid

    def _review(self, what: str) -> None:
        fid = self.failure_pick.value
        if fid == "-":
            raise ValueError("no failure selected")
        if what == "show":
            self.show_failure(fid)
        elif what == "teach recovery":
            self.start_recovery(fid)
        elif what == "replay":
            self.action("Replaying the recovery", lambda: self.replay(fid), drives_cell=False)

    def replay(self, failure_id: str, speed: float = REPLAY_SPEED) -> str:
        """Show the failure (its rope and cloud) and replay the recovery taught for it, move after
        move: the arms, drawn translucent over the real ones, move along each move's trajectories
        at ``speed`` m/s and act their grippers, the tools marked; the cell itself does not move."""
        moves = self.library.recovery_moves(self.task, failure_id)
        if not moves:
            raise ValueError(f"no recovery was taught for {failure_id}: teach one first")
        kinematics = getattr(self.station.cell, "kinematics", None)
        if kinematics is None:
            raise ValueError("this cell has no kinematics to pose the arms of a replay")
        with self.station.lock:
            start = {arm: self.station.cell.joints(arm).positions.copy() for arm in ARMS}
        self.show_failure(failure_id)
        said = []
        for step in moves:
            if self._stop.is_set():
                break
            frames = replay_frames(step.waypoints, kinematics, start, speed=speed)
            self._play(step, frames)
            start.update({arm: q[-1][:7] for arm, q in frames.joints.items()})
            missed = sum(frames.missed.values())
            arms = ", ".join(f"{arm} {len(step.waypoints[arm][0])}" for arm in frames.joints)
            note = f"; {missed} frame(s) out of the arms' reach held the last pose" if missed else ""
            said.append(f"{step.name!r}: waypoints {arms}, {frames.times[-1]:.1f} s{note}")
        return "recovery " + "; then ".join(said)

    def _play(self, step: Step, frames: ReplayFrames) -> None:
        """Draw one move of a replayed recovery: its taught trajectory, the ghost arms along it."""
        lines = [P for P, _, _ in step.waypoints.values() if len(P)]
        self.taught_handle.points = _segments(lines)
        self.taught_handle.visible = True
        self.replaying = frames
        shown = list(frames.joints)
        try:
            for arm in shown:
                self._ghost[arm].update(frames.joints[arm][0])
                self._ghost_root[arm].visible = True
                self.replay_markers[arm].visible = True
            began = time.monotonic()
            for k, t in enumerate(frames.times):
                if self._stop.is_set():
                    break
                for arm in shown:
                    self._ghost[arm].update(frames.joints[arm][k])
                    self.replay_markers[arm].position = frames.tools[arm][k]
                self.replay_frame = k
                self.progress.value = 100.0 * (k + 1) / len(frames.times)
                time.sleep(max(0.0, began + t - time.monotonic()))
            time.sleep(0.5)  # the last pose, a moment
        finally:
            for arm in shown:
                self._ghost_root[arm].visible = False
                self.replay_markers[arm].visible = False

    def _recovery_edit(self, what: str) -> None:
        fid = self.failure_pick.value
        f = self.library.failure(self.task, fid) if fid != "-" else None
        if f is None or f.recovery is None:
            raise ValueError("select a failure that has a recovery")
        moves = list(f.recoveries)
        if what == "delete":  # the whole recovery, last move first
            for name in reversed(moves):
                self.library.delete_recovery(self.task, name)
            self.notify("Deleted", f"recovery {', '.join(moves)} of {fid}: the failure is open again")
        else:  # the first move takes the name, move k the name with -k
            name = self.relabel.value.strip()
            if not name:
                raise ValueError("type the recovery's new name in 'Recovery name' first")
            new = [name] + [f"{name}-{k}" for k in range(2, len(moves) + 1)]
            task = self.library.task(self.task)
            for old, n in zip(moves, new, strict=True):  # refused before any move is renamed
                check_name(n, "recovery name")
                if n != old and task.find(n) is not None:
                    raise LibraryError(409, f"task {self.task!r} has a step or recovery named {n!r} already")
            for old, n in zip(moves, new, strict=True):
                self.library.rename_recovery(self.task, old, n)
            self.notify("Renamed", f"recovery {', '.join(moves)} of {fid} is now {', '.join(new)}")
        self._refresh_review()


def run(args: argparse.Namespace) -> int:
    """``ropecpd console``: start everything, print the address, serve until interrupted."""
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s", stream=sys.stderr)
    logging.getLogger("websockets").setLevel(logging.WARNING)
    try:
        console = Console.start(host=args.host, port=args.port, task=args.task)
    except (ValueError, OSError) as exc:
        print(f"ropecpd console: {exc}", file=sys.stderr)
        return 2
    tasks = ", ".join(sorted(console.library.tasks)) or "none yet (teach one)"
    print(
        f"RopeCPD console: open {console.url}  (service {console.service_url}/docs; tasks: {tasks})",
        flush=True,
    )
    try:
        while True:
            time.sleep(1.0)
    except KeyboardInterrupt:
        pass
    finally:
        console.close()
    return 0
