"""Rope clouds for the tracking benchmarks: one tube model, three ways of seeing it.

A rope is a tube of radius r around a centreline (K, 3) sampled every few millimetres. What a
camera at ``eye`` gives of it:

* :func:`seen_half_cloud`: samples on the half of the tube facing the camera, ``per`` samples per
  centreline point, uniform across the projected width ("width", as a depth camera's pixels fall)
  or uniform in surface angle ("angle"), within ``max_angle`` of the direction to the camera;
  Gaussian noise along the viewing ray. No self-occlusion: one strand does not hide another.
  ``bench/track_real.py``'s first protocol (half tube seen from above) is this with its defaults.
* :func:`render_depth`: a pinhole depth camera (:class:`Camera`) ray-cast against the tube as a
  chain of capsules, the nearest hit per pixel (self-occlusion included: a strand hides what lies
  under it), optionally behind spheres (occluders in front, whose own pixels are segmented away);
  :func:`depth_cloud` adds depth noise sigma(z) = a + b z^2, random and grazing-angle dropouts and
  1 mm quantisation, and back-projects the pixels (``ropecpd.perception.depth_to_points``).
* Then, for either: voxel downsampling (``ropecpd.perception.voxel_downsample``) and uniform
  outliers in the rope's bounding box grown by 10 cm (:func:`finish`).

Occluders: a sphere between camera and rope (:func:`sphere_over`) hides what lies behind it; a
``hidden`` interval of arclength fractions removes that piece of the rope from the cloud (a thing in
front of it, segmented away with its own pixels).

:func:`draw_camera` places a camera per clip from a generator: aimed off the rope's centre, at an
elevation of 35-90 degrees, 0.8-1.6 m away; :func:`draw_depth_camera` adds the intrinsics and
backs off until the whole clip is in view. Every draw comes from the generator passed in.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.interpolate import CubicSpline
from scipy.spatial import cKDTree

import ropecpd.perception as perception

# --------------------------------------------------------------------------------------------
# Tube


def spline_centreline(markers: np.ndarray, step: float = 0.002) -> np.ndarray:
    """(K, 3) points every ~step metres on a natural cubic spline (chord length) through markers (k, 3)."""
    s = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(markers, axis=0), axis=1))])
    cs = CubicSpline(s, markers, bc_type="natural")
    return cs(np.linspace(0.0, s[-1], max(int(s[-1] / step), 10)))


def arclength(C: np.ndarray) -> np.ndarray:
    """(K,) arclength of each point of a polyline (K, 3) from its first point, metres."""
    return np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(C, axis=0), axis=1))])


def marker_fractions(markers: np.ndarray) -> np.ndarray:
    """Arclength fraction of each marker (k, 3) along the spline through them."""
    C = spline_centreline(markers, 0.0005)
    s = arclength(C)
    _, idx = cKDTree(C).query(markers)
    return s[idx] / s[-1]


def resample(C: np.ndarray, step: float) -> np.ndarray:
    """The polyline C (K, 3) resampled at equal arclength, about ``step`` metres apart, ends kept."""
    s = arclength(C)
    n = max(int(math.ceil(s[-1] / step)), 1) + 1
    q = np.linspace(0.0, s[-1], n)
    return np.stack([np.interp(q, s, C[:, d]) for d in range(C.shape[1])], axis=1)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


# --------------------------------------------------------------------------------------------
# Surface samples of the seen half


@dataclass(frozen=True)
class Sampling:
    """How :func:`seen_half_cloud` samples the tube. Defaults: ``bench/track_real.py``'s first protocol.

    radius: tube radius, m. noise: sigma along the viewing ray, m. voxel: voxel edge, m.
    outliers: share of the final cloud that is uniform outliers. per: samples per centreline
    point (the centreline every 2 mm). law: "width" (uniform across the projected width) or
    "angle" (uniform in surface angle). max_angle: samples within this angle (rad) of the
    direction to the camera, about the tube's axis (pi / 2: the whole seen half).
    """

    radius: float = 0.008
    noise: float = 0.003
    voxel: float = 0.01
    outliers: float = 0.05
    per: int = 10
    law: str = "width"
    max_angle: float = math.pi / 2


def tube_frame(C: np.ndarray, eye: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """At each point of the centreline C (K, 3): V (K, 3), the unit normal towards the camera
    centre ``eye`` (3,), and B (K, 3), the unit binormal across the tube as the camera sees it."""
    T = np.gradient(C, axis=0)
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    V = eye - C
    V -= np.einsum("nd,nd->n", V, T)[:, None] * T
    V /= np.linalg.norm(V, axis=1, keepdims=True)
    return V, np.cross(T, V)


def seen_half_cloud(
    C: np.ndarray,
    eye: np.ndarray,
    sampling: Sampling,
    rng: np.random.Generator,
    sphere: tuple[np.ndarray, float] | None = None,
    hidden: tuple[float, float] | None = None,
) -> np.ndarray:
    """Cloud (M, 3) of samples on the tube around C (K, 3) facing the camera centre ``eye`` (3,).

    sphere: (centre (3,), radius) of a sphere that hides what lies behind it from the camera.
    hidden: (f0, f1) arclength fractions of the rope removed from the cloud.
    """
    V, B = tube_frame(C, eye)
    r, per = sampling.radius, sampling.per
    if sampling.law == "width":
        u = rng.uniform(-1.0, 1.0, size=(len(C), per))
        if sampling.max_angle < math.pi / 2:
            u = u * math.sin(sampling.max_angle)
    elif sampling.law == "angle":
        u = np.sin(rng.uniform(-sampling.max_angle, sampling.max_angle, size=(len(C), per)))
    else:
        raise ValueError(f"law must be 'width' or 'angle', got {sampling.law!r}")
    P = C[:, None] + r * (u[..., None] * B[:, None] + np.sqrt(1 - u * u)[..., None] * V[:, None])
    P = P.reshape(-1, 3)
    ray = P - eye
    ray /= np.linalg.norm(ray, axis=1, keepdims=True)
    P = P + rng.normal(0.0, sampling.noise, size=(len(P), 1)) * ray
    if hidden is not None:
        f = np.repeat(arclength(C) / arclength(C)[-1], per)
        P = P[(f < hidden[0]) | (f > hidden[1])]
    if sphere is not None:
        P = P[~_behind_sphere(P, eye, *sphere)]
    return finish(P, C, sampling.voxel, sampling.outliers, rng)


def _behind_sphere(P: np.ndarray, eye: np.ndarray, centre: np.ndarray, radius: float) -> np.ndarray:
    """(M,) whether the segment from eye to each point of P (M, 3) passes through the sphere."""
    oc = eye - centre
    d = P - eye
    dn = np.linalg.norm(d, axis=1)
    dh = d / dn[:, None]
    b = dh @ oc
    disc = b * b - (oc @ oc - radius**2)
    t_hit = -b - np.sqrt(np.maximum(disc, 0.0))
    return (disc > 0) & (t_hit > 0) & (t_hit < dn)


def sphere_over(C: np.ndarray, eye: np.ndarray, frac: float, radius: float, tube: float) -> np.ndarray:
    """Centre (3,) of a sphere of ``radius`` between the camera and the rope's point at arclength
    fraction ``frac``, 2 cm clear of a tube of radius ``tube``."""
    s = arclength(C)
    k = min(int(np.searchsorted(s, frac * s[-1])), len(C) - 1)
    return C[k] + (radius + tube + 0.02) * _unit(eye - C[k])


def finish(
    P: np.ndarray, C: np.ndarray, voxel: float, outliers: float, rng: np.random.Generator
) -> np.ndarray:
    """Voxel-downsample P (M, 3) and add ``outliers`` (a share of the result) uniform points in the
    bounding box of the centreline C (K, 3) grown by 10 cm."""
    if len(P):
        P = perception.voxel_downsample(P, voxel)[0]
    n_out = int(round(outliers * len(P) / (1 - outliers)))
    lo = C.min(axis=0) - 0.1
    hi = C.max(axis=0) + 0.1
    return np.concatenate([P, rng.uniform(lo, hi, size=(n_out, 3))], axis=0)


# --------------------------------------------------------------------------------------------
# Depth camera


@dataclass(frozen=True, eq=False)
class Camera:
    """Pinhole depth camera. eye: (3,) centre, world frame, m. R: (3, 3) optical frame (columns:
    x right, y down, z forward) in the world. fx, fy, cx, cy: intrinsics, pixels. width, height: pixels."""

    eye: np.ndarray
    R: np.ndarray
    fx: float
    fy: float
    cx: float
    cy: float
    width: int
    height: int

    @staticmethod
    def look_at(eye: np.ndarray, target: np.ndarray, width: int, height: int, hfov: float) -> Camera:
        """A camera at eye (3,) looking at target (3,), horizontal field of view hfov (rad), square
        pixels, principal point at the image centre; image rows run down the world's -z (or -y when
        looking straight down)."""
        eye = np.asarray(eye, dtype=float)
        f = _unit(np.asarray(target, dtype=float) - eye)
        up = np.array([0.0, 0.0, 1.0]) if abs(f[2]) < 0.99 else np.array([0.0, 1.0, 0.0])
        right = _unit(np.cross(f, up))
        down = np.cross(f, right)
        fx = 0.5 * width / math.tan(0.5 * hfov)
        return Camera(
            eye,
            np.column_stack([right, down, f]),
            fx,
            fx,
            0.5 * (width - 1),
            0.5 * (height - 1),
            width,
            height,
        )

    def camera_to_world(self) -> np.ndarray:
        """(4, 4) pose of the optical frame in the world."""
        T = np.eye(4)
        T[:3, :3] = self.R
        T[:3, 3] = self.eye
        return T

    def to_camera(self, P: np.ndarray) -> np.ndarray:
        """World points (M, 3) in the optical frame."""
        return (P - self.eye) @ self.R

    def project(self, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(u, v) pixel coordinates (M,) of world points (M, 3) and their depth z (M,)."""
        Q = self.to_camera(P)
        z = Q[:, 2]
        return np.stack([self.fx * Q[:, 0] / z + self.cx, self.fy * Q[:, 1] / z + self.cy], axis=1), z

    def in_view(self, P: np.ndarray, margin: float = 10.0) -> bool:
        uv, z = self.project(P)
        return bool(
            (z > 0.1).all()
            and (uv[:, 0] >= margin).all()
            and (uv[:, 0] <= self.width - 1 - margin).all()
            and (uv[:, 1] >= margin).all()
            and (uv[:, 1] <= self.height - 1 - margin).all()
        )


