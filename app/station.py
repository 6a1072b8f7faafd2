"""The station: a cell, a tracker fed by its camera, and the lock every user of the cell holds.

The console, the scripted teacher and the task loop (``app.loop``) all observe the rope through
one :class:`Station`: a fresh cloud, tracked (never the simulator's ground truth).
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator, Mapping
from dataclasses import dataclass

import numpy as np

import ropecpd
from app.cell import Cell, Cloud, DepthCell, GraspCell, HintedCell, Pose, StreamingCell, TrackingHints


@dataclass(frozen=True)
class Observation:
    """One camera frame and the rope tracked in it: cloud (M, 3) m, nodes (N, 3) m, cell time s."""

    cloud: Cloud
    nodes: np.ndarray
    time: float
    quality: ropecpd.FitQuality | None = None


@dataclass(frozen=True)
class Hold:
    """Nodes a gripper holds: the tool pose at the grasp and each held node's offset (3,) in the
    tool frame, metres (a fixed grasp keeps them)."""

    pose: Pose
    offsets: dict[int, np.ndarray]

    @classmethod
    def of(cls, nodes: np.ndarray, pose: Pose) -> Hold:
        """The hold of a gripper closed at ``pose`` on the rope ``nodes`` (N, 3): the node nearest
        the tool and its two neighbours (the grasp holds the node's position and direction)."""
        j = int(np.argmin(np.linalg.norm(nodes - pose.position, axis=1)))
        held = (i for i in (j - 1, j, j + 1) if 0 <= i < len(nodes))
        return cls(pose, {i: pose.rotation.T @ (nodes[i] - pose.position) for i in held})

    def made_at(self, pose: Pose) -> bool:
        """Whether this hold is the one made at the grasp pose ``pose``."""
        same = np.array_equal(pose.position, self.pose.position)
        return bool(same and np.array_equal(pose.rotation, self.pose.rotation))

    def anchors(self, pose: Pose) -> dict[int, np.ndarray]:
        """{node: (3,) world position} of the held nodes with the tool at ``pose``."""
        return {i: pose.position + pose.rotation @ off for i, off in self.offsets.items()}


class Station:
    """A cell, a tracker fed by its camera, and the lock every user of the cell holds.

    cloud_target: points per cloud asked of the cell (None: every segmented point).

    The default tracker takes what the cell knows of its rope and camera
    (``cell.tracking_hints()``, :class:`app.cell.TrackingHints`: node count, radius, camera
    centre, how far the rope goes on past its end nodes). Each frame it is also told, where the
    cell can say:

    * what the arms hide from the camera: a cell whose class is a :class:`app.cell.DepthCell`
      gives the depth image of each cloud (the console's camera mirror, ``app.console.CameraCell``,
      gives its own; a wrapper that only forwards attributes to a cell does not count);
    * which nodes a gripper holds: once ``cell.holding(arm)`` says an arm holds the rope, the
      tracked node nearest the tool at the grasp (``cell.grasp_pose(arm)`` where the cell has it,
      :class:`app.cell.GraspCell`; else the tool pose when the station first sees the hold) and
      its two neighbours are anchored to the hand, each at its offset in the tool frame then
      (``ropecpd.Tracker.update(anchors=...)``), until the arm lets go.
    """

    def __init__(
        self, cell: Cell, tracker: ropecpd.Tracker | None = None, *, cloud_target: int | None = None
    ):
        self.cell = cell
        self._own = tracker is None
        """The station made its tracker (``configure`` may make another); else it was given one."""
        self.setting: Mapping[str, object] = {}
        """The tracker keywords the station's own tracker was made with beside the cell's hints."""
        self.tracker = self._make_tracker() if tracker is None else tracker
        self.cloud_target = cloud_target
        self.lock = threading.RLock()
        self.latest: Observation | None = None
        self._started = False
        # the cell's own class must give the depth: a wrapper that forwards attributes to a cell but
        # takes its clouds elsewhere passes ``isinstance`` (it finds ``cloud_and_view`` through
        # ``__getattr__``), and the depth would not be of its cloud
        self._depth = issubclass(type(cell), DepthCell)
        self._streams = isinstance(cell, StreamingCell)  # asked once, not at every frame
        self.holds: dict[str, Hold] = {}
        """The holds the tracker is told of, per arm (see the class docstring)."""

    def _make_tracker(self) -> ropecpd.Tracker:
        cell = self.cell
        hints = cell.tracking_hints() if isinstance(cell, HintedCell) else TrackingHints()
        return ropecpd.Tracker(**{**hints.tracker_config(), **self.setting})  # type: ignore[arg-type]

    def configure(self, setting: Mapping[str, object]) -> bool:
        """Track with the ``ropecpd.Tracker`` keywords ``setting`` beside the cell's hints (a
        task's tracker setting, ``server.library.TRACKERS``): a tracker made so replaces the
        station's own, which finds the rope afresh in the next frame. Returns whether it changed;
        a station given its tracker keeps it (its maker chose it)."""
        with self.lock:
            if not self._own or dict(setting) == dict(self.setting):
                return False
            self.setting = dict(setting)
            self.tracker = self._make_tracker()
            self._started = False
            self.holds.clear()
            return True

    def observe(self) -> Observation:
        """Take a cloud and track the rope in it (the first frame finds the rope from scratch)."""
        with self.lock:
            if self._depth:
                cloud, view = self.cell.cloud_and_view(self.cloud_target)  # type: ignore[union-attr]
            else:
                cloud, view = self.cell.cloud(self.cloud_target), None
            if not self._started:
                nodes = self.tracker.initialize(cloud.points)
                self._started = True
                self.holds.clear()
            else:
                anchors = self._anchors()
                nodes = self.tracker.update(cloud.points, anchors=anchors or None, visible=view)
            self.latest = Observation(cloud=cloud, nodes=nodes, time=cloud.time, quality=self.tracker.quality)
            return self.latest

    def _anchors(self) -> dict[int, np.ndarray]:
        """{node: (3,) position, metres} of the nodes the grippers hold now; starts a hold for an
        arm that took the rope since the last frame (from the estimate of that frame, which is
        the rope as it lay when the gripper closed) and ends the hold of an arm that let go."""
        cell = self.cell
        knows_grasp = isinstance(cell, GraspCell)
        anchors: dict[int, np.ndarray] = {}
        for arm in cell.arms:
            if not cell.holding(arm):
                self.holds.pop(arm, None)
                continue
            at = cell.grasp_pose(arm) if knows_grasp else None  # type: ignore[union-attr]
            hold = self.holds.get(arm)
            if hold is None or (at is not None and not hold.made_at(at)):
                hold = Hold.of(self.tracker.nodes, at if at is not None else cell.pose(arm))
                self.holds[arm] = hold
            anchors.update(hold.anchors(cell.pose(arm)))
        return anchors

    def restart_tracking(self) -> None:
        """Find the rope from scratch in the next frame (after a reset of the cell)."""
        with self.lock:
            self._started = False
            self.holds.clear()

    @contextlib.contextmanager
    def following(self) -> Iterator[None]:
        """A block whose frames follow a motion (``observe`` here may track a cloud one frame
        late, rendered while the previous frame was tracked, where the cell's camera can:
        :class:`app.cell.StreamingCell`); what is planned on is observed outside it."""
        with self.cell.streaming() if self._streams else contextlib.nullcontext():  # type: ignore[attr-defined]
            yield

    def step(self, seconds: float) -> None:
        with self.lock:
            self.cell.step(seconds)

    def state(self) -> np.ndarray:
        """(N, 3) the current tracked rope, from a fresh frame."""
        return self.observe().nodes
