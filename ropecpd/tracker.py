"""Rope tracking: the paper's state estimator (Section IV-A, Fig. 3) with the fixes tracking needs.

Each frame registers the previous estimate X_{t-1} (N, 3) to the new cloud Y_t (M, 3) by nonrigid
CPD (eqs. 1-10) and takes X_bar as X_t. Beyond the paper:

* **Frame-sized sigma^2.** EM starts from sigma0^2 = ``sigma2_scale`` * mean_m d_m^2 / D, d_m the
  distance of each cloud point to its nearest predicted node (the share ``mu`` farthest points
  left out), instead of the all-pairs default, which is of the order of the rope's size and pulls
  the end nodes inward (about 2.4 cm on a 1 m rope).
* **Local structure (LLE, as in CDCPD).** Each node is written as a weighted combination of its
  chain neighbours in X_{t-1} (weights L, rows summing to 1); the M-step adds
  (gamma / 2) |(I - L) X_bar|^2 to -Q~ of eq. (9), so nodes that see no points (occlusion) keep
  the local shape of the previous frame:
  (diag(P1) G + lam sigma2 I + gamma sigma2 M G) W = P Y - diag(P1) X - gamma sigma2 M X,
  M = (I - L)^T (I - L).
* **Rest length, ends from the cloud.** After EM the chain is laid out at its rest length along
  the fitted polyline, both ends moved equally, unless the cloud shows rope beyond an end: a rope
  sliding along itself (5-10 cm a frame at 10 Hz) moves only its end nodes' data, which EM at a
  small sigma^2 does not follow; the chain is then shifted along itself to cover the cloud's
  ends (:func:`cloud_span`).
* **Inextensibility.** After EM the chain is projected onto |x_{i+1} - x_i| = l_i (the rest
  spacing), by Gauss-Newton on the constraints with weights 1 / (P1_n + p0): nodes that saw points
  move least, occluded ones take up the correction.
* **Seen half of the surface.** A camera sees only the half of the rope facing it; the visible
  points' centroid lies ``view_offset`` * ``radius`` towards the camera from the centreline (pi / 4
  for a depth camera, whose samples are uniform across the rope's projected width). With
  ``camera`` and ``radius`` given, the mixture is centred on nodes shifted towards the camera by
  that much (perpendicular to the rope), and the estimate is the unshifted centreline.
* **What the camera cannot see (optional).** Given the depth image the cloud came from
  (:class:`DepthImage`) or per-node weights, nodes of the prediction with something in front of
  them (an arm) get no share of the mixture, as CDCPD's visibility prior does: they take no
  points of the seen rope. A hidden end stays where it was unless the seen rope drags it
  (:func:`follow_hidden_ends`), so does a hidden stretch between seen ones (an arm over a loop:
  :func:`follow_hidden_middles`) instead of following the kernel's fit of the seen parts, and a held node's
  free side whose end is seen is counted from that end (:func:`anchored_resample`).
* **Through its own crossings.** Where two strands come close, the kernel is over the rest
  arclength along the rope instead of the distance in space (TrackDLO's geodesic distances), so
  strands that pass over each other do not move as one; after the layout each crossing keeps
  the order it was first seen with and its upper strand two radii above the lower one
  (:mod:`ropecpd.self_crossings`: strands pass over one another, never through).
* **Fit quality and loss of track.** Each frame reports sigma^2, the share of points explained
  (Np / M), the share of nodes that saw points, and a flag with its reason when the fit is poor;
  after ``lost_after`` poor frames in a row the tracker is lost and, with ``reinitialize``, finds
  the rope again from the cloud (:func:`ropecpd.initialize.find_chain`).

Working coordinates are centred on the previous estimate and scaled by the rope's rest length, so
``beta`` is a fraction of the rope length (a 1 m rope: metres) and lam, gamma are unit-free.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np
import scipy.linalg
import scipy.linalg.lapack
import scipy.spatial.distance

from . import em
from .checks import finite_rows
from .cpd import register
from .fast import Float32EStep
from .fast import augmented as _augmented
from .initialize import ChainFit, _voxel_centroids, find_chain, mend_ends, resample_chain
from .perception import VIEW_POINTS, cross_section_spread, seen_camera, seen_radius
from .self_crossings import HeldCrossing, keep_over_under

__all__ = [
    "DepthImage",
    "FitQuality",
    "Tracker",
    "TrackerConfig",
    "project_inextensible",
    "lle_weights",
    "follow_hidden_ends",
    "follow_hidden_middles",
]


CROSSING = {"kernel": "auto", "over_under": True}
"""The settings that carry the tracker through the rope's own crossings, the defaults since they
were measured beside the plain tracker in one run: on bench/track_crossing.py's six Fig. 8
shapes, 0.15-0.69 cm mean error against 0.5-4.7 cm, and the strand on top right at 98-100 % of
crossing-frames; on bench/track_real.py --crossing (DEFORM, 3 clips a rope) the same errors to
0.01 cm at 0.1-1 ms more a frame (5.3-8.4x pycpd); ``ropecpd repeat`` z_shape 20/20 and loop 10/10 on
seeds from 14000. ``PLAIN`` turns them off."""

PLAIN = {"kernel": "euclidean", "over_under": False}
"""The tracker without its handling of self-crossings (``Tracker(50, **PLAIN)``): the Euclidean
kernel of eq. (8) every frame, crossings not held."""


@dataclass(frozen=True)
class TrackerConfig:
    """What never changes while tracking one rope. Lengths in metres unless said otherwise.

    n_nodes: nodes of the chain. beta: kernel width of eq. (8), as a fraction of the rope length.
    lam: smoothness weight lambda of eqs. (7), (9). mu: uniform (outlier) weight of eq. (3).
    gamma: weight of the local-structure (LLE) term; 0 is plain CPD. lle_k: chain neighbours on
        each side used by LLE.
    max_iter, tol: EM iterations per frame; stop once no node moved across the rope (the part of
        its step normal to the chain's tangent) by more than tol rope lengths in an iteration:
        sliding along the rope is undone by the layout afterwards. floor_iter: or after this many
        iterations at sigma2_min (what is left then is sliding along the rope, which the layout
        at the rest length undoes).
    sigma2_scale: sigma0^2 = sigma2_scale * (trimmed mean squared cloud-to-node distance) / 3.
    anneal: each EM iteration may lower sigma^2 to at most this share of its value (1: plain EM).
    keep_length: after EM, move the two ends along their tangents by the same amount so that the
        chain has its rest length, then space the nodes evenly (removes the inward pull of CPD's
        end nodes, which see points on one side only); respace is then implied.
    cover_cloud: with keep_length, where the cloud shows rope beyond an end of the fitted chain
        (the rope slid along itself faster than EM's end nodes followed), shift the rest-length
        chain along itself until it covers the cloud's ends (:func:`cloud_span`).
    end_inset: how far the rope goes on past each end node, as a share of the node spacing (the
        rest length runs from end node to end node), where the chain is placed against the
        cloud's ends: ``cover_cloud`` covers them from that far inside, and a held rope's free
        side laid out from a visible end that falls short of the chain (:func:`_free_side`) puts
        its end node that far inside it; ``initialize`` puts the end nodes that far inside the
        rope's ends it finds. 0 (default): the end nodes are the rope's ends, as nodes fitted
        end to end through markers are. 0.5: each node is the centre of one of n_nodes equal
        pieces of the rope (a chain of n_nodes capsules, nodes at their centres), so the rope
        goes on half a spacing past its end nodes.
    sigma2_min: floor of sigma^2 during EM, m^2 (default: (radius / 2)^2; without a radius, how far
        the cloud spreads across the fitted chain, :func:`ropecpd.perception.cross_section_spread`,
        read off the first frames, ``LEARN_FRAMES``, the very first against the estimate it
        starts from).
    respace: resample the result at equal arclength along its own polyline after EM (CPD leaves
        sliding along the rope unconstrained; this keeps nodes at fixed arclength fractions).
    inextensible, max_stretch: project the result onto segments no longer than max_stretch times
        the rest spacing after EM (None: exactly the rest spacing).
    predict: constant-velocity prediction, X_pred = X_t + predict * (X_t - X_{t-1}); 0 is off.
    radius: rope radius; camera: (3,) camera centre in the cloud's frame; with both, the seen-half
        bias is removed (``view_offset`` * radius). Told the camera but not the radius, the
        tracker reads the radius off the first frames' clouds (:func:`ropecpd.perception.seen_radius`,
        the median over ``LEARN_FRAMES`` well-fitted frames) and uses it from then on, for the
        bias as for everything else that needs it. view_offset: pi / 4 for depth cameras.
    find_camera: not told the camera, find where it is from how the first ``VIEW_FRAMES``
        well-fitted frames' clouds lie on the tube (:func:`ropecpd.perception.seen_camera`: the
        middle of the seen half lies nearest the camera, its sides farther off), and from then on
        track as if told it (the seen-half bias removed, the radius read off the clouds); where
        those frames do not say (a thin rope under coarse voxels), the next ``VIEW_FRAMES`` are
        tried, ``CAMERA_TRIES`` times in all; found on a rope too straight to say where along it
        the camera looks from, it is put square to the rope and looked for again while tries
        remain. A camera is taken only once two runs in a row agree (``CAMERA_AGREE``). The
        camera found is :attr:`Tracker.camera`; it removes the bias and reads the radius, but
        which strand is on top at a crossing is still read from above (+z) unless told.
    occlusion_margin: with a :class:`DepthImage` given to ``update``, a predicted node with a
        surface more than this in front of it (metres along the optical axis) starts to count as
        hidden, and with twice this as hidden (default: 3 radius, or 2 cm without a radius).
    target_points: clouds larger than 1.25 times this are voxel-downsampled to about this many
        points (the voxel size adapts from frame to frame); 0 keeps every point.
    min_points: fewer finite points than this make a frame unusable (the estimate is held).
    min_explained: a fit explaining less than this share of the points is poor.
    max_sigma: a final sigma above this is poor (default: the node spacing).
    max_jump: a cloud whose median distance to the prediction exceeds this is not the rope
        (default: half the rope length; a rope whipped at 10 Hz moves a quarter of its length).
    lost_after: poor frames in a row after which the track is lost.
    reinitialize: when lost, find the rope again in the next usable cloud.
    kernel: the M-step's kernel G: "euclidean" (eq. 8 over the nodes' distances in space),
        "geodesic" (over their rest arclength along the rope, width ``GEODESIC_SHARE`` beta), or
        "auto" (default): geodesic in the frames where two strands come close (a kernel width
        apart along the rope, within beta / 3 in space), which the Euclidean kernel would move
        as one; Euclidean otherwise (so for a rope that never comes close to itself, eq. 8).
    over_under: keep each crossing of the rope with itself in the order it was first seen with
        and its upper strand two radii above the lower one (:mod:`ropecpd.self_crossings`; seen
        from ``camera``, else from above, +z of the clouds' z-up world frame). Needs a radius:
        told, read off the clouds, or without a camera 3 sqrt of their spread across the rope.
        On by default (``CROSSING``; ``PLAIN`` turns it and the kernel off).
    """

    n_nodes: int = 50
    beta: float = 0.3
    lam: float = 100.0
    mu: float = 0.1
    gamma: float = 0.0
    lle_k: int = 2
    max_iter: int = 15
    tol: float = 1e-3
    sigma2_scale: float = 6.0
    sigma2_min: float | None = None
    anneal: float = 0.2
    floor_iter: int = 2
    respace: bool = True
    keep_length: bool = True
    cover_cloud: bool = True
    end_inset: float = 0.0
    inextensible: bool = False
    max_stretch: float | None = 1.02
    predict: float = 0.0
    radius: float | None = None
    camera: tuple[float, float, float] | None = None
    find_camera: bool = True
    view_offset: float = math.pi / 4
    occlusion_margin: float | None = None
    target_points: int = 600
    min_points: int = 10
    min_explained: float = 0.5
    max_sigma: float | None = None
    max_jump: float | None = None
    lost_after: int = 3
    reinitialize: bool = True
    kernel: str = "auto"
    over_under: bool = True

    def __post_init__(self) -> None:
        if int(self.n_nodes) != self.n_nodes or self.n_nodes < 3:
            raise ValueError(f"n_nodes must be an integer >= 3, got {self.n_nodes!r}")
        for name in ("beta", "sigma2_scale"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        for name in ("lam", "gamma", "predict", "view_offset", "end_inset"):
            v = getattr(self, name)
            if not (np.isfinite(v) and v >= 0):
                raise ValueError(f"{name} must be a finite number >= 0, got {v!r}")
        if not 0.0 <= self.mu < 1.0:
            raise ValueError(f"mu must lie in [0, 1), got {self.mu!r}")
        if self.occlusion_margin is not None and not (
            np.isfinite(self.occlusion_margin) and self.occlusion_margin > 0
        ):
            raise ValueError(f"occlusion_margin must be a finite number > 0, got {self.occlusion_margin!r}")
        if self.radius is not None and not (np.isfinite(self.radius) and self.radius > 0):
            raise ValueError(f"radius must be a finite number > 0, got {self.radius!r}")
        if self.camera is not None:
            c = np.asarray(self.camera, dtype=float)
            if c.shape != (3,) or not np.isfinite(c).all():
                raise ValueError(f"camera must be a finite (3,) position, got {self.camera!r}")
        if not (np.isfinite(self.anneal) and 0.0 < self.anneal <= 1.0):
            raise ValueError(f"anneal must lie in (0, 1], got {self.anneal!r}")
        if int(self.target_points) != self.target_points or self.target_points < 0:
            raise ValueError(f"target_points must be an integer >= 0, got {self.target_points!r}")
        if self.kernel not in ("auto", "euclidean", "geodesic"):
            raise ValueError(f"kernel must be 'auto', 'euclidean' or 'geodesic', got {self.kernel!r}")
        if int(self.max_iter) < 1 or int(self.lle_k) < 1 or int(self.lost_after) < 1:
            raise ValueError("max_iter, lle_k and lost_after must be >= 1")


LEARN_FRAMES = 5
"""Well-fitted frames from which a tracker not told the rope's radius reads it off the clouds
(with a camera) or takes how far they spread across the rope as its sigma^2 floor (without):
the median over these, from the first frames on (the first one read against the estimate the
tracker starts from, before it is fitted)."""

VIEW_FRAMES = 5
"""Well-fitted frames in each run a tracker not told the camera finds it from. Three (the camera
found from the sixth frame on) gave 0.02-0.04 cm less on bench/track_real.py's rows of seed 11
but 0.49 cm against 0.34 on track_crossing's circle: two runs of three frames agreed on the wrong
side of a thick rope under voxels about its radius."""

CAMERA_TRIES = 6
"""Runs of ``VIEW_FRAMES`` well-fitted frames a tracker not told the camera looks for it in
(``TrackerConfig.find_camera``) before it tracks on without one."""

CAMERA_AGREE = 20.0
"""Degrees: a camera found is taken only once two runs of ``VIEW_FRAMES`` frames in a row find it
this close (as seen from the rope). One run can be led astray: a thick rope under voxels about
its radius lies on the voxel grid, whose rows the cross-section's shape can follow; the grid
stays where it is as the rope moves, the camera's side of the rope moves with the rope."""


def _angle_between(a: np.ndarray, b: np.ndarray) -> float:
    """Degrees between two vectors."""
    c = float(a @ b) / max(float(np.linalg.norm(a) * np.linalg.norm(b)), 1e-12)
    return math.degrees(math.acos(min(1.0, max(-1.0, c))))


LENGTH_FRAMES = 3
"""Frames after :meth:`Tracker.initialize` on a rope crossing itself (``ChainFit.crossed``) in
which the rest length grows to the rope the cloud shows past the chain's ends
(:func:`cloud_span`): the length found there falls short (an end lying on the other strand is
cut off, the spline cuts tight lobes short), and a rest length fixed short pulls the chain off
the rope. Only ever lengthened: a rope end the camera does not see is no evidence of a shorter
rope. Not after an initialize through the tree's longest path, whose length holds (on
bench/track_real.py's DEFORM clouds growing it there made ours_init 0.39 -> 0.58 cm on DLO3).
Three frames, not five: of bench/track_crossing.py's 18 init rows (circle, half knot, knot;
seeds 0-2; no hints and told) 15 were as good or better, the knot's seed 0 0.94 -> 0.75 cm (no
hints; a chain found a little slid along the rope grew 2 % past the rope's length in five), and
3 worse (half knot seed 0 0.82 -> 0.89 and told 0.74 -> 0.77, seed 1 told 5.88 -> 6.31)."""

OCCLUSION_RADII = 3.0
"""Default ``occlusion_margin``, in rope radii: a node counts as seen until a surface lies more
than three radii in front of it, so depth noise and a node a little off its strand's axis do not
hide it. Seen from above, a node on the lower strand of a crossing has the upper strand's surface
about three radii in front (its axis two radii up, its surface one more), so it still counts as
seen. 1.5 radii, which would hide it, was tried on the knot: 70/80 tied against 69/80 on four
blocks of 20 in the same session, the cell's tracking the same (``bench/track_cell.py``, knot
37000-37003: 1.36 cm mean, 16 % of frames with a node over 5 cm off, either way)."""

REFIT_BETA = 1.0
"""Kernel width of :meth:`Tracker.refit`'s registration, in units of the cloud's RMS radius (the
paper's normalisation): half the width of ``ropecpd.register``'s default, so that one stretch of
a rope curled into a knot can move without the strands beside it."""

LENGTH_STEP = 0.1
"""At most this share of the rest length is added in one frame (a few outlier points past an
end do not stretch the rope at once)."""


@dataclass(frozen=True)
class FitQuality:
    """How well one frame's estimate fits its cloud.

    sigma2: final sigma^2, m^2. explained: Np / M, the share of cloud points not taken as
    outliers. visible: share of nodes with posterior mass P1 >= 0.5 point. iterations: EM
    iterations run. points: cloud points used (after dropping non-finite rows and downsampling);
    dropped: non-finite rows dropped. stretch: length of the EM result over the rest length
    (before the inextensibility projection). ok: the fit passed every check; lost: the tracker
    has lost the rope (the nodes are the last good estimate, held); reason: why not ok, else "".
    """

    sigma2: float
    explained: float
    visible: float
    iterations: int
    points: int
    dropped: int
    stretch: float
    ok: bool
    lost: bool
    reason: str = ""

    @staticmethod
    def unusable(*, points: int, dropped: int, lost: bool, reason: str) -> FitQuality:
        """The quality of a frame that was not registered (the estimate is held)."""
        return FitQuality(
            sigma2=math.nan,
            explained=0.0,
            visible=0.0,
            iterations=0,
            points=points,
            dropped=dropped,
            stretch=1.0,
            ok=False,
            lost=lost,
            reason=reason,
        )


@dataclass(frozen=True, eq=False)
class DepthImage:
    """A depth camera's frame, to tell which nodes something hides from the camera.

    depth: (H, W) metric depth along the optical axis, metres; NaN, inf and values <= 0 are
        pixels without a return. fx, fy, cx, cy: pinhole intrinsics, pixels (cx a column, cy a
        row), as :func:`ropecpd.perception.depth_to_points` takes them. camera_to_world: (4, 4)
        pose of the optical frame (x right, y down, z forward) in the frame of the clouds.
    """

    depth: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    camera_to_world: np.ndarray

    def __post_init__(self) -> None:
        d = np.asarray(self.depth, dtype=np.float64)
        if d.ndim != 2 or d.size == 0:
            raise ValueError(f"depth must be a non-empty (H, W) array, got shape {d.shape}")
        for name in ("fx", "fy"):
            v = float(getattr(self, name))
            if not (np.isfinite(v) and v > 0):
                raise ValueError(f"{name} must be a finite number > 0, got {v!r}")
        if not (np.isfinite(float(self.cx)) and np.isfinite(float(self.cy))):
            raise ValueError("cx and cy must be finite")
        T = np.asarray(self.camera_to_world, dtype=np.float64)
        if T.shape != (4, 4) or not np.isfinite(T).all():
            raise ValueError(f"camera_to_world must be a finite (4, 4) matrix, got shape {T.shape}")
        R = T[:3, :3]
        if not np.allclose(R.T @ R, np.eye(3), atol=1e-6):
            raise ValueError("camera_to_world must be a rigid transform (orthonormal rotation)")
        object.__setattr__(self, "depth", d)
        object.__setattr__(self, "camera_to_world", T)

    def occlusion(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """For points (K, 3) in the clouds' frame: how far (metres, along the optical axis) the
        depth image shows a surface in front of each, 0 where it shows none (the pixel is deeper
        or has no return), and whether each projects into the image in front of the camera."""
        P = np.asarray(points, dtype=np.float64)
        T = self.camera_to_world
        C = (P - T[:3, 3]) @ T[:3, :3]  # world -> optical frame
        z = C[:, 2]
        H, W = self.depth.shape
        ok = z > 1e-9
        zs = np.where(ok, z, 1.0)
        u = np.rint(C[:, 0] / zs * self.fx + self.cx)
        v = np.rint(C[:, 1] / zs * self.fy + self.cy)
        ok &= (u >= 0) & (u < W) & (v >= 0) & (v < H)
        d = self.depth[np.where(ok, v, 0).astype(np.intp), np.where(ok, u, 0).astype(np.intp)]
        front = np.where(ok & np.isfinite(d) & (d > 0), z - d, 0.0)
        return np.maximum(front, 0.0), ok

    def visibility(self, points: np.ndarray, margin: float) -> np.ndarray:
        """(K,) in [0, 1]: 1 for points with nothing more than ``margin`` in front of them, 0 for
        points with a surface 2 ``margin`` or more in front, or outside the image; linear between.
        The margin takes in the rope's own near surface (its radius), depth noise and the error
        of the points themselves."""
        if not (np.isfinite(margin) and margin > 0):
            raise ValueError(f"margin must be a finite number > 0, got {margin!r}")
        front, inside = self.occlusion(points)
        return np.where(inside, np.clip(2.0 - front / margin, 0.0, 1.0), 0.0)


@dataclass
class _State:
    nodes: np.ndarray  # (N, 3) current estimate, metres
    previous: np.ndarray  # (N, 3) estimate one frame earlier (for the prediction)
    rest: np.ndarray  # (N - 1,) rest segment lengths, metres
    sigma2: float = math.nan
    bad: int = 0
    lost: bool = False
    quality: FitQuality | None = None
    voxel: float | None = None  # voxel size of the last downsampling, metres
    held: list[HeldCrossing] = field(default_factory=list)  # crossings and their order, held
    past_ends_misses: int = (
        0  # frames in a row in which the quick past-the-ends test did not spare cloud_span
    )
    length_frames: int = 0  # frames left in which the rest length may grow (LENGTH_FRAMES)
    good: np.ndarray | None = None  # (N, 3) the estimate of the last well-fitted frame


# --------------------------------------------------------------------------------------------
# Building blocks


def lle_weights(X: np.ndarray, k: int = 2, reg: float = 1e-3) -> np.ndarray:
    """(N, N) LLE weights: row n reconstructs x_n from its chain neighbours n-k..n+k (rows sum to 1).

    Solves min |x_n - sum_j w_j x_j|^2 subject to sum_j w_j = 1 with the local Gram matrix
    regularised by reg * trace (Roweis & Saul 2000), batched over nodes.
    """
    N = len(X)
    offs = np.array([o for o in range(-k, k + 1) if o != 0])
    idx = np.arange(N)[:, None] + offs[None, :]
    # at the ends, mirror into the chain so every node has 2k distinct neighbours
    idx = np.where(idx < 0, -idx + k, idx)
    idx = np.where(idx >= N, 2 * (N - 1) - idx - k, idx)
    idx = np.clip(idx, 0, N - 1)
    Z = X[idx] - X[:, None, :]  # (N, 2k, 3)
    C = Z @ Z.transpose(0, 2, 1)  # (N, 2k, 2k)
    tr = np.trace(C, axis1=1, axis2=2)
    C += (reg * np.maximum(tr, 1e-12))[:, None, None] * np.eye(len(offs))
    w = np.linalg.solve(C, np.ones((N, len(offs), 1)))[..., 0]
    w /= w.sum(axis=1, keepdims=True)
    Lm = np.zeros((N, N))
    np.add.at(Lm, (np.repeat(np.arange(N), len(offs)), idx.ravel()), w.ravel())
    return Lm


def project_inextensible(
    X: np.ndarray,
    rest: np.ndarray,
    inv_mass: np.ndarray | None = None,
    iterations: int = 6,
    max_stretch: float | None = None,
) -> np.ndarray:
    """Nearest chain (in the inv_mass-weighted norm) to X (N, D) with |x_{i+1} - x_i| = rest_i.

    With ``max_stretch`` the constraints are one-sided, |x_{i+1} - x_i| <= max_stretch * rest_i
    (segments may shorten, as a rope's chord does where it bends). Gauss-Newton on the active
    constraints C_i = |x_{i+1} - x_i| - limit_i: each step solves the tridiagonal system
    (J M^-1 J^T) dlam = -C and moves x by M^-1 J^T dlam.
    """
    X = np.array(X, dtype=float)
    N = len(X)
    w = np.ones(N) if inv_mass is None else np.asarray(inv_mass, dtype=float)
    limit = rest if max_stretch is None else rest * max_stretch
    for _ in range(iterations):
        d = X[1:] - X[:-1]
        n = np.linalg.norm(d, axis=1)
        C = n - limit
        active = np.ones(N - 1, bool) if max_stretch is None else C > 0
        C = np.where(active, C, 0.0)
        if np.max(np.abs(C)) <= 1e-9 * max(float(rest.mean()), 1e-12):
            break
        u = d / np.maximum(n, 1e-12)[:, None]
        ab = np.zeros((3, N - 1))
        ab[1] = np.where(active, w[:-1] + w[1:], 1.0)
        off = -w[1:-1] * np.einsum("sd,sd->s", u[:-1], u[1:]) * (active[:-1] & active[1:])
        ab[0, 1:] = off
        ab[2, :-1] = off
        lam = scipy.linalg.solve_banded((1, 1), ab, -C, check_finite=False)
        g = lam[:, None] * u  # force on x_{i+1}, minus force on x_i
        dx = np.zeros_like(X)
        dx[1:] += g
        dx[:-1] -= g
        X += w[:, None] * dx
    return X


def resample_to_length(X: np.ndarray, n: int, length: float) -> np.ndarray:
    """(n, D) nodes at equal arclength along the polyline X, its ends moved along their tangents by
    the same amount so that the chain is ``length`` long (extended, or trimmed when longer).
    """
    d = X[1:] - X[:-1]
    Lf = float(np.sqrt(np.einsum("sd,sd->s", d, d)).sum())
    ext = max(0.5 * (length - Lf), -0.25 * Lf)
    return resample_span(X, n, -ext, Lf + 2.0 * ext)


def resample_span(X: np.ndarray, n: int, start: float, length: float, arc: tuple | None = None) -> np.ndarray:
    """(n, D) nodes at arclength start, ..., start + length (evenly) along the polyline X (K, D),
    measured from X[0]; before X[0] and past X[-1] the polyline goes on along its end tangents.
    arc: X's :func:`_arclength`, when the caller has it.
    """
    s = (_arclength(X) if arc is None else arc)[2]
    Lf = float(s[-1])
    if Lf <= 0:
        return np.repeat(X[:1], n, axis=0)
    q = np.arange(n, dtype=np.float64)
    q *= length / (n - 1) if n > 1 else 0.0
    q += start
    # the polyline with its end tangents drawn out past every q: then all is interpolation
    k = min(2, len(X) - 1)
    a, b, c, e = X[[0, k, -1 - k, -1]]
    t0, t1 = a - b, e - c
    far = abs(start) + abs(length) + Lf + 1.0
    Xe = np.concatenate(
        [
            (a + t0 * (far / max(math.sqrt(float(t0 @ t0)), 1e-12)))[None],
            X,
            (e + t1 * (far / max(math.sqrt(float(t1 @ t1)), 1e-12)))[None],
        ]
    )
    se = np.concatenate([[-far], s, [Lf + far]])
    out = np.empty((n, X.shape[1]))
    for i in range(X.shape[1]):
        out[:, i] = np.interp(q, se, Xe[:, i])
    return out


def _arclength(X: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Segments d (K - 1, D), their lengths (K - 1,) and the arclength s (K,) at each vertex of
    the polyline X (K, D), from X[0]."""
    d = X[1:] - X[:-1]
    seg = np.sqrt(np.einsum("sd,sd->s", d, d))
    s = np.empty(len(X))
    s[0] = 0.0
    np.cumsum(seg, out=s[1:])
    return d, seg, s


def cloud_span(
    X: np.ndarray,
    Y: np.ndarray,
    tube: float,
    gap: float,
    piece: float | None = None,
    lo: float = -math.inf,
    Ya: np.ndarray | None = None,
    arc: tuple | None = None,
):
    """Arclength interval (a, b) along the polyline X (N, D), from X[0], that the points Y (M, D)
    show rope on, or None when no piece of rope is seen.

    Each point takes the arclength of its projection on the tangent at its nearest node (past the
    ends: on the end tangents, so a cloud that reaches beyond the chain gives a < 0 or
    b > length). Points further than ``tube`` from that tangent line (plus a third of their
    distance past an end, where a bending rope leaves the tangent) are not on the rope. Sorted by
    arclength, the points split into pieces wherever two neighbours lie more than ``gap`` apart;
    (a, b) runs from the first to the last piece at least ``piece`` long (default 3 gaps), so
    outliers beyond an end count only if they line up with the rope, and occlusion gaps inside
    it do not matter. Points before arclength ``lo`` are left out. Ya: Y's :func:`_augmented`,
    and arc: X's :func:`_arclength`, when the caller has them.
    """
    piece = 3.0 * gap if piece is None else piece
    N = len(X)
    d, _, s = _arclength(X) if arc is None else arc
    T = np.concatenate([d[:1], d[1:] + d[:-1], d[-1:]])  # central differences, end segments
    T /= np.maximum(np.sqrt(np.einsum("nd,nd->n", T, T)), 1e-15)[:, None]
    j = _half_sq_distances(X, Y, Ya).argmax(axis=0)  # nearest node of each point
    V = Y - X[j]
    t = np.einsum("md,md->m", V, T[j])
    # within the tube, plus a third of the distance past an end (-t at node 0, t at node N - 1)
    lim = np.maximum(t * _END_SIGN[np.minimum(j, 1) + (j == N - 1)], 0.0)
    lim *= 1.0 / 3.0
    lim += tube
    lim *= lim
    lim += t * t
    u = s[j] + t
    u = u[np.einsum("md,md->m", V, V) <= lim]  # lateral^2 = |V|^2 - t^2 <= lim^2
    if lo > -math.inf:
        u = u[u >= lo]
    if len(u) < 2:
        return None
    u.sort()
    # pieces between gaps: bounds[k] is the first point of piece k
    bounds = np.concatenate([[0], ((u[1:] - u[:-1]) > gap).nonzero()[0] + 1, [len(u)]])
    good = ((u[bounds[1:] - 1] - u[bounds[:-1]]) >= piece).nonzero()[0]
    if not len(good):
        return None
    return float(u[bounds[good[0]]]), float(u[bounds[good[-1] + 1] - 1])


# sign of "past the end" along a node's tangent: -1 at the first node, 0 inside, +1 at the last
# (indexed by min(j, 1) + (j == N - 1): 0 for the first node, 1 inside, 2 for the last)
_END_SIGN = np.array([-1.0, 0.0, 1.0])


def _half_sq_distances(X: np.ndarray, Y: np.ndarray, Ya: np.ndarray | None = None) -> np.ndarray:
    """(N, M) float32 -|y_m - x_n|^2 / 2 for nodes X (N, D) and points Y (M, D) (Ya: Y's
    :func:`_augmented`, when the caller has it). One float32 product of augmented sets: its
    round-off, about 1e-7 (|x|^2 + |y|^2), is far below the node spacing squared in the centred
    working units the tracker uses, so the nearest node and its distance are those of float64."""
    N, D = X.shape
    Xa = np.empty((N, D + 2), dtype=np.float32)
    Xa[:, :D] = X
    Xa[:, D] = -0.5 * np.einsum("nd,nd->n", X, X)
    Xa[:, D + 1] = 1.0
    return Xa @ (_augmented(Y) if Ya is None else Ya)


def walk_polyline(X: np.ndarray, n: int, step: float) -> np.ndarray:
    """(n, D) points at arclength 0, step, ..., (n - 1) step along the polyline X from X[0];
    past its end the walk goes on along the last segment's direction."""
    return _at_arclength(X, step * np.arange(n))


def anchored_resample(
    X: np.ndarray,
    anchors: dict[int, np.ndarray],
    spacing: float,
    cloud: np.ndarray | None = None,
    tube: float | None = None,
    hidden: np.ndarray | None = None,
    inset: float = 0.0,
) -> np.ndarray:
    """Nodes along the fitted chain X (N, D) with the anchored nodes at their known positions.

    Between two anchors the nodes are spaced evenly along X; beyond the first and the last anchor
    they are laid out from it along X at the rest ``spacing`` (:func:`_free_side`), so the free
    ends keep the rope's length and node i stays at arclength |i - anchor| * spacing from the held
    node. With the ``cloud`` (and the ``tube`` of :func:`cloud_span`), a free side whose visible
    rope ends short of that length along X is taken to have its hidden part, next to the hand,
    cut short by X, and is laid out from the rope's visible end instead. ``hidden`` (N,) bool,
    where known, marks the nodes something hides from the camera: a free side whose end node is
    seen is laid out from the rope's visible end whenever that end falls short of X's. ``inset``:
    how far the rope goes on past its end node, metres (``TrackerConfig.end_inset`` spacings).
    """
    N = len(X)
    idx = sorted(anchors)
    out = X.copy()
    for i in idx:
        out[i] = anchors[i]
    first, last = idx[0], idx[-1]
    near = None
    if cloud is not None and len(cloud):
        # each free side looks only at the points nearest to its own nodes, not at rope beside it
        D = cloud @ (-2.0 * X.T)
        D += np.einsum("nd,nd->n", X, X)
        near = D.argmin(axis=1)
    if first > 0:
        poly = np.vstack([anchors[first], X[first - 1 :: -1]])
        side = None if near is None else cloud[near <= first]
        hid = None if hidden is None else hidden[first::-1]
        out[first::-1] = _free_side(poly, first + 1, spacing, side, tube, hid, inset)
    if last < N - 1:
        poly = np.vstack([anchors[last], X[last + 1 :]])
        side = None if near is None else cloud[near >= last]
        hid = None if hidden is None else hidden[last:]
        out[last:] = _free_side(poly, N - last, spacing, side, tube, hid, inset)
    for a, b in zip(idx[:-1], idx[1:], strict=True):
        if b - a > 1:
            poly = np.vstack([anchors[a], X[a + 1 : b], anchors[b]])
            out[a : b + 1] = resample_chain(poly, b - a + 1)
    return out


def _free_side(
    poly: np.ndarray,
    n: int,
    spacing: float,
    cloud: np.ndarray | None,
    tube: float | None,
    hidden: np.ndarray | None = None,
    inset: float = 0.0,
):
    """(n, D) nodes along ``poly`` (n, D), which runs from a held node to a free end of the rope
    (poly[k] the fit of the k-th node from the held one); ``hidden`` (n,) bool in that order,
    where known, marks the nodes something hides from the camera.

    Node k lies at arclength k * spacing from poly[0] (:func:`walk_polyline`), unless the cloud
    shows the rope ending at arclength b < (n - 1) * spacing along poly, with its first visible
    point at h > 0 from the held node and a shortfall that a hidden arc could hold (at most
    4 h + 4 spacing of rope over the h of poly): a hand hides the rope beside the node it holds,
    and the fit cuts across that part; or the end node is known to be seen (by ``hidden``) and
    the visible rope is shorter than the rope (X may then be too long or too short where it is
    hidden). Then the visible nodes keep the rest spacing counted from the rope's end at b, and
    the hidden ones share the stretch from poly[0] to h evenly (:func:`_from_seen_end`). Where
    the rope is short (b < (n - 1) * spacing - spacing / 2), the end node sits ``inset`` inside
    b (the rope goes on past its end node by that much); where only the seen end lays the side
    out, the end node is put at b, as the chain reaches about as far as the rope there: moving
    it ``inset`` in every frame walked the free side towards the hand, frame after frame, in
    the dragging benchmark (bench/sim_speed.py --tracker-only).

    Where the cloud shows no piece of rope long enough for :func:`cloud_span` but the end node
    is seen, and poly, shorter than the rope, has hidden nodes between the hand and the seen
    end (the rope bunched up under the arm, which the fit cuts across), the walk would carry
    the end node past the rope's seen end along poly's last segment. Then the end node stays at
    poly's end, the seen nodes before it keep the rest spacing, and the hidden ones share the
    rest of poly evenly.
    """
    length = (n - 1) * spacing
    end_seen = hidden is not None and not hidden[-1]
    if cloud is not None and tube is not None and len(cloud) and n > 2:
        span = cloud_span(poly, cloud, tube, spacing, lo=0.0)
        if span is not None:
            h, b = span
            gone = length - (b - h)  # rope between the held node and the first visible point
            short = b < length - 0.5 * spacing and h <= gone <= 4.0 * h + 4.0 * spacing
            if h > 0.0 and gone > 0.0 and (short or end_seen):
                if short:
                    b -= inset  # the end node, inside the rope's visible end
                    gone += inset
                return _from_seen_end(poly, n, spacing, h, b, gone)
    if end_seen and n > 2:
        s = _arclength(poly)[2]
        covered = np.nonzero(hidden[1:-1])[0]
        if len(covered) and s[-1] < length - 0.5 * spacing:
            h = float(s[covered[-1] + 2])  # the first seen node after the hidden ones
            under = length - (float(s[-1]) - h)  # rope between the held node and that node
            if h > 0.0 and under > 0.0:
                return _from_seen_end(poly, n, spacing, h, float(s[-1]), under)
    return walk_polyline(poly, n, spacing)


def _no_slide_start(
    previous: np.ndarray, X: np.ndarray, arc: tuple, seen: np.ndarray, spacing: float
) -> float:
    """Arclength along the polyline X (N, D), from X[0] (negative before it), at which to start
    a chain of nodes ``spacing`` apart so that the ``seen`` (N,) bool nodes of the ``previous``
    estimate (N, D) move least along the rope: the median over them of the arclength of each
    one's nearest point on X less its place in the chain."""
    d, seg, s = arc
    P = previous[seen]
    A = X[:-1]
    t = np.einsum("knd,nd->kn", P[:, None, :] - A[None], d) / np.maximum(seg * seg, 1e-24)
    k = len(seg) - 1
    # along the end segments the projection goes on past the ends (the rope continues there)
    lo = np.where(np.arange(k + 1) == 0, -np.inf, 0.0)
    hi = np.where(np.arange(k + 1) == k, np.inf, 1.0)
    t = np.clip(t, lo, hi)
    Q = A[None] + t[..., None] * d[None]
    j = np.einsum("knd,knd->kn", Q - P[:, None], Q - P[:, None]).argmin(axis=1)
    u = s[j] + t[np.arange(len(P)), j] * seg[j]
    return float(np.median(u - spacing * np.nonzero(seen)[0]))


def _from_seen_end(poly: np.ndarray, n: int, spacing: float, h: float, b: float, gone: float) -> np.ndarray:
    """(n, D) nodes of a free side laid out from the rope's seen end at arclength b along
    ``poly`` (see :func:`_free_side`): the nodes ``gone`` or more from the held node at the rest
    spacing counted back from b, the ones before them (hidden) spread evenly from poly[0] to the
    point at h. Where poly is longer there than the rope it holds (h > gone: the fit bulges out
    where nothing pins it), they are drawn towards the straight line from poly[0] to that point,
    just far enough that the path through them is no longer than the rope it holds (all the way
    when even the line is longer)."""
    length = (n - 1) * spacing
    r = spacing * np.arange(n)
    u = np.where(r >= gone, b - (length - r), h * r / max(gone, 1e-12))
    out = _at_arclength(poly, u)
    if h > gone:
        under = r < gone
        seen = _at_arclength(poly, np.array([h]))  # (1, D) the first seen point
        path = np.vstack([out[under], seen])
        line = np.vstack([poly[0] + (r[under] / max(gone, 1e-12))[:, None] * (seen - poly[0]), seen])
        lo, hi = 0.0, 1.0
        for _ in range(20):  # the least pull towards the line that brings the path to the rope's length
            a = 0.5 * (lo + hi)
            P = (1.0 - a) * path + a * line
            if float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum()) > gone:
                lo = a
            else:
                hi = a
        out[under] = ((1.0 - hi) * path + hi * line)[:-1]
    return out


def follow_hidden_ends(
    X: np.ndarray,
    previous: np.ndarray,
    hidden: np.ndarray,
    spacing: float,
    fixed: Mapping[int, np.ndarray] | None = None,
) -> np.ndarray:
    """X (N, D) with each hidden end of the rope where the rope leaves it: the run of ``hidden``
    nodes that reaches an end of the chain (stopping at nodes in ``fixed``) keeps its
    ``previous`` positions, except where the node before it pulls it along (follow the leader):
    node k moves onto the segment towards its new neighbour k -/+ 1 just far enough to stay
    within ``spacing`` of it. This is a rope lying on a support with friction: what nobody sees
    moves only as far as the seen rope drags it. Nodes that are seen keep their fitted position.
    """
    out = np.array(X, dtype=float)
    N = len(out)
    fixed = fixed or {}
    for order in (range(N), range(N - 1, -1, -1)):
        tail = []
        for k in order:
            if not hidden[k] or k in fixed:
                break
            tail.append(k)
        if not tail or len(tail) == N:
            continue
        step = -1 if tail[0] == 0 else 1  # from the seen rope outwards
        run = tail[::-1]
        out[run] = _follow(np.array(previous[run], dtype=float), out[tail[-1] - step], spacing)
    return out


def _follow(Q: np.ndarray, leader: np.ndarray, spacing: float) -> np.ndarray:
    """Follow the leader, in place on Q (K, D) and returned: each point in turn, from the one
    next to ``leader`` (D,), moves towards the point before it just far enough to lie within
    ``spacing`` of it (a rope on a support with friction, pulled at one end)."""
    p = leader
    for i in range(len(Q)):
        d = Q[i] - p
        n = math.sqrt(float(d @ d))
        if n > spacing:
            Q[i] = p + d * (spacing / n)
        p = Q[i]
    return Q


def follow_hidden_middles(
    X: np.ndarray,
    previous: np.ndarray,
    hidden: np.ndarray,
    spacing: float,
    fixed: Mapping[int, np.ndarray] | None = None,
    sweeps: int = 2,
) -> np.ndarray:
    """X (N, D) with each hidden run inside the rope (``hidden`` nodes, not in ``fixed``, with a
    seen or fixed node on either side) where the seen rope leaves it: the run keeps its
    ``previous`` positions except where a neighbour pulls it, as :func:`follow_hidden_ends` does
    from one side, here from both (``sweeps`` passes from each side in turn). An arm passing over
    the rope hides a stretch of it between two seen parts; what it hides lies where it lay unless
    the seen rope or a gripper drags it, instead of following the kernel's fit of the seen parts,
    which swings a long hidden stretch (a loop under the arm) far from any point."""
    out = np.array(X, dtype=float)
    N = len(out)
    fixed = fixed or {}
    free = np.asarray(hidden, dtype=bool).copy()
    for k in fixed:
        free[k] = False
    k = 0
    while k < N:
        if not free[k]:
            k += 1
            continue
        a = k
        while k < N and free[k]:
            k += 1
        b = k - 1
        if a == 0 or b == N - 1:
            continue  # a hidden end: follow_hidden_ends
        q = np.array(previous[a : b + 1], dtype=float)
        for _ in range(sweeps):
            _follow(q, out[a - 1], spacing)  # from the seen node before the run
            _follow(q[::-1], out[b + 1], spacing)  # and from the one after it (a view: in place)
        out[a : b + 1] = q
    return out


def _past_ends(X: np.ndarray, Y: np.ndarray, ext: float, tube: float) -> bool:
    """Whether any point of Y (M, D) lies more than ``ext`` past either end of the chain X (N, D),
    along its end tangent (as :func:`cloud_span` measures), within the tube that
    :func:`cloud_span` allows there. A quick test over a superset of the points :func:`cloud_span`
    would place past the ends: when it is False, no cover constraint can be active.
    """
    E = X[[0, -1]]
    U = np.stack([X[0] - X[1], X[-1] - X[-2]])
    U /= np.maximum(np.sqrt(np.einsum("kd,kd->k", U, U)), 1e-15)[:, None]
    # coordinates along both end tangents, from the ends: most points lie before both ends
    t = Y @ U.T
    t -= np.einsum("kd,kd->k", E, U)
    m, k = np.nonzero(t > ext)
    if not len(m):
        return False
    t = t[m, k]
    V = Y[m] - E[k]
    lat2 = np.einsum("md,md->m", V, V) - t * t
    lim = tube + t / 3.0
    return bool((lat2 <= lim * lim).any())


def _at_arclength(X: np.ndarray, q: np.ndarray) -> np.ndarray:
    """Points of the polyline X (K, D) at arclengths q >= 0 from X[0]; past its end, along the last
    segment's direction (X[0] for all of them when X has no length)."""
    d, seg, s = _arclength(X)
    if len(X) < 2 or s[-1] <= 0:
        return np.repeat(X[:1], len(q), axis=0)
    j = np.clip(np.searchsorted(s, q, side="right") - 1, 0, len(X) - 2)
    u = np.clip((q - s[j]) / np.maximum(seg[j], 1e-15), 0.0, None)
    return X[j] + u[:, None] * d[j]


def _tangents(X: np.ndarray) -> np.ndarray:
    """(N, D) unit tangents of the chain X (N, D): central differences, the end segments at the ends."""
    T = np.empty_like(X)
    np.subtract(X[2:], X[:-2], out=T[1:-1])
    np.subtract(X[1], X[0], out=T[0])
    np.subtract(X[-1], X[-2], out=T[-1])
    T /= np.maximum(np.sqrt(np.einsum("nd,nd->n", T, T)), 1e-12)[:, None]
    return T


def _view_shift(X: np.ndarray, camera: np.ndarray, amount: float, T: np.ndarray | None = None) -> np.ndarray:
    """(N, 3) offsets of length ``amount`` towards the camera, perpendicular to the chain's tangent
    (T: X's :func:`_tangents`, when the caller has them)."""
    if T is None:
        T = _tangents(X)
    V = camera - X
    V -= np.einsum("nd,nd->n", V, T)[:, None] * T
    nv = np.sqrt(np.einsum("nd,nd->n", V, V))
    V *= np.where(nv > 1e-9, amount / np.maximum(nv, 1e-12), 0.0)[:, None]
    return V


def _geodesic_kernel(rest: np.ndarray, L: float, beta: float) -> np.ndarray:
    """(N, N) Gaussian kernel of eq. (8) over the rest arclength along the chain instead of the
    Euclidean distance: g_ij = exp(-(s_i - s_j)^2 / (2 beta^2)), s_i the rest arclength of node i
    over the rope length L (rest: (N - 1,) rest segment lengths, metres). Positive definite (a
    Gaussian kernel of points on a line); strands that come close in space, but lie far apart
    along the rope, are not made to move together (TrackDLO's geodesic distances)."""
    s = np.concatenate([[0.0], np.cumsum(rest)]) / L
    G = np.subtract.outer(s, s)
    G *= G
    G *= -1.0 / (2.0 * beta * beta)
    return np.exp(G, out=G)


GEODESIC_SHARE = 0.75
"""The geodesic kernel's width as a share of ``beta``. Along the rope a bend's two sides lie
further apart than in space, so the same width couples them more loosely than the Euclidean
kernel does and leaves the fit short of tight bends; too narrow, and a rope end that passes
over another strand is left behind. Measured on bench/track_crossing.py's geometric shapes
(3 draws of seed 0; half knot 2, one draw is refused), with ``kernel="auto"``: at a share of
0.5 a half knot seen with no hints lost its end (25 frames with a node over 5 cm off); at 1.0
the knot's crossings were right in 201 and 195 of 221 crossing-frames (no hints, told); at 0.75
no frame of any shape had a node over 5 cm off and 220 and 216 of 221 were right."""


def _strands_close(X: np.ndarray, rest: np.ndarray, beta: float) -> bool:
    """Whether two nodes of the chain X (N, 3), working units (rest: (N - 1,) rest segment
    lengths there), lie at least ``beta`` apart along the rope but within beta / 3 of each other
    in space: the Euclidean kernel couples them by more than 0.94, as if they were one piece of
    rope, where along the rope they are more than a kernel width apart (TrackDLO's case for
    geodesic distances: strands that come close)."""
    s = np.concatenate([[0.0], np.cumsum(rest)])
    far = np.abs(np.subtract.outer(s, s)) >= beta
    if not far.any():
        return False
    d2 = scipy.spatial.distance.cdist(X, X, "sqeuclidean")
    return bool((d2[far] < (beta / 3.0) ** 2).any())


def _self_kernel(X: np.ndarray, beta: float) -> np.ndarray:
    """:func:`ropecpd.cpd.gaussian_kernel` (X, X, beta), the (N, N) kernel of the chain with itself
    (agrees to round-off; scipy's pairwise distances take a third of its time at N = 50)."""
    G = scipy.spatial.distance.cdist(X, X, "sqeuclidean")
    G *= -1.0 / (2.0 * beta * beta)
    return np.exp(G, out=G)


# --------------------------------------------------------------------------------------------
# Tracker


class Tracker:
    """Tracks one rope: ``initialize`` or ``reset``, then ``update`` once per cloud.

    Keyword arguments are the fields of :class:`TrackerConfig`. ``nodes`` is the current (N, 3)
    estimate in metres, ``quality`` the :class:`FitQuality` of the last frame.
    """

    def __init__(self, n_nodes: int = 50, **config: object) -> None:
        self.config = TrackerConfig(n_nodes=n_nodes, **config)  # type: ignore[arg-type]
        self._state: _State | None = None
        self._camera = None if self.config.camera is None else np.asarray(self.config.camera, float)
        # what the clouds say of the rope where the tracker was not told (kept through resets:
        # the same rope): radii (with a camera) or cross-section spreads (without), m and m^2
        self._seen_radii: list[float] = []
        self._seen_radius: float | None = None  # their median, kept as they come (read every frame)
        self._spreads: list[float] = []
        self._spread: float | None = None  # theirs
        # not told the camera: (chain, cloud) pairs of well-fitted frames to find it from, and
        # how many runs of them have been tried (``TrackerConfig.find_camera``)
        self._views: list[tuple[np.ndarray, np.ndarray]] = []
        self._view_tries = 0
        self._camera_settled = self._camera is not None  # told, or found on a bent rope
        self._camera_candidate: np.ndarray | None = None  # the last run's, from the rope's centre

    # ---- state

    @property
    def nodes(self) -> np.ndarray:
        """(N, 3) current estimate, metres (a copy)."""
        if self._state is None:
            raise RuntimeError("the tracker has no estimate yet: call initialize(cloud) or reset(nodes)")
        return self._state.nodes.copy()

    @property
    def quality(self) -> FitQuality | None:
        """Fit quality of the last frame (None before the first update)."""
        return None if self._state is None else self._state.quality

    @property
    def lost(self) -> bool:
        return self._state is not None and self._state.lost

    @property
    def radius(self) -> float | None:
        """The rope's radius, m: as told, or as read off the clouds (with a camera, after the
        first well-fitted frame), or None."""
        if self.config.radius is not None:
            return self.config.radius
        return self._seen_radius

    @property
    def camera(self) -> np.ndarray | None:
        """(3,) the camera centre, m: as told, or as found from the clouds (``find_camera``), or
        None (not yet found, or the clouds did not say)."""
        return None if self._camera is None else self._camera.copy()

    def _seeking_camera(self) -> bool:
        return not self._camera_settled and self.config.find_camera and self._view_tries < CAMERA_TRIES

    def _floor(self) -> float:
        """The sigma^2 floor, m^2 (``TrackerConfig.sigma2_min``)."""
        cfg = self.config
        if cfg.sigma2_min is not None:
            return cfg.sigma2_min
        r = self.radius
        if r is not None:
            return (0.5 * r) ** 2
        return 1e-6 if self._spread is None else self._spread

    def _strand_radius(self) -> float | None:
        """The radius that keeps crossing strands apart, m: :attr:`radius` where known; else from
        the clouds' spread across the rope (a depth camera's points spread evenly over (-r, r)
        across it, variance r^2 / 3, and the spread is a mean over three dimensions: about
        r^2 / 9, more with depth noise, so 3 sqrt(spread) errs large, on the side of keeping the
        strands apart); None before either is known."""
        r = self.radius
        if r is not None:
            return r
        return None if self._spread is None else 3.0 * math.sqrt(self._spread)

    def _learn(self, nodes: np.ndarray, Y: np.ndarray, fitted: bool = True) -> None:
        """Read the rope's radius (with a camera) or the cloud's spread across it (without) off a
        well-fitted frame, for the first ``LEARN_FRAMES`` of them (``TrackerConfig``), for a
        tracker not told the radius; and, not told the camera, keep the frame (``fitted``: the
        chain was fitted to this cloud) to find the camera from (``find_camera``)."""
        if fitted and self._seeking_camera():
            step = max(1, len(Y) // VIEW_POINTS)
            self._views.append((nodes.copy(), Y[::step].copy()))
            if len(self._views) >= VIEW_FRAMES:
                found = seen_camera(self._views, keep=1.0 - self.config.mu)
                self._views, self._view_tries = [], self._view_tries + 1
                if found is not None:
                    seen, before = found[0] - nodes.mean(axis=0), self._camera_candidate
                    self._camera_candidate = seen
                    if before is not None and _angle_between(seen, before) <= CAMERA_AGREE:
                        # on a straight rope, for now: a bent one says more
                        self._camera, self._camera_settled = found[0], found[2]
        if self.config.radius is not None:
            return
        try:
            if self._camera is not None:
                if len(self._seen_radii) < LEARN_FRAMES:
                    self._seen_radii.append(seen_radius(nodes, Y, self._camera, keep=1.0 - self.config.mu))
                    self._seen_radius = float(np.median(self._seen_radii))
            elif len(self._spreads) < LEARN_FRAMES:
                self._spreads.append(cross_section_spread(nodes, Y, keep=1.0 - self.config.mu))
                self._spread = float(np.median(self._spreads))
        except ValueError:  # too few points across the rope to say: another frame will
            pass

    @property
    def rest_length(self) -> float:
        """Rest length of the chain, metres."""
        if self._state is None:
            raise RuntimeError("the tracker has no estimate yet")
        return float(self._state.rest.sum())

    def reset(
        self, nodes: np.ndarray, rest_length: float | None = None, *, keep_crossings: bool = False
    ) -> None:
        """Start from known nodes (n_nodes, 3), metres, ordered end to end.

        rest_length: the rope's length; default the polyline length of ``nodes``. Spacing is
        taken as even. keep_crossings: keep which strand is on top at each crossing held until
        now (the new nodes numbered as the old ones, node 0 at the same end): a chain found
        afresh in a cloud cannot see that where the lower strand is hidden.
        """
        held = list(self._state.held) if keep_crossings and self._state is not None else []
        X = np.asarray(nodes, dtype=np.float64)
        N = self.config.n_nodes
        if X.shape != (N, 3):
            raise ValueError(f"nodes must have shape ({N}, 3), got {X.shape}")
        if not np.isfinite(X).all():
            raise ValueError("nodes contain NaN or inf")
        L = float(np.linalg.norm(np.diff(X, axis=0), axis=1).sum()) if rest_length is None else rest_length
        if not (np.isfinite(L) and L > 0):
            raise ValueError(f"rest length must be > 0, got {L!r}")
        self._state = _State(nodes=X.copy(), previous=X.copy(), rest=np.full(N - 1, L / (N - 1)), held=held)

    def initialize(self, cloud: np.ndarray) -> np.ndarray:
        """Find the rope in one cloud (M, 3) and start from it; returns the (n_nodes, 3) chain.

        Raises ValueError when no rope can be found (see :func:`ropecpd.initialize.find_chain`).
        """
        fit = self._find(cloud)
        self.reset(fit.nodes, fit.length)
        self._state.length_frames = LENGTH_FRAMES if fit.crossed else 0
        return self.nodes

    def find(self, cloud: np.ndarray) -> np.ndarray:
        """The (n_nodes, 3) chain :meth:`initialize` would start from in this cloud, the tracker
        left as it is (to weigh against the estimate before starting from it). Raises ValueError
        when no rope can be found."""
        return self._find(cloud).nodes

    def _find(self, cloud: np.ndarray) -> ChainFit:
        """The chain :func:`find_chain` finds in the cloud, with the seen-half bias removed and,
        with ``end_inset``, its end nodes that far inside the rope's ends it found (the rest
        length is then the end node to end node length of that rope)."""
        cfg = self.config
        fit = find_chain(cloud, cfg.n_nodes)
        if cfg.end_inset > 0:
            N = cfg.n_nodes
            spacing = fit.length / (N - 1 + 2.0 * cfg.end_inset)
            length = spacing * (N - 1)
            nodes = resample_span(fit.nodes, N, cfg.end_inset * spacing, length)
            fit = replace(fit, nodes=nodes, length=length, spacing=spacing)
        bias = self._seen_bias()
        if bias is not None:
            fit = replace(fit, nodes=fit.nodes - _view_shift(fit.nodes, self._camera, bias))
        return fit

    def _seen_bias(self) -> float | None:
        """How far the rope's seen surface lies towards the camera from its axis (``view_offset``
        radii), metres; None where the camera or the radius is not known (or ``view_offset`` is 0)."""
        r = self.radius
        if self._camera is None or r is None or self.config.view_offset <= 0:
            return None
        return self.config.view_offset * r

    def mend(self, cloud: np.ndarray, far: float | None = None) -> tuple[np.ndarray, int]:
        """The estimate with an end that went astray laid again along the rope the cloud shows
        past the rest of the chain (:func:`ropecpd.initialize.mend_ends`), and how many of the
        cloud's points then lie more than ``far`` metres from its seen surface; the tracker is
        left as it is (to weigh against the estimate before starting from it). The chain is
        compared with the cloud where its points lie (shifted towards the camera by the seen-half
        bias where the camera and radius are known). far: default two radii (a node spacing
        before the radius is known)."""
        if self._state is None:
            raise RuntimeError("the tracker has no estimate yet")
        cfg = self.config
        X = self._state.nodes
        spacing = float(self._state.rest.sum()) / (cfg.n_nodes - 1)
        r = self.radius
        far = (2.0 * r if r is not None else spacing) if far is None else far
        bias = self._seen_bias()
        S = X if bias is None else X + _view_shift(X, self._camera, bias)
        Z, left = mend_ends(S, cloud, spacing, far)
        if bias is not None:  # the nodes laid again, back from the seen surface to the axis
            moved = np.any(Z != S, axis=1)
            out = X.copy()
            out[moved] = (Z - _view_shift(Z, self._camera, bias))[moved]
            Z = out
        return Z, left

    def refit(self, cloud: np.ndarray) -> np.ndarray:
        """The estimate, its astray ends mended (:meth:`mend`), registered again to ``cloud``
        (M, 3) by nonrigid CPD (``ropecpd.register``, eqs. (1)-(10), sigma^2 started from every
        pair as in a first registration, kernel width ``REFIT_BETA``), then laid out at even
        spacing over the rest length along the result (its ends drawn out along their tangents:
        CPD leaves its end nodes inside the rope's ends, at the mean of the points near them).
        The tracker is left as it is. A frame's update starts sigma^2 from the points nearest
        the estimate, so a stretch the estimate left a few centimetres behind (a strand carried
        over another drags the nodes under it along) stays behind frame after frame; started
        wide, the registration pulls it in. Unlike a chain found afresh (:meth:`find`), it keeps
        the estimate's path through the rope's crossings. Compared in the seen-surface frame as
        :meth:`mend` is; a large cloud is downsampled as a frame's is (``target_points``).
        Raises ValueError for a cloud that is not a numeric (M, 3) array, or that has fewer
        than ``min_points`` finite points."""
        if self._state is None:
            raise RuntimeError("the tracker has no estimate yet")
        Y, _ = finite_rows(cloud)
        cfg = self.config
        if len(Y) < max(cfg.min_points, 2):
            raise ValueError(f"too few finite points to refit ({len(Y)} < {max(cfg.min_points, 2)})")
        X, _ = self.mend(Y)
        length = float(self._state.rest.sum())
        voxel = self._state.voxel  # the frames' own voxel size, as it was
        Y = self._downsample(Y, length / (cfg.n_nodes - 1))
        self._state.voxel = voxel
        bias = self._seen_bias()
        S = X if bias is None else X + _view_shift(X, self._camera, bias)
        fit = register(S, Y, beta=REFIT_BETA, lam=3.0, mu=cfg.mu).points
        Z = resample_to_length(fit, cfg.n_nodes, length)
        return Z if bias is None else Z - _view_shift(Z, self._camera, bias)

    # ---- per frame

    def update(
        self,
        cloud: np.ndarray,
        anchors: Mapping[int, np.ndarray] | None = None,
        visible: DepthImage | np.ndarray | None = None,
    ) -> np.ndarray:
        """Register the estimate to ``cloud`` (M, 3), metres; returns the new (n_nodes, 3) estimate.

        anchors: {node index: (3,) position, metres} of nodes whose position is known, such as a
            node held in a gripper (from the arm's forward kinematics). Each enters the M-step as
            a strongly weighted observation of that node, and the chain is laid out from it, so
            the nodes hidden around a gripper, and the rope's correspondence along its length,
            follow the hand instead of sliding (as CDCPD does with gripper constraints).
        visible: what the camera can see of the rope this frame, as the depth image the cloud
            came from (:class:`DepthImage`: a predicted node with something in front of it,
            such as an arm, is hidden; see ``occlusion_margin``), or as (n_nodes,) weights in
            [0, 1] per node of the prediction (1 seen, 0 hidden). Hidden nodes get no share of
            the mixture (the prior of eq. (3) is spread over the seen ones, as CDCPD's
            visibility prior does), so they take no points that belong to the seen rope and
            follow their neighbours through the kernel instead. None: every node is seen.
        A poor or unusable frame returns a flagged estimate (see ``quality``), never NaN.
        Raises ValueError for a cloud that is not an (M, 3) numeric array, or bad anchors.
        """
        anchors = self._check_anchors(anchors)
        if visible is not None and not isinstance(visible, DepthImage):
            visible = self._check_weights(visible)
        if self._state is None:
            raise RuntimeError("the tracker has no estimate yet: call initialize(cloud) or reset(nodes)")
        Y, dropped = finite_rows(cloud)
        st = self._state
        cfg = self.config
        if st.lost and cfg.reinitialize and len(Y) >= max(cfg.min_points, 8):
            try:
                fit = self._find(Y)
            except ValueError:
                fit = None
            if fit is not None:
                nodes = fit.nodes
                # keep the end order of the last good estimate (the poor frames before the track
                # was lost may have dragged an end across the rope)
                last = st.nodes if st.good is None else st.good
                if (
                    np.linalg.norm(nodes - last, axis=1).mean()
                    > np.linalg.norm(nodes[::-1] - last, axis=1).mean()
                ):
                    nodes = nodes[::-1].copy()
                self.reset(nodes, fit.length)
                st = self._state
        if len(Y) < cfg.min_points:
            return self._hold(dropped, len(Y), f"too few points ({len(Y)} < {cfg.min_points})")
        if cfg.radius is None and not (self._seen_radii or self._spreads):
            self._learn(st.nodes, Y, fitted=False)  # the first frame: from the estimate it starts from
        nodes, q = self._register(Y, dropped, anchors, visible)
        out = self._accept(nodes, q)
        if (cfg.radius is None or self._seeking_camera()) and q.ok and not self._state.lost:
            self._learn(out, Y)
        return out

    def _check_weights(self, visible: object) -> np.ndarray:
        N = self.config.n_nodes
        try:
            w = np.asarray(visible, dtype=np.float64)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"visible must be a DepthImage or ({N},) weights in [0, 1]: {exc}") from None
        if w.shape != (N,):
            raise ValueError(f"visible weights must have shape ({N},), got {w.shape}")
        if not (np.isfinite(w).all() and (w >= 0).all() and (w <= 1).all()):
            raise ValueError("visible weights must lie in [0, 1]")
        return w

    def _check_anchors(self, anchors: Mapping[int, np.ndarray] | None) -> dict[int, np.ndarray]:
        out: dict[int, np.ndarray] = {}
        N = self.config.n_nodes
        for k, v in (anchors or {}).items():
            if isinstance(k, bool) or int(k) != k or not 0 <= int(k) < N:
                raise ValueError(f"anchors: node index must be an integer in [0, {N}), got {k!r}")
            p = np.asarray(v, dtype=float)
            if p.shape != (3,) or not np.isfinite(p).all():
                raise ValueError(f"anchors[{k}] must be a finite (3,) position, got {v!r}")
            out[int(k)] = p
        return out

    def _hold(self, dropped: int, points: int, reason: str) -> np.ndarray:
        st = self._state
        st.bad += 1
        st.lost = st.lost or st.bad >= self.config.lost_after
        st.quality = FitQuality.unusable(points=points, dropped=dropped, lost=st.lost, reason=reason)
        st.previous = st.nodes.copy()  # no velocity through a held frame
        return st.nodes.copy()

    def _accept(self, nodes: np.ndarray, q: FitQuality) -> np.ndarray:
        st = self._state
        if not np.isfinite(nodes).all():  # defensive: never hand out NaN
            return self._hold(q.dropped, q.points, "registration diverged (non-finite nodes)")
        if q.ok:
            st.bad = 0
            st.lost = False
            st.good = nodes
        else:
            st.bad += 1
            st.lost = st.lost or st.bad >= self.config.lost_after
        if st.lost:
            st.quality = replace(q, ok=False, lost=True)
            return st.nodes.copy()
        st.previous, st.nodes = st.nodes, nodes
        st.sigma2 = q.sigma2
        st.quality = q
        return nodes.copy()

    def _register(
        self,
        Y: np.ndarray,
        dropped: int,
        anchors: dict[int, np.ndarray] | None = None,
        visible: DepthImage | np.ndarray | None = None,
    ) -> tuple[np.ndarray, FitQuality]:
        cfg = self.config
        st = self._state
        N = cfg.n_nodes
        L = float(st.rest.sum())
        spacing = L / (N - 1)
        cloud = Y  # every point, for reading which strand is on top at a crossing

        Xc = st.nodes + cfg.predict * (st.nodes - st.previous) if cfg.predict else st.nodes
        prior = None
        if isinstance(visible, DepthImage):
            radius = self.radius
            margin = cfg.occlusion_margin or (OCCLUSION_RADII * radius if radius else 0.02)
            visible = visible.visibility(Xc, margin)
        if visible is not None and float(visible.sum()) > 0 and float(visible.min()) < 1:
            # mixture weights relative to the uniform 1 / N, spread over the seen nodes
            prior = visible * (N / float(visible.sum()))
        Y = self._downsample(Y, spacing)
        M = len(Y)
        shift = None
        tangent = _tangents(Xc)
        radius = self.radius
        bias = self._seen_bias()
        if bias is not None:
            shift = _view_shift(Xc, self._camera, bias, tangent)
            Xc = Xc + shift

        # working coordinates: centred on the prediction, in rope lengths
        off = Xc.sum(axis=0) / N
        X = (Xc - off) / L
        Yw = (Y - off) / L
        y2 = np.einsum("md,md->m", Yw, Yw)
        Ya = _augmented(Yw, y2)

        # squared distance of every point to its nearest node (one product, as the E-step does)
        D2 = _half_sq_distances(X, Yw, Ya).max(axis=0).astype(np.float64)
        D2 *= -2.0
        np.maximum(D2, 0.0, out=D2)
        max_jump = 0.5 * L if cfg.max_jump is None else cfg.max_jump
        keep = max(1, int(math.ceil((1.0 - cfg.mu) * M)))
        D2.partition(sorted({(M - 1) // 2, keep - 1}))
        med = math.sqrt(float(D2[(M - 1) // 2])) * L
        if med > max_jump:
            why = f"cloud is far from the rope (median distance {med:.3f} m)"
            return st.nodes.copy(), FitQuality.unusable(points=M, dropped=dropped, lost=False, reason=why)
        sig2 = cfg.sigma2_scale * float(D2[:keep].sum()) / (3.0 * keep)
        floor = self._floor() / L**2
        sig2 = max(sig2, floor)

        G = self._kernel(X, L)
        lle = None
        if cfg.gamma > 0:
            ImL = np.eye(N) - lle_weights(X, cfg.lle_k)
            Mlle = ImL.T @ ImL
            lle = em.LocalStructure(gamma=cfg.gamma, MG=Mlle @ G, MX=Mlle @ X)
        pins = None
        if anchors:
            ai = np.array(sorted(anchors))
            ap = np.array([anchors[i] for i in ai])
            if shift is not None:
                ap = ap + shift[ai]
            # each anchor weighs as much as the points of ten nodes' worth of rope
            pins = em.NodeTerms.at(N, ai, (ap - off) / L, 10.0 * max(1.0, M / N))
        # EM of eqs. (5)-(10) from sig2: the float32 E-step with the visibility prior, the M-step
        # with the anchors as strongly weighted observations of their nodes, and the LLE term;
        # in the symmetric form (one Cholesky solve) where there is no LLE term
        estep = Float32EStep(Yw, cfg.mu, prior, y2=y2, Ya=Ya)
        mstep = em.NonrigidMStep(
            X, em.Kernel(G, symmetric=True), cfg.lam, None, floor, terms=pins, lle=lle, anneal=cfg.anneal
        )
        stop = _AcrossRope(tangent, cfg.tol, floor, cfg.floor_iter)
        run = em.run(estep, mstep, mstep.start(sig2), max_iter=cfg.max_iter, stop=stop, min_share=1e-9)
        Xbar, P1, Np, sig2, it = (
            run.fit.Xbar,
            run.posterior.P1,
            run.posterior.Np,
            run.fit.sigma2,
            run.iterations,
        )

        out = Xbar * L
        out += off
        if shift is not None:
            out -= shift
        arc = _arclength(out)
        stretch = float(arc[2][-1] / L)
        hid = None if visible is None else visible < 0.5  # nodes something hides from the camera
        if hid is not None and hid.any():
            # a stretch hidden inside the rope lies where it was unless the seen rope drags it;
            # before the layout along the fit, so that the chain is laid along the rope it keeps
            # (a hidden loop the kernel pulled in would give its length to the ends)
            out = follow_hidden_middles(out, st.nodes, hid, spacing, anchors)
            arc = _arclength(out)
            Xbar = (out + (0.0 if shift is None else shift) - off) / L
        if anchors:
            tube = 3.0 * math.sqrt(sig2 * L**2) + max(radius or 0.0, 0.25 * spacing)
            inset = cfg.end_inset * spacing
            out = anchored_resample(out, anchors, spacing, Y if cfg.cover_cloud else None, tube, hid, inset)
        elif cfg.keep_length:
            start = self._span_start(Xbar, Yw, y2, Ya, arc, sig2, L, spacing, out, hid)
            out = resample_span(out, N, start, L, arc)
        elif cfg.respace:
            out = resample_chain(out, N)
        if hid is not None:
            out = follow_hidden_ends(out, st.nodes, hid, spacing, anchors)
            out = follow_hidden_middles(out, st.nodes, hid, spacing, anchors)
        if cfg.inextensible:
            out = project_inextensible(out, st.rest, max_stretch=cfg.max_stretch)
        r_sep = self._strand_radius() if cfg.over_under else None
        if r_sep is not None:
            out, st.held = keep_over_under(
                out,
                st.held,
                r_sep,
                None if cfg.camera is None else self._camera,  # a found camera only for the bias
                P1,
                cloud=cloud,
                held_nodes=anchors or (),
                previous=st.nodes,
            )

        sigma2 = sig2 * L**2
        explained = Np / M
        visible = float(np.count_nonzero(P1 >= 0.5)) / N
        max_sigma = spacing if cfg.max_sigma is None else cfg.max_sigma
        reasons = []
        if explained < cfg.min_explained:
            reasons.append(f"only {explained:.0%} of the points explained")
        if math.sqrt(sigma2) > max_sigma:
            reasons.append(f"sigma {math.sqrt(sigma2):.3f} m above {max_sigma:.3f} m")
        if not 0.7 <= stretch <= 1.3:
            reasons.append(f"fit stretched the rope to {stretch:.2f} of its length")
        why = "; ".join(reasons)
        q = FitQuality(
            sigma2=sigma2,
            explained=explained,
            visible=visible,
            iterations=it,
            points=M,
            dropped=dropped,
            stretch=stretch,
            ok=not reasons,
            lost=False,
            reason=why,
        )
        return out, q

    def _kernel(self, X: np.ndarray, L: float) -> np.ndarray:
        """The M-step's kernel G (N, N) for the prediction X (N, 3), working units, of a rope of
        rest length L, m (``TrackerConfig.kernel``)."""
        cfg = self.config
        kind = cfg.kernel
        if kind == "auto":
            kind = "geodesic" if _strands_close(X, self._state.rest / L, cfg.beta) else "euclidean"
        if kind == "geodesic":
            return _geodesic_kernel(self._state.rest, L, GEODESIC_SHARE * cfg.beta)
        return _self_kernel(X, cfg.beta)

    def _span_start(self, Xw, Yw, y2, Ya, arc, sig2, L, spacing, out=None, hidden=None) -> float:
        """Arclength (metres, from out[0], negative before it) where the rest-length chain along the
        fitted polyline ``out`` (N, 3), of :func:`_arclength` ``arc``, starts: both ends moved
        equally (CPD pulls both ends in), unless that leaves points the cloud shows on the rope
        beyond an end (the rope slid along itself faster than EM's end nodes followed): then the
        chain covers the cloud's ends. Xw, Yw: the fitted chain and the cloud in working units (as
        EM saw them, camera shift included); y2: |Yw|^2 per point, Ya: Yw's :func:`_augmented`.

        With ``hidden`` (N,) bool, the nodes of the prediction something hides from the camera,
        and an end of the rope among them, the cloud's end there is where the rope disappears,
        not the rope's end, and moving both ends equally slides the chain along a rope that may
        lie still: the chain is placed by what the camera does show. With one end seen, the
        chain's end node there covers the cloud's end from ``end_inset`` inside it; with both
        hidden (or no piece of rope found), the seen nodes keep their places along the rope
        (:func:`_no_slide_start`), within what covering the cloud's ends allows.
        """
        s_un = arc[2]
        Lf = float(s_un[-1])
        start = -max(0.5 * (L - Lf), -0.25 * Lf)
        if not self.config.cover_cloud:
            return start
        grow = self._state.length_frames > 0
        self._state.length_frames -= grow
        ends_hidden = hidden is not None and out is not None and bool(hidden[0] or hidden[-1])
        if ends_hidden and not hidden.all():
            still = _no_slide_start(self._state.nodes, out, arc, ~hidden, spacing)
            span = self._cloud_ends(Xw, Yw, Ya, arc, sig2, L, spacing)
            if span is None:
                return still
            lo, hi = span
            if lo > hi:
                return 0.5 * (lo + hi)
            return min(max(still, lo), hi)
        r = self.radius or 0.0
        tube = 3.0 * math.sqrt(sig2) + max(r, 0.25 * spacing) / L
        # the quick test spares cloud_span where no point lies past an end by more than the
        # extension (nothing to cover); where outliers lie there every frame it spares nothing,
        # so after it failed to in 8 frames running it is tried only every 8th frame (the result
        # is the same either way)
        st = self._state
        misses = st.past_ends_misses
        if start <= 0.0 and (misses < 8 or misses % 8 == 0):
            if not _past_ends(Xw, Yw, -start / L, tube):
                st.past_ends_misses = 0
                return start
        st.past_ends_misses = misses + 1
        span = self._cloud_ends(Xw, Yw, Ya, arc, sig2, L, spacing)
        if span is None:
            return start
        lo, hi = span
        if lo > hi and grow:  # the cloud shows more rope than the rest length
            st.rest *= 1.0 + min(LENGTH_STEP, (lo - hi) / L)
        return min(max(start, lo), hi) if lo <= hi else 0.5 * (lo + hi)

    def _cloud_ends(self, Xw, Yw, Ya, arc, sig2, L, spacing) -> tuple[float, float] | None:
        """(lo, hi): the starts (metres along the fitted chain, as :meth:`_span_start`) between
        which the rest-length chain covers the ends of the rope the cloud shows, each from
        ``end_inset`` inside it (lo > hi: the cloud shows more rope than the rest length);
        None when the cloud shows no piece of rope (:func:`cloud_span`)."""
        s_un = arc[2]
        Lf = float(s_un[-1])
        r = self.radius or 0.0
        tube = 3.0 * math.sqrt(sig2) + max(r, 0.25 * spacing) / L
        arc_w = _arclength(Xw)
        span = cloud_span(Xw, Yw, tube, spacing / L, Ya=Ya, arc=arc_w)
        if span is None:
            return None
        # working arclength along the shifted chain -> metres along the unshifted one
        s_sh = arc_w[2]
        ab = []
        for u in span:
            if u <= 0.0:
                ab.append(u * L)
            elif u >= s_sh[-1]:
                ab.append(Lf + (u - s_sh[-1]) * L)
            else:
                ab.append(float(np.interp(u, s_sh, s_un)))
        # the rope reaches end_inset spacings past each end node: the end nodes cover the cloud's
        # ends from that far inside them
        inset = self.config.end_inset * spacing
        return ab[1] - L - inset, ab[0] + inset

    def _downsample(self, Y: np.ndarray, spacing: float) -> np.ndarray:
        """Voxel centroids, about ``target_points`` of them; the voxel size adapts frame to frame."""
        target = self.config.target_points
        if not target or len(Y) <= 1.25 * target:
            return Y
        st = self._state
        v = st.voxel or 0.25 * spacing
        for _ in range(4):
            V = _voxel_centroids(Y, v)
            ratio = len(V) / target
            # a rope's count goes as 1 / v (thinner than a voxel) to 1 / v^2 (wider): step by sqrt
            v *= min(2.0, max(0.5, math.sqrt(ratio)))
            if 0.7 <= ratio <= 1.4:
                break
        st.voxel = v
        return V


class _AcrossRope:
    """The tracker's stopping rule for :func:`ropecpd.em.run`: once no node moved across the rope
    by more than ``tol`` in an iteration (the step's component along the unit ``tangent`` (N, D)
    at that node removed), or after ``floor_iter`` iterations at the sigma2 ``floor``. Nodes are
    laid out along the result afterwards, so slow sliding along the rope, which dominates the
    last iterations, does not matter and a loose tol costs little accuracy. The start's tangents
    stand in for the fit's."""

    __slots__ = ("tangent", "tol", "floor", "floor_iter", "at_floor")

    def __init__(self, tangent: np.ndarray, tol: float, floor: float, floor_iter: int):
        self.tangent, self.tol, self.floor, self.floor_iter = tangent, tol, floor, floor_iter
        self.at_floor = 0

    def __call__(self, post: object, before: em.NonrigidFit, after: em.NonrigidFit, exact: bool) -> bool:
        D = after.Xbar - before.Xbar
        D -= np.einsum("nd,nd->n", D, self.tangent)[:, None] * self.tangent  # the part across the rope
        moved = float(np.abs(D).max())
        if after.sigma2 <= self.floor:
            self.at_floor += 1
        return moved <= self.tol or self.at_floor > self.floor_iter
