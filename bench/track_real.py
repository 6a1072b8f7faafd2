"""Tracking accuracy and speed on real rope motion, ropecpd.Tracker beside the paper's estimator.

DEFORM (../shared/data/deform): motion-capture markers on three real ropes. Each frame is turned
into a cloud the way a depth camera above the rope would see it: a tube of ``--radius`` around a
cubic spline through the markers, only its half facing the camera (samples uniform across the
projected width), ~3 mm noise along the viewing ray, 1 cm voxels, 5 % uniform outliers, and
optionally a 12 cm sphere between camera and rope sliding along the rope's middle third. Markers
are scored against the tracked chain at their arclength fraction in the first frame.

realsense_rope (../shared/data/realsense_rope): twelve real D435 clouds; initialize on the first,
track all, report the median node-to-cloud distance and the distance to the author's reference
nodes (their tracker's output, not ground truth).

Peer, in the same run: the paper's estimator (Section IV-A) on pycpd, each set normalised to zero
mean and unit variance, beta=2, alpha (lambda)=3, w (mu)=0.1, pycpd's default stopping.

With ``--protocols a b c`` every rope, rate and condition is then run again under each protocol,
ropecpd.Tracker built with no hints (``Tracker(50)``) and told the camera centre and rope radius,
beside the paper's estimator, one line per row (bench/clouds.py makes the clouds):

a. today's synthesis (camera 1 m above the clip's centre, radius ``--radius``);
b. camera placement, rope radius, surface sampling, noise, voxels and outliers drawn per clip;
c. a depth image of the tube rendered per clip (pinhole camera drawn as in b, self-occlusion,
   depth noise, dropouts, quantisation), back-projected to points.

Conditions: clear; sphere (the 12 cm sphere above); quarter (a quarter of the rope's length hidden
in its middle, sliding from fractions 1/4-1/2 to 1/2-3/4 over the clip; no depth image given).
Each clip's scene is drawn from (seed, protocol, rope, clip), each frame's noise from (seed,
protocol, rope, clip, rate, condition): a row does not depend on which others are run.

    .venv/bin/python bench/track_real.py            # eval clips of the three ropes, today's table
    .venv/bin/python bench/track_real.py --quick    # 3 clips per rope
    .venv/bin/python bench/track_real.py --no-legacy --quick --protocols a b c
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass
from pathlib import Path

# one BLAS thread for both estimators (as bench/cpd_speed.py): small dense solves in a
# multithreaded OpenBLAS stall on a busy machine, and a tracker shares its cores anyway
os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import clouds  # noqa: E402

import ropecpd  # noqa: E402
from ropecpd.initialize import resample_chain  # noqa: E402
from ropecpd.tracker import CROSSING, PLAIN  # noqa: E402

DATA = Path(__file__).resolve().parents[2] / "shared" / "data"
N_NODES = 50


# --------------------------------------------------------------------------------------------
# Cloud synthesis (bench/clouds.py)


def centreline(markers: np.ndarray, step: float = 0.002) -> np.ndarray:
    return clouds.spline_centreline(markers, step)


marker_fractions = clouds.marker_fractions


@dataclass(frozen=True)
class Scene:
    camera: np.ndarray  # (3,)
    sampling: clouds.Sampling = clouds.Sampling()
    sphere_radius: float = 0.06


def synth_cloud(
    markers: np.ndarray, scene: Scene, rng: np.random.Generator, occluder: float | None
) -> np.ndarray:
    """Protocol a: cloud (M, 3) of the half of a tube around the marker spline that faces the camera.

    occluder: arclength fraction of the rope under the sphere's centre, or None.
    """
    C = centreline(markers)
    sphere = None
    if occluder is not None:
        sphere = (
            clouds.sphere_over(C, scene.camera, occluder, scene.sphere_radius, scene.sampling.radius),
            scene.sphere_radius,
        )
    return clouds.seen_half_cloud(C, scene.camera, scene.sampling, rng, sphere=sphere)


# --------------------------------------------------------------------------------------------
# Scoring


def points_at_fractions(nodes: np.ndarray, frac: np.ndarray) -> np.ndarray:
    seg = np.linalg.norm(np.diff(nodes, axis=0), axis=1)
    s = np.concatenate([[0.0], np.cumsum(seg)])
    q = frac * s[-1]
    return np.stack([np.interp(q, s, nodes[:, d]) for d in range(3)], axis=1)


def marker_errors(nodes: np.ndarray, markers: np.ndarray, frac: np.ndarray) -> np.ndarray:
    return np.linalg.norm(points_at_fractions(nodes, frac) - markers, axis=1)


# --------------------------------------------------------------------------------------------
# Estimators


class PaperEstimator:
    """Section IV-A on pycpd: register X_{t-1} to Y_t with both sets normalised, then denormalise."""

    def __init__(self, nodes: np.ndarray):
        self.nodes = nodes.copy()

    def update(self, cloud: np.ndarray) -> np.ndarray:
        from pycpd import DeformableRegistration

        mx, my = self.nodes.mean(axis=0), cloud.mean(axis=0)
        sx = math.sqrt(np.mean(np.sum((self.nodes - mx) ** 2, axis=1)))
        sy = math.sqrt(np.mean(np.sum((cloud - my) ** 2, axis=1)))
        reg = DeformableRegistration(
            X=(cloud - my) / sy, Y=(self.nodes - mx) / sx, alpha=3.0, beta=2.0, w=0.1
        )
        TY, _ = reg.register()
        out = TY * sy + my
        if np.isfinite(out).all():
            self.nodes = out
        return self.nodes.copy()


def make_tracker(camera: np.ndarray, radius: float, **config: object) -> ropecpd.Tracker:
    return ropecpd.Tracker(N_NODES, radius=radius, camera=tuple(float(c) for c in camera), **config)


def run_clip(est, ys: list[np.ndarray]) -> tuple[list[np.ndarray], list[float], int]:
    out, times, flagged = [], [], 0
    for Y in ys:
        t0 = time.process_time()  # CPU time: the machine is shared, wall time counts other jobs
        nodes = est.update(Y)
        times.append(time.process_time() - t0)
        q = getattr(est, "quality", None)
        flagged += int(q is not None and not q.ok)
        out.append(nodes)
    return out, times, flagged


# --------------------------------------------------------------------------------------------
# DEFORM


@dataclass
class Row:
    errors: list[np.ndarray]  # per frame (K,) marker errors, metres
    times: list[float]
    flagged: int = 0

    def summary(self) -> tuple[float, float, int, float, int]:
        E = np.concatenate([e[None] for e in self.errors])
        return (
            float(E.mean()),
            float(np.percentile(E, 95)),
            int((E.max(axis=1) > 0.05).sum()),
            float(np.median(self.times)),
            len(E),
        )


def deform(args: argparse.Namespace) -> dict:
    results: dict = {}
    rng = np.random.default_rng(args.seed)
    trace = None
    for rope in args.ropes:
        data = np.load(DATA / "deform" / f"{rope}.npz")
        clips = data[args.split].astype(np.float64)
        rate = float(data["rate_hz"])
        if args.clips:
            clips = clips[: args.clips]
        for hz in args.rates:
            idx = np.round(np.arange(0, clips.shape[1], rate / hz)).astype(int)
            idx = idx[idx < clips.shape[1]]
            for occl in (False, True):
                names = ("ours", "ours_init", "ours X", "ours plain", "pycpd") if args.crossing else None
                rows = {k: Row([], []) for k in names or ("ours", "ours_init", "pycpd")}
                for ci, clip in enumerate(clips):
                    frames = clip[idx]
                    top = frames.reshape(-1, 3)
                    camera = np.array([top[:, 0].mean(), top[:, 1].mean(), top[:, 2].max() + 1.0])
                    scene = Scene(camera=camera, sampling=clouds.Sampling(radius=args.radius))
                    frac = marker_fractions(frames[0])
                    fr_occ = np.linspace(1 / 3, 2 / 3, len(frames)) if occl else [None] * len(frames)
                    ys = [synth_cloud(m, scene, rng, o) for m, o in zip(frames, fr_occ, strict=True)]
                    start = resample_chain(centreline(frames[0], 0.0005), N_NODES)
                    ests = {}
                    tr = make_tracker(camera, args.radius)
                    tr.reset(start)
                    ests["ours"] = tr
                    tr2 = make_tracker(camera, args.radius)
                    try:
                        init = tr2.initialize(ys[0])
                        if np.linalg.norm(init[0] - frames[0][0]) > np.linalg.norm(init[-1] - frames[0][0]):
                            tr2.reset(init[::-1].copy(), tr2.rest_length)
                        ests["ours_init"] = tr2
                    except ValueError as exc:
                        print(f"  initialize failed on {rope} clip {ci}: {exc}")
                    if args.crossing:  # through crossings on and off, whatever the default
                        for name, kw in (("ours X", CROSSING), ("ours plain", PLAIN)):
                            ests[name] = make_tracker(camera, args.radius, **kw)
                            ests[name].reset(start)
                    if not args.no_peer:
                        ests["pycpd"] = PaperEstimator(start)
                    for name, est in ests.items():
                        nodes, times, flagged = run_clip(est, ys)
                        errs = [marker_errors(n, m, frac) for n, m in zip(nodes, frames, strict=True)]
                        rows[name].errors += errs
                        rows[name].times += times
                        rows[name].flagged += flagged
                        if trace is None and ci == 0 and hz == args.rates[0] and occl and name == "pycpd":
                            pass
                        if ci == 0 and occl and hz == args.rates[-1] and rope == args.ropes[0]:
                            trace = trace or {}
                            trace[name] = np.array([e.mean() for e in errs])
                            trace["t"] = idx / rate
                results[(rope, hz, occl)] = rows
                print_row(rope, hz, occl, rows)
    results["trace"] = trace
    summary(results)
    return results


def summary(results: dict) -> None:
    """Targets of issue 3, per rope, rate and occlusion (ropecpd.Tracker started from the markers)."""
    print(
        "\ntargets: mean <= 0.7 cm (0.9 cm occluded), no frame with a marker > 5 cm off, "
        ">= 5x faster than pycpd"
    )
    for key, rows in results.items():
        if key == "trace" or not rows["ours"].errors:
            continue
        rope, hz, occl = key
        mean, _, over, t, _ = rows["ours"].summary()
        peer = np.median(rows["pycpd"].times) if rows["pycpd"].times else math.nan
        ok_mean = mean <= (0.009 if occl else 0.007)
        sp = peer / t
        verdict = "met" if ok_mean and over == 0 and sp >= 5 else "SHORT"
        print(
            f"  {rope} {hz:2d} Hz {'occluded' if occl else 'clear   '}: mean {mean * 100:.2f} cm "
            f"{'ok' if ok_mean else 'over'}, >5 cm {over}, speed-up {sp:.1f}x -> {verdict}"
        )


HEADER = (
    f"{'rope':5} {'Hz':>3} {'occl':>4} | {'estimator':10} {'frames':>6} {'mean cm':>8} {'p95 cm':>7} "
    f"{'>5cm':>5} {'flag':>5} {'ms/frame':>9} {'speed-up':>8}"
)


def print_row(rope: str, hz: int, occl: bool, rows: dict) -> None:
    peer_t = np.median(rows["pycpd"].times) if rows["pycpd"].times else math.nan
    for name, row in rows.items():
        if not row.errors:
            continue
        mean, p95, over, t, n = row.summary()
        sp = peer_t / t if name != "pycpd" else 1.0
        occ = "yes" if occl else "no"
        print(
            f"{rope:5} {hz:3d} {occ:>4} | {name:10} {n:6d} {mean * 100:8.2f} {p95 * 100:7.2f} "
            f"{over:5d} {row.flagged:5d} {t * 1e3:9.3f} {sp:7.1f}x",
            flush=True,
        )


# --------------------------------------------------------------------------------------------
# Protocols a, b, c under three conditions, no hints beside told


PROTOCOLS = {
    "a": "half tube seen from straight above (the first table), 3 mm noise, 1 cm voxels, 5 % outliers",
    "b": "camera drawn per clip (35-90 deg elevation, 0.8-1.6 m, aimed up to 25 cm off the rope's "
    "centre), radius 4-12 mm, surface samples uniform in width or angle within 60-90 deg, 4-20 per "
    "2 mm, noise 1-5 mm, voxels 0.6-1.5 cm, outliers 0-10 %",
    "c": "depth image rendered per clip (camera drawn as b; 640x480, 848x480 or 1280x720, 58-87 deg "
    "field of view), self-occlusion, depth noise a + b z^2 (a 0.5-2 mm, b 1-4 mm/m^2), dropouts "
    "0-15 %, no return below cos 0.05-0.3 incidence, 1 mm steps, voxels 0.6-1.5 cm, outliers 0-10 %",
}
CONDITIONS = ("clear", "sphere", "quarter")
ESTIMATORS = ("no hints", "camera", "told", "pycpd")
"""Trackers built with no hints, told the camera only (the radius read off the clouds), told the
camera and the radius; the paper's estimator on pycpd."""