@dataclass(frozen=True)
class Render:
    """One depth image of the rope. depth: (H, W) along the optical axis, m, NaN where no rope is
    seen. cos: (H, W) cosine between the viewing ray and the surface normal there. frac: (H, W)
    arclength fraction of the rope seen there."""

    depth: np.ndarray
    cos: np.ndarray
    frac: np.ndarray


def render_depth(
    C: np.ndarray, radius: float, camera: Camera, spheres: tuple[tuple[np.ndarray, float], ...] = ()
) -> Render:
    """Ray-cast the tube of ``radius`` around C (K, 3) as one capsule per segment (C resampled every
    5 mm): the nearest hit of each pixel's ray, so a strand hides whatever lies behind it.
    spheres: (centre (3,), radius) occluders: a rope hit behind one is not seen."""
    C = resample(C, 0.005)
    s = arclength(C)
    frac_pts = s / s[-1]
    Q = camera.to_camera(C)
    A, Bq = Q[:-1], Q[1:]
    H, W = camera.height, camera.width
    z_min = np.minimum(A[:, 2], Bq[:, 2])
    ok = z_min > radius + 1e-3
    ua = camera.fx * A[:, 0] / A[:, 2] + camera.cx
    ub = camera.fx * Bq[:, 0] / Bq[:, 2] + camera.cx
    va = camera.fy * A[:, 1] / A[:, 2] + camera.cy
    vb = camera.fy * Bq[:, 1] / Bq[:, 2] + camera.cy
    rho = camera.fx * radius / np.where(ok, z_min - radius, 1.0) + 1.0
    u0 = np.clip(np.floor(np.minimum(ua, ub) - rho), 0, W - 1).astype(np.int64)
    u1 = np.clip(np.ceil(np.maximum(ua, ub) + rho), 0, W - 1).astype(np.int64)
    v0 = np.clip(np.floor(np.minimum(va, vb) - rho), 0, H - 1).astype(np.int64)
    v1 = np.clip(np.ceil(np.maximum(va, vb) + rho), 0, H - 1).astype(np.int64)
    nu = np.where(ok, u1 - u0 + 1, 0)
    nv = np.where(ok, v1 - v0 + 1, 0)
    counts = nu * nv
    cap = np.repeat(np.arange(len(A)), counts)
    off = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    iu = u0[cap] + off % nu[cap]
    iv = v0[cap] + off // nu[cap]
    d = np.stack([(iu - camera.cx) / camera.fx, (iv - camera.cy) / camera.fy, np.ones(len(iu))], axis=1)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    pa, pb = A[cap], Bq[cap]
    t, y = _ray_capsule(d, pa, pb, radius)
    hit = np.isfinite(t)
    for centre, R in spheres:
        c = camera.to_camera(np.asarray(centre, dtype=float)[None])[0]
        b = d @ c
        disc = b * b - (c @ c - R * R)
        ts = b - np.sqrt(np.maximum(disc, 0.0))
        hit &= ~((disc > 0) & (ts > 0) & (ts < t))
    pix = iv * W + iu
    t, y, d, pa, pb, cap, pix = t[hit], y[hit], d[hit], pa[hit], pb[hit], cap[hit], pix[hit]
    order = np.lexsort((t, pix))
    first = order[np.r_[True, pix[order][1:] != pix[order][:-1]]] if len(order) else order
    t, y, d, pa, pb, cap, pix = t[first], y[first], d[first], pa[first], pb[first], cap[first], pix[first]
    depth = np.full(H * W, np.nan)
    cosine = np.full(H * W, np.nan)
    frac = np.full(H * W, np.nan)
    depth[pix] = t * d[:, 2]
    axis_pt = pa + y[:, None] * (pb - pa)
    normal = _unit(t[:, None] * d - axis_pt)
    cosine[pix] = -np.einsum("md,md->m", d, normal)
    frac[pix] = frac_pts[cap] + y * (frac_pts[cap + 1] - frac_pts[cap])
    return Render(depth.reshape(H, W), cosine.reshape(H, W), frac.reshape(H, W))


