"""The console's 3D scene (viser's ``server.scene``): every handle built once, then updated in place.

What is drawn: the table and a floor grid; both arms (:class:`app.console.arms.ArmDrawing`), each
named at its base, and a translucent copy of each (the ghosts: a replayed recovery in Review, a
previewed motion in Repeat) with its tool marked; the camera's cloud; the tracked rope (a line
through its nodes, paler where it passes under itself as a knot diagram shows a crossing, and the
nodes); the warped grid of the current registration (the paper's Fig.
10); the taught and the warped trajectories; the task's goal; the draft's waypoints as transform
controls, their labels stacked where waypoints lie close; where a previewed motion's grippers
close and open; a failure's rope and cloud (a replay in Review, a recovery taught). The cloud,
the tracked rope, the warped grid and the goal can be hidden (:meth:`Scene.show`). Positions are
world frame, metres.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import viser

import ropecpd.topology
from app.cell import ARMS, JointState, Table
from app.console.arms import ArmDrawing, to_wxyz
from app.teaching import Observation
from app.urdf import configuration

COLOURS = {
    "cloud": (200, 200, 200),
    "rope": (230, 40, 40),
    "nodes": (255, 220, 0),
    "taught": (40, 110, 255),
    "warped": (255, 140, 0),
    "grid": (150, 150, 160),
    "goal": (30, 200, 80),
    "failure": (170, 60, 220),
    "table": (140, 128, 115),
    "grasp": (20, 160, 60),
    "release": (230, 120, 0),
}
LEGEND = {
    "cloud": "the camera's point cloud",
    "rope": "the rope as tracked in it (nodes yellow; paler where it passes under itself)",
    "goal": "the task's goal shape",
    "taught": "a trajectory as taught (or the draft's path)",
    "warped": "the trajectory warped onto the rope now",
    "grid": "the warped space (the registration)",
    "failure": "a failure's rope (replayed in Review, or a recovery taught) and the ghost arms",
    "grasp": "a gripper closes here (preview)",
    "release": "a gripper opens here (preview)",
}
"""What each colour of the scene shows (the console's legend)."""
LAYERS = ("cloud", "rope", "grid", "goal")
"""What the operator can hide (:meth:`Scene.show`)."""
LABEL_NEAR = 0.05
"""Waypoint labels of waypoints nearer than this (metres) are stacked, not drawn over each other."""
LABEL_STEP = 0.03
"""Height between stacked waypoint labels, metres."""
GHOST = (0.67, 0.24, 0.86)
"""Colour (r, g, b in [0, 1]) of the arms of a replayed recovery, drawn at ``GHOST_OPACITY``."""
GHOST_OPACITY = 0.45
GIZMO_SCALE = 0.2
"""Length of a waypoint gizmo's arrows, metres."""
GRID_LIFT = 0.004
"""The warped grid is drawn this far above the table top, metres (not hidden in it)."""
ARM_MOVED = 1e-4
"""An arm is drawn again when one of its joints moved by more than this (radians or metres)."""
VIEW = {"position": (1.3, -0.9, 1.05), "look_at": (0.0, 0.0, 0.05), "up_direction": (0.0, 0.0, 1.0)}
"""Where a browser's camera starts, world frame, metres."""


def polyline(points: np.ndarray) -> np.ndarray:
    """(P, 3) polyline -> (P - 1, 2, 3) segments (at least one, degenerate if needed)."""
    P = np.asarray(points, dtype=np.float32).reshape(-1, 3)
    if len(P) < 2:
        P = np.zeros((2, 3), np.float32) if len(P) == 0 else np.repeat(P, 2, axis=0)
    return np.stack([P[:-1], P[1:]], axis=1)


UNDER_PALE = 0.7
"""How far toward white the lower strand is drawn where the rope crosses over itself."""


def under_segments(nodes: np.ndarray) -> list[int]:
    """The segments of the chain (segment k joins nodes k and k + 1) that pass under another part
    of it seen from above (``ropecpd.topology.crossings``), sorted, each once."""
    X = np.asarray(nodes, float).reshape(-1, 3)
    if len(X) < 4 or not np.isfinite(X).all():
        return []
    return sorted({c.under for c in ropecpd.topology.crossings(X)})


def pale(rgb: tuple[int, int, int], amount: float = UNDER_PALE) -> tuple[int, int, int]:
    """``rgb`` taken ``amount`` of the way to white."""
    return tuple(round(c + amount * (255 - c)) for c in rgb)  # type: ignore[return-value]


def segments(lines: Sequence[np.ndarray]) -> np.ndarray:
    """Several (P, 3) polylines as one (S, 2, 3) segment array."""
    return np.concatenate([polyline(x) for x in lines]) if lines else polyline(np.zeros((0, 3)))


def label_heights(
    positions: Sequence[np.ndarray], near: float = LABEL_NEAR, step: float = LABEL_STEP
) -> list[float]:
    """Heights above each waypoint (metres) of its label: ``step``, one ``step`` more for each
    earlier waypoint within ``near`` of it, so that the labels of waypoints close together are
    stacked instead of drawn over each other."""
    out: list[float] = []
    P = [np.asarray(p, float) for p in positions]
    for i, p in enumerate(P):
        below = [out[j] for j in range(i) if np.linalg.norm(P[j] - p) < near]
        h = step
        while any(abs(h - b) < 0.5 * step for b in below):
            h += step
        out.append(h)
    return out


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


@dataclass(frozen=True)
class WaypointMarker:
    """A draft waypoint as the scene shows it: pose (position (3,) m, rotation (3, 3)) and label."""

    position: np.ndarray
    rotation: np.ndarray
    label: str


class Scene:
    """The scene's handles. table: the cell's table; bases: {arm: (4, 4) world from the arm's base}."""

    def __init__(self, server: viser.ViserServer, table: Table, bases: Mapping[str, np.ndarray]):
        self.server = server
        self.table = table
        scene = server.scene
        scene.set_up_direction("+z")
        (hx, hy), depth = table.half, table.thickness
        scene.add_box(
            "/table",
            color=COLOURS["table"],
            dimensions=(2 * hx, 2 * hy, depth),
            position=(0, 0, table.top - 0.5 * depth - 0.001),
        )
        scene.add_grid("/floor", width=2.0, height=2.0, cell_size=0.1, position=(0, 0, -0.05), plane="xy")
        self.arms = {arm: ArmDrawing(scene, f"/{arm}", bases[arm]) for arm in ARMS}
        """The cell's arms as they stand."""
        for arm in ARMS:  # which arm is which, at its base (the robot's left, not the screen's)
            at = np.asarray(bases[arm], float)[:3, 3] + [0.0, 0.0, 0.02]
            scene.add_label(f"/names/{arm}", f"{arm} arm", position=tuple(at))
        self.ghosts = {
            arm: ArmDrawing(
                scene, f"/review/ghost_{arm}", bases[arm], colour=GHOST, opacity=GHOST_OPACITY, visible=False
            )
            for arm in ARMS
        }
        """The arms as a replayed recovery moves them, drawn over the real ones (Review)."""
        self.tools = {
            arm: scene.add_icosphere(
                f"/review/tool_{arm}", radius=0.015, color=COLOURS["failure"], visible=False
            )
            for arm in ARMS
        }
        """Where a replayed recovery's tools aim."""
        empty = np.zeros((1, 3), np.float32)
        self.cloud = scene.add_point_cloud(
            "/cloud", empty, colors=COLOURS["cloud"], point_size=0.004, precision="float32"
        )
        self.rope = scene.add_line_segments("/rope", polyline(empty), COLOURS["rope"], thickness=0.008)
        self.rope_under = scene.add_line_segments(
            "/rope/under", polyline(empty), pale(COLOURS["rope"]), thickness=0.008, visible=False
        )
        self.nodes = scene.add_point_cloud(
            "/rope_nodes", empty, colors=COLOURS["nodes"], point_size=0.012, precision="float32"
        )
        self.grid = self._lines("/warp/grid", "grid", 0.003)
        self.taught = self._lines("/trajectory/taught", "taught", 0.005)
        self.warped = self._lines("/trajectory/warped", "warped", 0.006)
        self.goal = self._lines("/goal", "goal", 0.006)
        self.failure_rope = self._lines("/review/rope", "failure", 0.008)
        self.failure_cloud = self._hidden_points("/review/cloud", "failure", 0.004)
        self.marks = self._hidden_points("/preview/marks", "grasp", 0.03)
        """Where a previewed motion's grippers close (green) and open (orange)."""
        self.shown = dict.fromkeys(LAYERS, True)
        """{layer: whether the operator wants it drawn} (:meth:`show`)."""
        self._planned = False  # a decision's drawings are up
        self._goal = False  # the task has a goal
        self.gizmos: list[viser.TransformControlsHandle] = []
        """The draft's waypoints, in order (rebuilt by :meth:`show_waypoints`)."""
        self._labels: list[viser.LabelHandle] = []
        self._gizmo_lock = threading.RLock()
        self._draw_lock = threading.RLock()
        self._drawn_q: dict[str, np.ndarray] = {}
        self.updates: deque[SceneUpdate] = deque(maxlen=2000)
        """The last frames put in the scene (cloud, tracked rope, arms), oldest first."""
        self.drawn = 0
        """Frames put in the scene since it was made."""

    def _hidden_points(self, name: str, colour: str, size: float) -> viser.PointCloudHandle:
        """An empty point cloud in the scene, drawn once it is given points and shown."""
        empty = np.zeros((0, 3), dtype=np.float32)
        return self.server.scene.add_point_cloud(
            name, empty, colors=COLOURS[colour], point_size=size, precision="float32", visible=False
        )

    def _lines(self, name: str, colour: str, thickness: float) -> viser.LineSegmentsHandle:
        empty = polyline(np.zeros((1, 3)))
        return self.server.scene.add_line_segments(
            name, empty, COLOURS[colour], thickness=thickness, visible=False
        )

    def place_camera(self, client: viser.ClientHandle) -> None:
        """Point a newly connected browser's camera at the table (``VIEW``)."""
        client.camera.position = VIEW["position"]
        client.camera.look_at = VIEW["look_at"]
        client.camera.up_direction = VIEW["up_direction"]

    def reset_view(self) -> None:
        """Every browser's camera back where it started (``VIEW``)."""
        for client in list(self.server.get_clients().values()):
            self.place_camera(client)

    def show(self, layer: str, on: bool) -> None:
        """Draw or hide one of ``LAYERS`` (the grid and the goal only while there is one)."""
        if layer not in LAYERS:
            raise ValueError(f"unknown layer {layer!r}; expected one of {LAYERS}")
        self.shown[layer] = bool(on)
        handles = {
            "cloud": [(self.cloud, True)],
            "rope": [(self.rope, True), (self.nodes, True)],
            "grid": [(self.grid, self._planned)],
            "goal": [(self.goal, self._goal)],
        }
        for h, present in handles[layer]:
            h.visible = bool(on) and present

    # ---- the live frame

    def draw(self, obs: Observation, joints: Mapping[str, JointState], captured: float | None = None) -> None:
        """Put a frame in the scene: its cloud, the rope tracked in it (line and nodes) and the
        arms at ``joints``, all in one of viser's atomic blocks: a viewer never sees the cloud of
        one frame with the rope or the arms of another, and the block's messages wake viser's
        event loop once rather than once each (a cross-thread call each, a dozen a frame with the
        arms' links while they move). captured: when the cell's state of this cloud was read
        (``time.monotonic()``; None: unknown)."""
        with self._draw_lock, self.server.atomic():
            pts = obs.cloud.points.astype(np.float32)
            self.cloud.points = pts if len(pts) else np.zeros((1, 3), np.float32)  # drawn or not
            if obs.cloud.colours is not None and len(pts):
                self.cloud.colors = obs.cloud.colours
            nodes = obs.nodes.astype(np.float32)
            # where it passes under itself, the lower strand pale, as a knot diagram breaks it
            # (two lines: viser's per-vertex line colours come out white)
            line = polyline(nodes)
            under = under_segments(nodes)
            if under:
                self.rope_under.points = line[under]
                rest = np.delete(line, under, axis=0)
                line = rest if len(rest) else line[:1, :1].repeat(2, axis=1)  # none left: a point
            self.rope.points = line
            if bool(under) != self.rope_under.visible:  # a child of the rope: hidden with it
                self.rope_under.visible = bool(under)
            self.nodes.points = nodes
            self.draw_arms(joints)
            self.drawn += 1
            self.updates.append(
                SceneUpdate(time.monotonic(), captured, obs.cloud.time, len(obs.cloud.points), len(obs.nodes))
            )

    def draw_arms(self, joints: Mapping[str, JointState], *, force: bool = False) -> None:
        """Pose each arm that moved by more than ``ARM_MOVED`` since it was drawn (force: every arm)."""
        with self._draw_lock:
            for arm, js in joints.items():
                q = configuration(js)
                last = self._drawn_q.get(arm)
                if force or last is None or np.abs(q - last).max() > ARM_MOVED:
                    self.arms[arm].update(q)
                    self._drawn_q[arm] = q

    @property
    def rate(self) -> float:
        """Frames put in the scene over the last second."""
        now = time.monotonic()
        return float(sum(1 for u in self.updates if now - u.drawn <= 1.0))

    # ---- plans, paths, goal

    def draw_plan(
        self,
        taught: Sequence[np.ndarray],
        warped: Sequence[np.ndarray],
        grid: Sequence[np.ndarray],
    ) -> None:
        """A decision's trajectories (polylines (K, 3) per arm, as taught and as warped) and its
        warped grid (polylines (P, 3) on the table top), replacing the last decision's."""
        with self.server.atomic():  # drawn together, never half the old and half the new
            self.taught.points = segments(taught)
            self.warped.points = segments(warped)
            self.grid.points = segments([g + [0.0, 0.0, GRID_LIFT] for g in grid])
            self.taught.visible = self.warped.visible = True
            self._planned = bool(grid)
            self.grid.visible = self._planned and self.shown["grid"]

    def hide_plan(self) -> None:
        """No decision drawn: its trajectories, its grid, the preview's ghosts and marks."""
        self._planned = False
        for h in (self.taught, self.warped, self.grid, self.marks):
            h.visible = False
        self.show_ghosts(None)

    def show_ghosts(self, joints: Mapping[str, np.ndarray] | None) -> None:
        """The translucent arms posed at {arm: (8,) URDF configuration} (None: hidden)."""
        for arm, ghost in self.ghosts.items():
            if joints is None or arm not in joints:
                ghost.visible = False
            else:
                ghost.update(joints[arm])
                ghost.visible = True

    def draw_marks(self, grasps: np.ndarray, releases: np.ndarray) -> None:
        """Where grippers close (G, 3) and open (R, 3), metres (none: hidden)."""
        G, R = np.reshape(grasps, (-1, 3)), np.reshape(releases, (-1, 3))
        if not len(G) + len(R):
            self.marks.visible = False
            return
        colours = np.array([COLOURS["grasp"]] * len(G) + [COLOURS["release"]] * len(R), np.uint8)
        self.marks.points, self.marks.colors = np.vstack([G, R]).astype(np.float32), colours
        self.marks.visible = True

    def draw_path(self, lines: Sequence[np.ndarray]) -> None:
        """The taught path: one polyline (K, 3) per arm (none: hidden)."""
        lines = [x for x in lines if len(x)]
        self.taught.points = segments(lines)
        self.taught.visible = bool(lines)

    def draw_goal(self, goal: np.ndarray | None) -> None:
        """The task's goal rope (N, 3), or none."""
        if goal is not None:
            self.goal.points = polyline(goal)
        self._goal = goal is not None
        self.goal.visible = self._goal and self.shown["goal"]

    # ---- the draft's waypoints

    def show_waypoints(
        self, waypoints: Sequence[WaypointMarker], on_drag: Callable[[int], Callable[[Any], None]]
    ) -> None:
        """Transform controls for the draft's waypoints, replacing the old ones; the drag of
        waypoint i calls ``on_drag(i)`` with viser's event. Call when the list changes, not while
        one is dragged (a rebuilt gizmo ends the operator's drag)."""
        with self._gizmo_lock:
            for label in self._labels:  # children first: removing a gizmo removes them too
                label.remove()
            for h in self.gizmos:
                h.remove()
            self.gizmos, self._labels = [], []
            heights = label_heights([w.position for w in waypoints])
            for i, w in enumerate(waypoints):
                h = self.server.scene.add_transform_controls(
                    f"/waypoints/{i}",
                    scale=GIZMO_SCALE,
                    position=w.position,
                    wxyz=to_wxyz(w.rotation),
                    line_width=4.0,
                    depth_test=False,  # drawn over the arm it sits in
                )
                up = np.asarray(w.rotation, float).T @ [
                    0.0,
                    0.0,
                    heights[i],
                ]  # world up, gizmo frame
                label = self.server.scene.add_label(f"/waypoints/{i}/label", w.label, position=tuple(up))
                h.on_update(on_drag(i))
                self.gizmos.append(h)
                self._labels.append(label)

    def move_gizmo(self, i: int, position: np.ndarray, rotation: np.ndarray) -> None:
        """Put waypoint i's gizmo at a pose (a move from the panel, or back where a refused drag began)."""
        with self._gizmo_lock:
            if i < len(self.gizmos):
                h = self.gizmos[i]
                h.position, h.wxyz = position, to_wxyz(rotation)

    # ---- review

    def show_failure(self, state: np.ndarray | None, cloud: np.ndarray | None = None) -> None:
        """A failure's rope (N, 3) and cloud (M, 3) (state None: hide them, and the replay's tools)."""
        if state is None:
            for h in (self.failure_rope, self.failure_cloud, *self.tools.values()):
                h.visible = False
            return
        self.failure_rope.points = polyline(state)
        self.failure_rope.visible = True
        seen = cloud is not None and len(cloud) > 0
        if seen:
            self.failure_cloud.points = np.asarray(cloud, np.float32)
        self.failure_cloud.visible = seen