@dataclass(frozen=True)
class ClipScene:
    """One clip's camera and rope. eye: camera centre (3,). radius: the tube's. sampling: surface
    samples (protocols a, b). camera, noise, voxel, outliers: depth rendering (protocol c)."""

    eye: np.ndarray
    radius: float
    sampling: clouds.Sampling | None = None
    camera: clouds.Camera | None = None
    noise: clouds.DepthNoise | None = None
    voxel: float = 0.01
    outliers: float = 0.05


def draw_scene(protocol: str, frames: np.ndarray, rng: np.random.Generator, radius: float) -> ClipScene:
    """The clip's scene under ``protocol``, drawn from rng (a: fixed, camera 1 m above the clip)."""
    pts = frames.reshape(-1, 3)
    if protocol == "a":
        eye = np.array([pts[:, 0].mean(), pts[:, 1].mean(), pts[:, 2].max() + 1.0])
        return ClipScene(eye, radius, sampling=clouds.Sampling(radius=radius))
    r = rng.uniform(0.004, 0.012)
    if protocol == "b":
        eye, _ = clouds.draw_camera(rng, pts)
        sampling = clouds.Sampling(
            radius=r,
            noise=rng.uniform(0.001, 0.005),
            voxel=rng.uniform(0.006, 0.015),
            outliers=rng.uniform(0.0, 0.10),
            per=int(rng.integers(4, 21)),
            law=("width", "angle")[int(rng.integers(2))],
            max_angle=math.radians(rng.uniform(60.0, 90.0)),
        )
        return ClipScene(eye, r, sampling=sampling)
    if protocol == "c":
        cam = clouds.draw_depth_camera(rng, pts)
        noise = clouds.DepthNoise(
            a=rng.uniform(0.0005, 0.002),
            b=rng.uniform(0.001, 0.004),
            dropout=rng.uniform(0.0, 0.15),
            grazing=rng.uniform(0.05, 0.3),
        )
        return ClipScene(
            cam.eye,
            r,
            camera=cam,
            noise=noise,
            voxel=rng.uniform(0.006, 0.015),
            outliers=rng.uniform(0.0, 0.10),
        )
    raise ValueError(f"unknown protocol {protocol!r}")