def _ray_capsule(d: np.ndarray, pa: np.ndarray, pb: np.ndarray, r: float) -> tuple[np.ndarray, np.ndarray]:
    """First hit t (M,) of rays from the origin along unit d (M, 3) with capsules pa-pb (M, 3) of
    radius r (inf: none), and the hit's position along the axis as a share y in [0, 1] of pa-pb."""
    ba = pb - pa
    oa = -pa
    baba = np.einsum("md,md->m", ba, ba)
    bard = np.einsum("md,md->m", ba, d)
    baoa = np.einsum("md,md->m", ba, oa)
    rdoa = np.einsum("md,md->m", d, oa)
    oaoa = np.einsum("md,md->m", oa, oa)
    a = baba - bard * bard
    b = baba * rdoa - baoa * bard
    c = baba * oaoa - baoa * baoa - r * r * baba
    h = b * b - a * c
    t = np.full(len(d), np.inf)
    body = (h >= 0) & (a > 1e-12)
    tb = np.where(body, (-b - np.sqrt(np.maximum(h, 0.0))) / np.where(a > 1e-12, a, 1.0), np.inf)
    yb = baoa + tb * bard
    body &= (yb > 0) & (yb < baba) & (tb > 0)
    t[body] = tb[body]
    # caps: the sphere at the end the hit falls beyond
    rest = ~body
    oc = np.where((yb <= 0)[:, None], oa, -pb)
    bc = np.einsum("md,md->m", d, oc)
    cc = np.einsum("md,md->m", oc, oc) - r * r
    hc = bc * bc - cc
    tc = -bc - np.sqrt(np.maximum(hc, 0.0))
    cap_hit = rest & (hc > 0) & (tc > 0)
    t[cap_hit] = tc[cap_hit]
    y = np.clip(np.einsum("md,md->m", t[:, None] * d - pa, ba) / baba, 0.0, 1.0)
    return t, np.where(np.isfinite(t), y, 0.0)


