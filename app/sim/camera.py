"""A Kinect-like RGB-D camera looking down at the table, rendered by pybullet's tiny renderer.

The camera model (intrinsics, extrinsics, noise) is plain data; :func:`render` renders one
frame in a pybullet client and :func:`rope_cloud` turns it into a world-frame rope cloud through
``ropecpd.perception``. ``app.sim.mirror`` renders the same image faster.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import numpy.typing as npt
import pybullet as pb

from ropecpd import perception
from ropecpd.tracker import DepthImage

FloatArray = npt.NDArray[np.float64]


@dataclass(frozen=True)
class CameraModel:
    """Pinhole RGB-D camera.

    width, height: pixels. fov_y: vertical field of view, degrees (Kinect v1: 43 x 57 degrees).
    eye, target, up: placement in the world frame, metres (up: the image's upward direction).
    near, far: clipping planes, metres.
    noise_a, noise_b: depth noise sigma(z) = a + b (z - 0.4)^2 metres (Nguyen et al. 2012 for
    the Kinect), applied per pixel along the optical axis.
    fps: frames per second (the Kinect's, and most RGB-D cameras' default, 30): a console does
    not take frames faster than the camera would give them.
    """

    width: int = 320
    height: int = 240
    fov_y: float = 43.0
    eye: tuple[float, float, float] = (0.0, -0.05, 1.15)
    target: tuple[float, float, float] = (0.0, 0.0, 0.0)
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    near: float = 0.1
    far: float = 3.0
    noise_a: float = 0.0012
    noise_b: float = 0.0019
    fps: float = 30.0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.fps) and self.fps > 0):
            raise ValueError(f"a camera's fps must be a positive number, got {self.fps}")

    @property
    def fy(self) -> float:
        """Focal length, pixels (square pixels, so fx == fy)."""
        return 0.5 * self.height / np.tan(np.deg2rad(self.fov_y) / 2.0)

    @property
    def fx(self) -> float:
        return self.fy

    @property
    def cx(self) -> float:
        """Principal point column, pixels: where pybullet's tiny renderer puts the optical axis
        (it samples column u at normalised x = 2 u / W - 1, so the axis falls on column W / 2)."""
        return 0.5 * self.width

    @property
    def cy(self) -> float:
        """Principal point row, pixels (the renderer samples row v at normalised
        y = 1 - 2 (v + 1) / H: the axis falls on row H / 2 - 1)."""
        return 0.5 * self.height - 1.0

    def view_matrix(self) -> list[float]:
        """pybullet's column-major 4x4 view matrix (world to OpenGL camera)."""
        return list(pb.computeViewMatrix(self.eye, self.target, self.up))

    def projection_matrix(self) -> list[float]:
        return list(pb.computeProjectionMatrixFOV(self.fov_y, self.width / self.height, self.near, self.far))

    def camera_to_world(self) -> FloatArray:
        """(4, 4) extrinsics: optical frame (x right, y down, z forward) to world."""
        view = np.asarray(self.view_matrix(), dtype=np.float64).reshape(4, 4, order="F")
        gl_to_world = np.linalg.inv(view)
        optical_to_gl = np.diag([1.0, -1.0, -1.0, 1.0])
        return gl_to_world @ optical_to_gl

    def depth_view(self, depth: npt.ArrayLike, step: int = 1) -> DepthImage:
        """A (H, W) metric depth image of this camera, with its intrinsics and extrinsics, as
        ``ropecpd.Tracker.update(..., visible=...)`` takes it. step: ``depth`` holds every
        step-th pixel of every step-th row (``full[::step, ::step]``), intrinsics scaled to match."""
        if isinstance(step, bool) or int(step) != step or step < 1:
            raise ValueError(f"step must be an integer >= 1, got {step!r}")
        step = int(step)
        d = np.asarray(depth, dtype=np.float64)
        shape = (-(-self.height // step), -(-self.width // step))
        if d.shape != shape:
            raise ValueError(f"depth must have shape {shape} (every {step}th pixel), got {d.shape}")
        # pixel (v, u) of the subsampled image is pixel (step v, step u) of the full one
        return DepthImage(
            d, self.fx / step, self.fy / step, self.cx / step, self.cy / step, self.camera_to_world()
        )


@dataclass(frozen=True)
class RopeColour:
    """HSV box that selects the red rope (hue wraps through 0 degrees)."""

    hue: tuple[float, float] = (340.0, 20.0)
    saturation: tuple[float, float] = (0.5, 1.0)
    value: tuple[float, float] = (0.15, 1.0)

    def may_show(self, rgba: tuple[float, ...] | npt.ArrayLike) -> bool:
        """Whether a surface of this base colour (RGBA in [0, 1]) can show inside the box once
        shaded: the tiny renderer scales a colour by an intensity of 0.6 to 1 (hue and saturation
        kept, up to rounding, hence 10 degrees and 0.1 of margin here)."""
        c = np.asarray(rgba, dtype=np.float64)[:3]
        hue, sat, val = perception.rgb_to_hsv(c)
        lo, hi = self.hue
        dist = lambda a, b: min(abs(a - b) % 360.0, 360.0 - abs(a - b) % 360.0)  # noqa: E731
        in_hue = (lo <= hue <= hi) if lo <= hi else (hue >= lo or hue <= hi)
        in_hue = in_hue or min(dist(hue, lo), dist(hue, hi)) <= 10.0
        in_sat = self.saturation[0] - 0.1 <= sat <= self.saturation[1] + 0.1 or val == 0.0
        return bool(in_hue and in_sat and val >= self.value[0] - 0.05)


def render(camera: CameraModel, client: int) -> tuple[npt.NDArray[np.uint8], FloatArray]:
    """Render one frame: (H, W, 3) uint8 RGB and (H, W) metric depth, metres, noise-free."""
    _, _, rgba, depth_buffer, _ = pb.getCameraImage(
        camera.width,
        camera.height,
        camera.view_matrix(),
        camera.projection_matrix(),
        renderer=pb.ER_TINY_RENDERER,
        flags=pb.ER_NO_SEGMENTATION_MASK,
        shadow=0,
        physicsClientId=client,
    )
    rgb = np.asarray(rgba, dtype=np.uint8).reshape(camera.height, camera.width, 4)[..., :3]
    buf = np.asarray(depth_buffer, dtype=np.float64).reshape(camera.height, camera.width)
    return rgb, perception.depth_buffer_to_metric(buf, camera.near, camera.far)


def rope_cloud(
    camera: CameraModel,
    rgb: npt.NDArray[np.uint8],
    depth: FloatArray,
    rng: np.random.Generator | None,
    *,
    colour: RopeColour = RopeColour(),
    target: int | None = 200,
    window: tuple[int, int] = (0, 0),
) -> tuple[FloatArray, npt.NDArray[np.uint8] | None]:
    """Segment the rope by colour, add depth noise, back-project, go to the world, downsample.

    Args:
        camera: the camera that took the frame.
        rgb: (H, W, 3) uint8 colour image. depth: (H, W) metric depth, metres.
        rng: source of depth noise; None for a noise-free cloud.
        colour: the HSV box of the rope.
        target: points to downsample to with a voxel grid (None: keep every rope pixel).
        window: (u0, v0) when rgb and depth are a window of the image starting at column u0,
            row v0 (the principal point moves by as much).

    Returns:
        (M, 3) float64 world points, metres, and their (M, 3) uint8 colours.
    """
    mask = perception.hsv_mask(rgb, colour.hue, colour.saturation, colour.value)
    mask &= depth < camera.far * 0.999
    d = np.where(mask, depth, np.nan)
    if rng is not None:
        z = d[mask]
        d[mask] = z + rng.standard_normal(z.shape) * (camera.noise_a + camera.noise_b * (z - 0.4) ** 2)
    u0, v0 = window
    points, colours = perception.depth_to_points(
        d, camera.fx, camera.fy, camera.cx - u0, camera.cy - v0, rgb=rgb
    )
    world = perception.transform_points(points, camera.camera_to_world())
    if target is None or world.shape[0] <= target:
        return world, colours
    down, down_colours, _ = perception.voxel_downsample_to_count(world, target, colours=colours)
    return down, down_colours