def scene_cloud(
    scene: ClipScene, markers: np.ndarray, condition: str, t: float, rng: np.random.Generator
) -> np.ndarray:
    """The cloud of one frame; t in [0, 1] is the frame's place in the clip (the occluders slide with it).

    sphere: a 12 cm sphere between camera and rope over the point at fraction 1/3 .. 2/3;
    quarter: the rope's arclength fractions c -+ 1/8 hidden, c = 3/8 .. 5/8."""
    C = centreline(markers)
    sphere = hidden = None
    if condition == "sphere":
        R = 0.06
        sphere = (clouds.sphere_over(C, scene.eye, 1 / 3 + t / 3, R, scene.radius), R)
    elif condition == "quarter":
        c = 3 / 8 + t / 4
        hidden = (c - 1 / 8, c + 1 / 8)
    elif condition != "clear":
        raise ValueError(f"unknown condition {condition!r}")
    if scene.camera is None:
        return clouds.seen_half_cloud(C, scene.eye, scene.sampling, rng, sphere=sphere, hidden=hidden)
    render = clouds.render_depth(C, scene.radius, scene.camera, spheres=(sphere,) if sphere else ())
    P = clouds.depth_cloud(render, scene.camera, scene.noise, rng, hidden=hidden)
    return clouds.finish(P, C, scene.voxel, scene.outliers, rng)