@dataclass(frozen=True)
class DepthNoise:
    """What a depth camera does to the rendered depth. a, b: sigma(z) = a + b z^2, m (z in m).
    dropout: share of rope pixels with no return. grazing: pixels whose ray meets the surface with
    cos(incidence) below this return nothing. quantum: depth step, m."""

    a: float = 0.001
    b: float = 0.002
    dropout: float = 0.05
    grazing: float = 0.15
    quantum: float = 0.001


def depth_cloud(
    render: Render,
    camera: Camera,
    noise: DepthNoise,
    rng: np.random.Generator,
    hidden: tuple[float, float] | None = None,
) -> np.ndarray:
    """World points (M, 3) of the rope pixels of ``render`` with ``noise`` applied, back-projected.
    hidden: (f0, f1) arclength fractions of the rope whose pixels are removed."""
    z = render.depth.copy()
    seen = np.isfinite(z)
    z[seen] += rng.normal(0.0, 1.0, size=int(seen.sum())) * (noise.a + noise.b * z[seen] ** 2)
    drop = seen & (rng.uniform(size=z.shape) < noise.dropout)
    drop |= seen & (render.cos < noise.grazing)
    if hidden is not None:
        drop |= seen & (render.frac >= hidden[0]) & (render.frac <= hidden[1])
    z[drop] = np.nan
    if noise.quantum > 0:
        z = np.round(z / noise.quantum) * noise.quantum
    P, _ = perception.depth_to_points(z, camera.fx, camera.fy, camera.cx, camera.cy)
    return perception.transform_points(P, camera.camera_to_world()) if len(P) else P.reshape(0, 3)


