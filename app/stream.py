"""What a cell streams: its station's frames, its arms, its camera's image, and the task loop's
plans and events, to a session stream (``server.session.SessionStream``: live to Foxglove with
``server.live.LiveStream``, or recorded with ``server.session.SessionRecorder``; the same calls).

Topics (``server.session``): the frames on ``/trackers/<tracker>/...`` (``tracker``: the console
streams as ``server.live.CONSOLE_TRACKER``); every arm link's frame, each arm's base and the
camera on ``/cell/tf`` (frames ``<arm>/<link>`` and ``camera``; ``app.urdf``); the arms' meshes
on ``/cell/arms``, once for a recording and again for each new live viewer of that topic; the
camera's colour image on ``/cell/camera/image`` (:data:`MAX_IMAGE_WIDTH`); plans on
``/planner/...``; grasps and failures on ``/events/...``.

A live stream is written only where a viewer subscribed (``SessionStream.wants``): with nobody
watching, a frame costs the stream next to nothing.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import numpy as np
import numpy.typing as npt

from app.cell import ARMS, CameraImage, Cell, JointState, KinematicCell
from app.loop import RepeatPlan, StepReport
from app.station import Observation
from app.urdf import ArmModel, configuration, panda_model
from server import messages
from server.library import Library
from server.live import CONSOLE_TRACKER
from server.session import CAMERA_IMAGE, CELL_ARMS, CELL_TF, FAILURE, GRASP, SessionStream
from server.topics import Transform
from server.trackers import fit_of

CAMERA_FRAME = "camera"
"""The camera's frame on ``/cell/tf`` (x right, y down, z along the view, as an image's)."""
MAX_IMAGE_WIDTH = 340
"""The widest image streamed, pixels: a wider one is streamed as every k-th pixel of every k-th
row (:func:`image_step`). The console's 680 x 510 camera streams 340 x 255 (260 kB), which with
``server.live.BACKLOG`` bounds what a viewer that stops reading can hold to about 17 MB."""


MOVED = 1e-5
"""An arm's frames are streamed again when one of its joints moved more than this (radians or
metres) since they were last sent."""
REFRESH = 1.0
"""Every frame on ``/cell/tf`` is sent at least this often, seconds."""


def image_step(width: int) -> int:
    """The k that brings an image ``width`` pixels wide to at most :data:`MAX_IMAGE_WIDTH`."""
    return max(1, -(-int(width) // MAX_IMAGE_WIDTH))


class CellStream:
    """Streams ``cell``'s side of a session to ``out``. model: the arms' URDF model (default the
    Panda's, ``app.urdf.panda_model``); tracker: the id its frames are streamed under."""

    def __init__(
        self,
        out: SessionStream,
        cell: Cell,
        *,
        tracker: str = CONSOLE_TRACKER,
        model: ArmModel | None = None,
    ):
        self.out = out
        self.tracker = tracker
        self.model = model or panda_model()
        self.bases = {
            arm: np.asarray(cell.kinematics(arm).base, float)
            if isinstance(cell, KinematicCell)
            else np.eye(4)
            for arm in ARMS
        }
        self.frames = 0
        self._meshes_for = -1  # the subscription count the arms' meshes were last sent for
        self._tf_for = -1  # and the arms' whole set of frames
        self._tf_full = -np.inf  # time.monotonic() when they were
        self._tf_q: dict[str, npt.NDArray[np.float64]] = {}  # each arm's configuration as last sent
        self._mesh_list = [m for arm in ARMS for m in self.model.link_meshes(prefix=arm)]

    @property
    def wants_image(self) -> bool:
        """Whether the camera's image is streamed now (a live viewer subscribed to it, or a
        recording): a camera may pass images only then."""
        return self.out.wants(CAMERA_IMAGE)

    @property
    def world(self) -> str:
        return self.out.out.frame

    def frame(
        self,
        obs: Observation,
        joints: Mapping[str, JointState],
        image: CameraImage | None = None,
        *,
        update_ms: float = 0.0,
    ) -> None:
        """One tracked frame with the arms as they stood and the camera's image (if given)."""
        fit = fit_of(obs.quality)
        timing = {"update_ms": update_ms, "total_ms": update_ms}
        self.out.frame(self.tracker, self.frames, obs.cloud.points, obs.nodes, fit, timing)
        self.frames += 1
        if self.out.wants(CELL_TF):
            self._stream_frames(joints, None if image is None else image.camera_to_world)
        viewers = self.out.out.subscriptions(CELL_ARMS)
        if viewers != self._meshes_for:
            self._meshes_for = viewers
            self.out.arm_meshes(self._mesh_list)
        if image is not None and self.out.wants(CAMERA_IMAGE):
            k = image_step(image.rgb.shape[1])
            self.out.image(image.rgb[::k, ::k], CAMERA_FRAME)

    def _stream_frames(
        self, joints: Mapping[str, JointState], camera: npt.NDArray[np.float64] | None
    ) -> None:
        """The frames of the arms that moved (by more than :data:`MOVED`); every frame, the
        camera's too, for a new viewer of ``/cell/tf`` and at least every :data:`REFRESH`
        seconds (a transform is good until the next one; a latecomer has all of them soon)."""
        now, viewers = time.monotonic(), self.out.out.subscriptions(CELL_TF)
        full = viewers != self._tf_for or now - self._tf_full >= REFRESH
        q = {arm: configuration(js) for arm, js in joints.items()}
        moved = {
            arm: js
            for arm, js in joints.items()
            if full or arm not in self._tf_q or np.abs(q[arm] - self._tf_q[arm]).max() > MOVED
        }
        if full:
            self._tf_for, self._tf_full = viewers, now
        if moved:
            self.out.cell(self.transforms(moved, camera if full else None))
            self._tf_q.update({arm: q[arm] for arm in moved})

    def transforms(
        self, joints: Mapping[str, JointState], camera_to_world: npt.NDArray[np.float64] | None = None
    ) -> list[Transform]:
        """Every arm link's frame (``app.urdf.ArmModel.transforms``) and the camera's."""
        out = []
        for arm, js in joints.items():
            out += self.model.transforms(configuration(js), self.bases[arm], world=self.world, prefix=arm)
        if camera_to_world is not None:
            out.append(Transform(self.world, CAMERA_FRAME, camera_to_world))
        return out

    def plan(self, rp: RepeatPlan) -> None:
        """A decision of the task loop (its ``on_plan`` hook), with the warped waypoints and grid."""
        plan = rp.plan
        self.out.decision(plan.record(), plan.poses(), plan.grid)

    def step(self, report: StepReport, library: Library, task: str) -> None:
        """What became of a decision (the loop's ``after_step`` hook): its grasp events and the
        failure it recorded, if any."""
        outcome = report.outcome
        for e in () if outcome is None else outcome.events:
            self.out.event(
                GRASP,
                messages.GraspRecord(
                    arm=e.arm, waypoint=e.waypoint, gripper=e.gripper, grasped=e.grasped, time=time.time()
                ),
            )
        if report.failure_id is not None:
            self.out.event(FAILURE, library.failure(task, report.failure_id).record(task))