def protocols(args: argparse.Namespace) -> dict:
    """Every rope, rate and condition under each protocol in args.protocols; no hints, told, pycpd."""
    results: dict = {}
    for protocol in args.protocols:
        t0 = time.perf_counter()
        print(f"\nprotocol {protocol}: {PROTOCOLS[protocol]}")
        print(PROTOCOL_HEADER)
        for ri, rope in enumerate(args.ropes):
            data = np.load(DATA / "deform" / f"{rope}.npz")
            clips = data[args.split].astype(np.float64)
            rate = float(data["rate_hz"])
            if args.clips:
                clips = clips[: args.clips]
            pid = "abc".index(protocol)
            scenes = [
                draw_scene(protocol, clip, np.random.default_rng([args.seed, pid, ri, ci]), args.radius)
                for ci, clip in enumerate(clips)
            ]
            for hz in args.rates:
                idx = np.round(np.arange(0, clips.shape[1], rate / hz)).astype(int)
                idx = idx[idx < clips.shape[1]]
                for ki, cond in enumerate(CONDITIONS):
                    rows = {k: Row([], []) for k in ESTIMATORS}
                    for ci, clip in enumerate(clips):
                        frames = clip[idx]
                        scene = scenes[ci]
                        rng = np.random.default_rng([args.seed, pid, ri, ci, hz, ki])
                        ts = np.linspace(0.0, 1.0, len(frames))
                        ys = [scene_cloud(scene, m, cond, t, rng) for m, t in zip(frames, ts, strict=True)]
                        frac = marker_fractions(frames[0])
                        start = resample_chain(centreline(frames[0], 0.0005), N_NODES)
                        ests = {
                            "no hints": ropecpd.Tracker(N_NODES),
                            "camera": ropecpd.Tracker(N_NODES, camera=tuple(float(c) for c in scene.eye)),
                            "told": make_tracker(scene.eye, scene.radius),
                        }
                        for tr in ests.values():
                            tr.reset(start)
                        if not args.no_peer:
                            ests["pycpd"] = PaperEstimator(start)
                        for name, est in ests.items():
                            nodes, times, flagged = run_clip(est, ys)
                            rows[name].errors += [
                                marker_errors(n, m, frac) for n, m in zip(nodes, frames, strict=True)
                            ]
                            rows[name].times += times
                            rows[name].flagged += flagged
                    results[(protocol, rope, hz, cond)] = rows
                    print_protocol_row(protocol, rope, hz, cond, rows)
        print_protocol_summary(protocol, results)
        print(f"protocol {protocol}: {time.perf_counter() - t0:.0f} s")
    return results


