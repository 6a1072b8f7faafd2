"""The console's camera: a simulated cell whose clouds come through the mirror camera.

:class:`CameraCell` is a ``SimCell`` whose camera cloud is rendered by
``app.sim.mirror.MirrorCamera`` (the same clouds as ``SimCell.cloud``, in a fraction of the time:
only the window around the rope is rendered, the table once). It implements the Protocols of
``app.cell`` that the cell does, each method written out and handed to the cell, so that
``isinstance(camera_cell, SomeProtocol)`` says what it really offers: :class:`~app.cell.Cell`,
:class:`~app.cell.DepthCell` (its own: the depth image of its own cloud),
:class:`~app.cell.StreamingCell` (its own: clouds through the camera's pipeline),
:class:`~app.cell.ImageCell` (its own: the colour image of its own cloud),
:class:`~app.cell.GraspCell`, :class:`~app.cell.HintedCell`, :class:`~app.cell.KinematicCell`,
:class:`~app.cell.CheckingCell`, :class:`~app.cell.LimitedCell`, :class:`~app.cell.RestingCell`,
:class:`~app.cell.TableCell` and :class:`~app.cell.ClosableCell`.
Anything else of the simulator is ``camera_cell.cell``'s.
"""

from __future__ import annotations

import contextlib
import threading
from collections.abc import Iterator, Sequence
from typing import Any

import numpy as np
import numpy.typing as npt

from app.cell import (
    Arm,
    CameraImage,
    Cloud,
    JointState,
    Motion,
    Outcome,
    Pose,
    Refusal,
    Sync,
    Table,
    TrackingHints,
    Trajectories,
    Waypoint,
)
from app.sim.cell import SimCell
from app.sim.kinematics import PandaKinematics
from app.sim.mirror import MirrorCamera
from app.stream import image_step
from ropecpd.tracker import DepthImage

CAPTURES_KEPT = 512
"""How many clouds' capture times :meth:`CameraCell.captured` remembers."""


class CameraCell:
    """A ``SimCell`` seen through a ``MirrorCamera`` (see the module docstring).

    Inside ``with cell.streaming():`` (the console's scene loop) a cloud comes from the camera's
    pipeline: the cell's poses are read at once and rendered in a child process while the loop
    tracks, draws and steps, so each call returns the frame read at the previous one. Everywhere
    else (teaching, planning, repeating) a cloud shows the cell as it is at the call.

    ``captured(cell_time)`` gives the wall-clock time (``time.monotonic()``) at which the poses
    of the cloud of that cell time were read, for the last ``CAPTURES_KEPT`` clouds."""

    def __init__(self, cell: SimCell, rng: np.random.Generator | None = None, *, pipeline: bool = True):
        self.cell = cell
        self.camera = MirrorCamera(
            cell.client, cell.config.camera, lambda: cell.time, rng or np.random.default_rng(0)
        )
        self.pipeline = pipeline
        self._camera_to_world = cell.config.camera.camera_to_world()
        self._camera_to_world.flags.writeable = False
        self._captured: dict[float, float] = {}
        self._local = threading.local()

    # ---- the camera (DepthCell), this wrapper's own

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

    def cloud_and_view(self, target: int | None = 200) -> tuple[Cloud, DepthImage]:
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
        if len(self._captured) > CAPTURES_KEPT:
            for k in list(self._captured)[: CAPTURES_KEPT // 2]:
                del self._captured[k]

    @property
    def stream_images(self) -> bool:
        """Whether the camera's pipeline passes each frame's colour image back too (at most
        ``app.stream.MAX_IMAGE_WIDTH`` wide); off by default, as it costs the loop to read."""
        return self.camera.image_step > 0

    @stream_images.setter
    def stream_images(self, on: bool) -> None:
        self.camera.image_step = image_step(self.camera.camera.width) if on else 0

    def last_image(self) -> CameraImage | None:
        """The colour image of the last cloud (``app.cell.ImageCell``): whole when it was rendered
        in this process, smaller when it came through the pipeline (:attr:`stream_images`),
        None when it came through the pipeline without one."""
        rgb = self.camera.image
        return None if rgb is None else CameraImage(rgb, self._camera_to_world)

    def captured(self, cell_time: float) -> float | None:
        return self._captured.get(cell_time)

    def close(self) -> None:
        """Stop the camera and close the cell (``app.cell.ClosableCell``)."""
        self.camera.close()
        self.cell.close()

    # ---- the cell's (Cell)

    @property
    def arms(self) -> tuple[Arm, ...]:
        return self.cell.arms

    @property
    def time(self) -> float:
        return self.cell.time

    def reset(self, seed: int = 0, shape: str = "random") -> None:
        self.cell.reset(seed, shape)

    def step(self, seconds: float) -> None:
        self.cell.step(seconds)

    def pose(self, arm: Arm) -> Pose:
        return self.cell.pose(arm)

    def joints(self, arm: Arm) -> JointState:
        return self.cell.joints(arm)

    def follow(self, arm: Arm, position: npt.ArrayLike, rotation: npt.ArrayLike) -> bool:
        return self.cell.follow(arm, position, rotation)

    def execute(self, trajectories: Trajectories, *args: Any, **options: Any) -> Outcome:
        """``Cell.execute`` on the mirrored cell, with its parameters."""
        return self.cell.execute(trajectories, *args, **options)

    def close_gripper(self, arm: Arm) -> bool:
        return self.cell.close_gripper(arm)

    def open_gripper(self, arm: Arm) -> None:
        self.cell.open_gripper(arm)

    def holding(self, arm: Arm) -> bool:
        return self.cell.holding(arm)

    def ground_truth(self) -> npt.NDArray[np.float64]:
        return self.cell.ground_truth()

    # ---- the cell's optional capabilities

    def grasp_pose(self, arm: Arm) -> Pose | None:
        """``app.cell.GraspCell``."""
        return self.cell.grasp_pose(arm)

    def tracking_hints(self) -> TrackingHints:
        """``app.cell.HintedCell``."""
        return self.cell.tracking_hints()

    def kinematics(self, arm: Arm) -> PandaKinematics:
        """``app.cell.KinematicCell``."""
        return self.cell.kinematics(arm)

    def check(self, arm: Arm, waypoints: Sequence[Waypoint]) -> tuple[int | None, str]:
        """``app.cell.CheckingCell``."""
        return self.cell.check(arm, list(waypoints))

    def plan_motion(
        self, trajectories: Trajectories, syncs: Sequence[Sync] = (), check: bool = False
    ) -> Motion:
        """``app.cell.LimitedCell``."""
        return self.cell.plan_motion(trajectories, syncs, check)

    def check_motion(self, trajectories: Trajectories, syncs: Sequence[Sync] = ()) -> Refusal | None:
        """``app.cell.LimitedCell``."""
        return self.cell.check_motion(trajectories, syncs)

    def rest_pose(self, arm: Arm) -> Pose:
        """``app.cell.RestingCell``."""
        return self.cell.rest_pose(arm)

    def park(self, arms: Sequence[Arm]) -> None:
        """``app.cell.RestingCell``."""
        self.cell.park(arms)

    def parked(self, arm: Arm) -> bool:
        """``app.cell.RestingCell``."""
        return self.cell.parked(arm)

    @property
    def table(self) -> Table:
        """``app.cell.TableCell``."""
        return self.cell.table