# --------------------------------------------------------------------------------------------
# Drawn placements


def draw_camera(
    rng: np.random.Generator, points: np.ndarray, clearance: float = 0.4
) -> tuple[np.ndarray, np.ndarray]:
    """(eye, target): a camera centre and the point it looks at, for a rope whose positions over a
    clip are points (M, 3) (z up). The target is the points' bounding-box centre moved up to 25 cm
    sideways; the eye 0.8-1.6 m from it, 35-90 degrees above the horizontal, any azimuth, and at
    least ``clearance`` from every point (drawn again otherwise)."""
    lo, hi = points.min(axis=0), points.max(axis=0)
    centre = 0.5 * (lo + hi)
    for _ in range(1000):
        rad, ang = 0.25 * math.sqrt(rng.uniform()), rng.uniform(0.0, 2 * math.pi)
        target = centre + np.array([rad * math.cos(ang), rad * math.sin(ang), 0.0])
        el = math.radians(rng.uniform(35.0, 90.0))
        az = rng.uniform(0.0, 2 * math.pi)
        dist = rng.uniform(0.8, 1.6)
        eye = target + dist * np.array(
            [math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)]
        )
        if np.linalg.norm(points - eye, axis=1).min() >= clearance:
            return eye, target
    raise RuntimeError("no camera placement clear of the rope")


RESOLUTIONS = ((640, 480), (848, 480), (1280, 720))


def draw_depth_camera(rng: np.random.Generator, points: np.ndarray) -> Camera:
    """A :class:`Camera` placed by :func:`draw_camera` with drawn intrinsics (640 x 480, 848 x 480
    or 1280 x 720; horizontal field of view 58-87 degrees), moved back along its axis by 10 %
    steps until all the points (M, 3) are in view."""
    eye, target = draw_camera(rng, points)
    width, height = RESOLUTIONS[int(rng.integers(len(RESOLUTIONS)))]
    hfov = math.radians(rng.uniform(58.0, 87.0))
    for _ in range(40):
        cam = Camera.look_at(eye, target, width, height, hfov)
        if cam.in_view(points):
            return cam
        eye = target + 1.1 * (eye - target)
    return cam