PROTOCOL_HEADER = (
    f"{'':1} {'':5} {'':>3} {'':7} {'':>6} |{'no hints':^29}|{'camera only':^29}|{'told':^29}|"
    f"{'pycpd (paper)':^24}\n"
    f"{'':1} {'rope':5} {'Hz':>3} {'cond':7} {'frames':>6} |"
    + "|".join(f" {'mean':>5} {'p95':>5} {'>5cm':>4} {'ms':>6} {'x':>5} " for _ in ESTIMATORS[:3])
    + f"| {'mean':>5} {'p95':>5} {'>5cm':>4} {'ms':>6}"
)


def print_protocol_row(protocol: str, rope: str, hz: int, cond: str, rows: dict) -> None:
    """One line: frames, then per estimator mean and 95th percentile (cm), frames with a marker
    over 5 cm, median CPU ms per frame and the speed-up over pycpd."""
    peer_t = np.median(rows["pycpd"].times) if rows["pycpd"].times else math.nan
    n = len(rows["told"].errors)
    parts = []
    for name in ESTIMATORS:
        row = rows[name]
        if not row.errors:
            parts.append(f" {'-':>5} {'-':>5} {'-':>4} {'-':>6} ")
            continue
        mean, p95, over, t, _ = row.summary()
        cell = f" {mean * 100:5.2f} {p95 * 100:5.2f} {over:4d} {t * 1e3:6.2f}"
        parts.append(cell + (f" {peer_t / t:4.1f}x " if name != "pycpd" else ""))
    print(f"{protocol:1} {rope:5} {hz:3d} {cond:7} {n:6d} |" + "|".join(parts), flush=True)


def print_protocol_summary(protocol: str, results: dict) -> None:
    """Per condition over ropes and rates: mean error, worst row's mean, frames over 5 cm, and the
    no-hint tracker's worst excess over the told one (issue 16: at most 0.2 cm on every row)."""
    for cond in CONDITIONS:
        keys = [k for k in results if k[0] == protocol and k[3] == cond]
        if not keys:
            continue
        parts = []
        for name in ESTIMATORS:
            rows = [results[k][name] for k in keys if results[k][name].errors]
            if not rows:
                continue
            means = [r.summary()[0] for r in rows]
            E = np.concatenate([np.concatenate(r.errors) for r in rows])  # ropes differ in markers
            frames = sum(len(r.errors) for r in rows)
            over = sum(r.summary()[2] for r in rows)
            worst = max(means) * 100
            parts.append(
                f"{name} {E.mean() * 100:.2f} cm (worst row {worst:.2f}), {over}/{frames} frames > 5 cm"
            )
        told = {k: results[k]["told"].summary()[0] for k in keys}
        gap = max(results[k]["no hints"].summary()[0] - told[k] for k in keys)
        cam_gap = max(results[k]["camera"].summary()[0] - told[k] for k in keys)
        print(
            f"  {protocol} {cond:7}: "
            + "; ".join(parts)
            + f"; worst row minus told: no hints {gap * 100:+.2f} cm, camera only {cam_gap * 100:+.2f} cm"
        )


# --------------------------------------------------------------------------------------------
# realsense_rope


def realsense() -> None:
    from scipy.spatial import cKDTree

    folder = DATA / "realsense_rope"
    files = sorted(folder.glob("frame_*.npz"))
    if not files:
        print("realsense_rope: no data")
        return
    frames = [np.load(f) for f in files]
    ref0 = frames[0]["reference_nodes"].astype(float)
    n = len(ref0)
    tr = ropecpd.Tracker(n, radius=0.005, camera=(0.0, 0.0, 0.0))  # camera frame: camera at the origin
    t0 = time.perf_counter()
    init = tr.initialize(frames[0]["points"])
    t_init = time.perf_counter() - t0
    if np.linalg.norm(init[0] - ref0[0]) > np.linalg.norm(init[-1] - ref0[0]):
        tr.reset(init[::-1].copy(), tr.rest_length)
    print(
        f"\nrealsense_rope: initialize on frame 0 ({len(frames[0]['points'])} points): "
        f"{t_init * 1e3:.1f} ms, rope length {tr.rest_length:.3f} m, {n} nodes"
    )
    print(
        f"{'frame':>5} {'points':>6} {'ms':>7} {'node-cloud mm (median)':>23} "
        f"{'to reference mm (mean)':>23} {'to ref. line mm (med)':>22} {'ref. length m':>13} {'ok':>3}"
    )
    dists, refd = [], []
    for i, f in enumerate(frames):
        P = f["points"].astype(float)
        t0 = time.perf_counter()
        nodes = tr.update(P)
        dt = time.perf_counter() - t0
        d = float(np.median(cKDTree(P).query(nodes)[0]))
        dists.append(d)
        r = ""
        if "reference_nodes" in f.files:
            R = f["reference_nodes"].astype(float)
            # reference chains differ in count (34 in frame 005): compare at equal arclength fractions
            Rr = resample_chain(R, n)
            # the reference's end order flips between frames: compare with either end first
            e = float(
                min(
                    np.mean(np.linalg.norm(nodes - Rr, axis=1)),
                    np.mean(np.linalg.norm(nodes - Rr[::-1], axis=1)),
                )
            )
            refd.append(e)
            # distance of the reference nodes to our chain's polyline: fair even where the reference
            # is missing part of the rope (frame 005: 34 nodes, 0.92 m, 667 cloud points > 3 cm away)
            from ropecpd.initialize import polyline_distance

            line = float(np.median(polyline_distance(R, nodes)))
            ref_len = float(np.linalg.norm(np.diff(R, axis=0), axis=1).sum())
            r = f"{e * 1e3:.1f}"
            extra = f"{line * 1e3:22.1f} {ref_len:13.3f}"
        else:
            extra = f"{'':22} {'':13}"
        q = tr.quality
        ok = "yes" if q.ok else "no"
        print(f"{i:5d} {len(P):6d} {dt * 1e3:7.1f} {d * 1e3:23.1f} {r:>23} {extra} {ok:>3}")
    print(
        f"median node-to-cloud distance {np.median(dists) * 1e3:.1f} mm; mean distance to reference "
        f"{np.mean(refd) * 1e3:.1f} mm over {len(refd)} frames"
    )


def plot(trace: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 2.6), dpi=100)
    for name, label in (("ours", "ropecpd.Tracker"), ("pycpd", "paper estimator (pycpd)")):
        if name in trace:
            ax.plot(trace["t"], trace[name] * 100, label=label)
    ax.set_xlabel("time (s)")
    ax.set_ylabel("mean marker error (cm)")
    ax.set_title("DEFORM eval clip, 12 cm sphere sliding along the middle third")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path)
    print(f"\nplot: {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="3 clips per rope")
    ap.add_argument("--clips", type=int, default=0, help="clips per rope (0: all)")
    ap.add_argument("--split", default="eval", choices=("eval", "train"))
    ap.add_argument("--ropes", nargs="+", default=["DLO1", "DLO2", "DLO3"])
    ap.add_argument("--rates", nargs="+", type=int, default=[30, 10])
    ap.add_argument("--radius", type=float, default=0.008)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument(
        "--crossing",
        action="store_true",
        help="add rows started from the markers with ropecpd.tracker.CROSSING (ours X) and without "
        "(ours plain)",
    )
    ap.add_argument("--no-realsense", action="store_true")
    ap.add_argument(
        "--protocols",
        nargs="*",
        default=[],
        choices=sorted(PROTOCOLS),
        help="after today's table, every row under these protocols: no hints, told, pycpd",
    )
    ap.add_argument("--no-legacy", action="store_true", help="skip today's table (and realsense)")
    default_plot = Path(__file__).resolve().parents[1] / "docs" / "tracking_error.png"
    ap.add_argument("--plot", default=str(default_plot))
    args = ap.parse_args()
    if args.quick and not args.clips:
        args.clips = 3
    if not (DATA / "deform").is_dir():
        sys.exit(f"no data at {DATA}: this benchmark reads ../shared/data")
    t_start = time.perf_counter()
    print(
        "times: median CPU time of this process per frame (one BLAS thread), both estimators in this run; "
        f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}"
    )
    if not args.no_legacy:
        print(HEADER)
        res = deform(args)
        if res.get("trace") and args.plot:
            plot(res["trace"], Path(args.plot))
        if not args.no_realsense:
            realsense()
    if args.protocols:
        protocols(args)
    print(
        f"\nbenchmark time {time.perf_counter() - t_start:.0f} s; load average "
        f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}"
    )


if __name__ == "__main__":
    main()
