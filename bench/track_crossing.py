"""Tracking a rope through its own crossings: the six shapes of the paper's Fig. 8 (V, N, M, circle,
half knot, knot), ropecpd.Tracker with no hints and told the camera and radius, beside the paper's
estimator on pycpd, in the same run.

Two ways of making the sequences (bench/crossings.py draws the motions):

* geometric: a 1 m rope (radius 4-10 mm, drawn) moved from nearly straight into the shape, no node
  faster than 1.5-3 cm a frame (drawn), strands passing over one another (the upper lifted by a
  rope diameter where they cross), held 15 frames at the end. Seen from straight above by a depth
  camera (bench/clouds.py: ray-cast, self-occlusion, so the lower strand is hidden under the upper;
  0.8-1.3 m up, 58-87 degree field of view, depth noise, dropouts, voxels, outliers; all drawn).
  Truth: 50 nodes end to end along the centreline.
* cell: the same motions laid frame by frame into the simulated cell's rope (app.sim.SimCell, rope
  radius 8 mm): ``reset(nodes=...)`` lays a rope flat only (crossing strands are pushed apart in
  the plane), so each frame the bench puts the 50 capsules at the frame's 3D centres, the upper
  strand on the lower, lets physics run 1/30 s, and takes the capsule centres as truth and the
  cell's own camera cloud. Told = the cell's ``tracking_hints`` (radius, camera, end inset).

No depth image is given to the trackers. Each starts from the truth of the first frame. Scores per
shape, over the draws: node i against truth node i (the order along the rope counts): mean, 95th
percentile, frames with any node more than 5 cm off; order: frames where some tracked node's
nearest truth node is more than 3 nodes from its own index; over/under: at each crossing of the
truth (plan view, the upper strand at least a radius above the lower), whether the tracked chain's
points at the two strands' node positions lie at least one rope radius apart the right way up
(share of crossing-frames right, frames with any wrong). ``initialize`` on the last frame's cloud
(the rope crossing itself; ends matched to the truth either way round): mean error and the order.

    .venv/bin/python bench/track_crossing.py               # 3 geometric draws and 1 cell draw per shape
    .venv/bin/python bench/track_crossing.py --draws 1 --no-cell
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

import clouds  # noqa: E402
import crossings  # noqa: E402
from track_real import PaperEstimator, run_clip  # noqa: E402

import ropecpd  # noqa: E402
from ropecpd.tracker import CROSSING  # noqa: E402

N_NODES = 50
ORDER_TOL = 3
ESTIMATORS = ("no hints", "told", "pycpd", "init none", "init told")
"""Started from the truth of the first frame: no hints, told the camera and radius, the paper's
estimator; started by ``initialize`` on the first frame whose truth crosses itself (the rope
already crossed): no hints, told."""


# --------------------------------------------------------------------------------------------
# Scores


def truth_crossings(X: np.ndarray, radius: float) -> list[tuple[float, float]]:
    """Crossings of the truth nodes X (N, 3) in plan view with the upper strand at least ``radius``
    above the lower: (upper, lower) positions as fractional node indices."""
    out = []
    s = np.arange(len(X), dtype=float)
    for i, j, u, v in crossings.plan_crossings(X[:, :2], s):
        a, b = i + u, j + v
        za, zb = np.interp(a, s, X[:, 2]), np.interp(b, s, X[:, 2])
        if abs(za - zb) >= radius:
            out.append((a, b) if za > zb else (b, a))
    return out


def at_index(X: np.ndarray, f: float) -> np.ndarray:
    """The chain X (N, 3) at fractional node index f."""
    i = min(int(f), len(X) - 2)
    return X[i] + (f - i) * (X[i + 1] - X[i])


@dataclass
class Score:
    """Per-frame scores of one estimator over one or more sequences."""

    errors: list[np.ndarray] = field(default_factory=list)  # (N,) node errors per frame, m
    order_bad: list[bool] = field(default_factory=list)
    worst_shift: int = 0
    cross_right: int = 0
    cross_total: int = 0
    cross_bad_frames: int = 0
    times: list[float] = field(default_factory=list)

    def add(self, est: np.ndarray, truth: np.ndarray, radius: float) -> None:
        self.errors.append(np.linalg.norm(est - truth, axis=1))
        j = np.argmin(np.linalg.norm(est[:, None] - truth[None], axis=2), axis=1)
        shift = int(np.abs(j - np.arange(len(est))).max())
        self.worst_shift = max(self.worst_shift, shift)
        self.order_bad.append(shift > ORDER_TOL)
        bad = False
        for up, low in truth_crossings(truth, radius):
            self.cross_total += 1
            ok = at_index(est, up)[2] - at_index(est, low)[2] >= radius
            self.cross_right += int(ok)
            bad |= not ok
        self.cross_bad_frames += int(bad)

    def line(self, peer_t: float) -> str:
        E = np.stack(self.errors)
        t = float(np.median(self.times)) if self.times else math.nan
        ou = f"{self.cross_right}/{self.cross_total}" if self.cross_total else "-"
        sp = f"{peer_t / t:5.1f}x" if np.isfinite(peer_t) and peer_t != t else f"{'':6}"
        return (
            f" {E.mean() * 100:5.2f} {np.percentile(E, 95) * 100:5.2f} {E.max() * 100:5.1f}"
            f" {int((E.max(axis=1) > 0.05).sum()):4d}"
            f" {int(sum(self.order_bad)):4d} {self.worst_shift:3d} {ou:>9} {self.cross_bad_frames:4d}"
            f" {t * 1e3:6.2f} {sp}"
        )


HEADER = (
    f"{'shape':9} {'draws':>5} {'frames':>6} | {'estimator':9} | {'mean':>5} {'p95':>5} {'worst':>5} "
    f"{'>5cm':>4} {'ord!':>4} {'max':>3} {'over/under':>9} {'ou!':>4} {'ms':>6} {'x':>6}"
)
LEGEND = (
    "mean, p95, worst: node error, cm; >5cm: frames with a node over 5 cm off; ord!: frames with a node "
    f"nearest a truth node more than {ORDER_TOL} from its own index, max: the largest such shift; "
    "over/under: crossing-frames where the tracked upper strand lies a radius above the lower, ou!: "
    "frames with one wrong; ms: median CPU ms per frame; x: speed-up over pycpd; init none, init told: "
    "initialize on the first frame whose truth crosses itself, then tracked from there (those frames "
    "only; ends matched to the truth either way round)"
)


# --------------------------------------------------------------------------------------------
# Sequences


def camera_above(rng: np.random.Generator, points: np.ndarray) -> clouds.Camera:
    """A depth camera looking straight down, 0.8-1.3 m above the table, over the middle of points
    (M, 3) moved up to 10 cm sideways; drawn intrinsics; backed off until the points are in view."""
    centre = 0.5 * (points.min(axis=0) + points.max(axis=0))
    rad, ang = 0.1 * math.sqrt(rng.uniform()), rng.uniform(0, 2 * math.pi)
    target = np.array([centre[0] + rad * math.cos(ang), centre[1] + rad * math.sin(ang), 0.0])
    eye = target + np.array([0.0, 0.0, rng.uniform(0.8, 1.3)])
    width, height = clouds.RESOLUTIONS[int(rng.integers(2))]
    hfov = math.radians(rng.uniform(58.0, 87.0))
    for _ in range(40):
        cam = clouds.Camera.look_at(eye, target, width, height, hfov)
        if cam.in_view(points):
            break
        eye = target + 1.1 * (eye - target)
    return cam


@dataclass
class Clip:
    truth: list[np.ndarray]  # (N, 3) per frame
    ys: list[np.ndarray]  # clouds
    radius: float
    told: dict  # Tracker keyword arguments when told
    n_crossing_frames: int = 0


def geometric_clip(seq: crossings.Sequence, rng: np.random.Generator, frames: int | None = None) -> Clip:
    """The sequence seen by a drawn depth camera above it; only its first ``frames`` frames (the
    same clouds as the whole clip's) where given."""
    truth = list(seq.nodes(N_NODES))[:frames]
    cam = camera_above(rng, seq.centre.reshape(-1, 3))
    noise = clouds.DepthNoise(
        a=rng.uniform(0.0005, 0.002),
        b=rng.uniform(0.001, 0.004),
        dropout=rng.uniform(0.0, 0.15),
        grazing=rng.uniform(0.05, 0.3),
    )
    voxel, outliers = rng.uniform(0.006, 0.012), rng.uniform(0.0, 0.05)
    ys = []
    for C in seq.centre[:frames]:
        P = clouds.depth_cloud(clouds.render_depth(C, seq.radius, cam), cam, noise, rng)
        ys.append(clouds.finish(P, C, voxel, outliers, rng))
    told = {"camera": tuple(float(c) for c in cam.eye), "radius": seq.radius}
    return Clip(truth, ys, seq.radius, told)


def cell_clip(cell, seq: crossings.Sequence, seed: int, settle: float = 1.0 / 30.0) -> Clip:
    """The sequence laid frame by frame into the cell's rope (module docstring)."""
    import pybullet as pb
    from scipy.spatial.transform import Rotation

    hints = cell.tracking_hints()
    n = hints.nodes
    frames = seq.nodes(n, inset=hints.end_inset)
    lift = 5e-4  # the cell lays its rope this far above the table
    off = -0.5 * (frames[..., :2].reshape(-1, 2).min(axis=0) + frames[..., :2].reshape(-1, 2).max(axis=0))
    frames = frames + np.array([off[0], off[1], lift])
    cell.reset(seed, nodes=frames[0, :, :2])
    c = cell.client
    gt = cell.ground_truth()
    bodies = {}
    for k in range(pb.getNumBodies(physicsClientId=c)):
        b = pb.getBodyUniqueId(k, physicsClientId=c)
        p = np.array(pb.getBasePositionAndOrientation(b, physicsClientId=c)[0])
        d = np.linalg.norm(gt - p, axis=1)
        if d.min() < 1e-9:
            bodies[int(d.argmin())] = b
    if len(bodies) != n:
        raise RuntimeError(f"found {len(bodies)} of the rope's {n} capsules")
    truth, ys = [], []
    for F in frames:
        T = np.gradient(F, axis=0)
        T /= np.linalg.norm(T, axis=1, keepdims=True)
        for i in range(n):
            q = Rotation.align_vectors(T[i][None], [[0.0, 0.0, 1.0]])[0].as_quat()
            pb.resetBasePositionAndOrientation(bodies[i], F[i].tolist(), q.tolist(), physicsClientId=c)
            pb.resetBaseVelocity(bodies[i], [0, 0, 0], [0, 0, 0], physicsClientId=c)
        cell.step(settle)
        truth.append(cell.ground_truth())
        ys.append(np.asarray(cell.cloud().points, dtype=float))
    told = {"camera": tuple(hints.camera), "radius": hints.radius, "end_inset": hints.end_inset}
    return Clip(truth, ys, hints.radius, told)


# --------------------------------------------------------------------------------------------
# Running


def track(clip: Clip, scores: dict, init: dict, peer: bool, trace: dict | None) -> None:
    ests = {
        "no hints": ropecpd.Tracker(N_NODES, **CROSSING),
        "told": ropecpd.Tracker(N_NODES, **CROSSING, **clip.told),
    }
    for tr in ests.values():
        tr.reset(clip.truth[0])
    if peer:
        ests["pycpd"] = PaperEstimator(clip.truth[0])
    for name, est in ests.items():
        nodes, times, _ = run_clip(est, clip.ys)
        for X, G in zip(nodes, clip.truth, strict=True):
            scores[name].add(X, G, clip.radius)
        scores[name].times += times
        if trace is not None:
            trace[name] = np.array(
                [np.linalg.norm(X - G, axis=1).mean() for X, G in zip(nodes, clip.truth, strict=True)]
            )
    if trace is not None:
        trace["crossings"] = np.array([len(truth_crossings(G, clip.radius)) for G in clip.truth])
    crossed = [k for k, G in enumerate(clip.truth) if truth_crossings(G, clip.radius)]
    for name, told in (("init none", {}), ("init told", clip.told)):
        if not crossed:
            break
        k0 = crossed[0]
        tr = ropecpd.Tracker(N_NODES, **CROSSING, **told)
        try:
            X = tr.initialize(clip.ys[k0])
        except ValueError:
            print(f"  ({name}: initialize found no rope on frame {k0})")
            continue
        G = clip.truth[k0]
        # the chain's first end is arbitrary: scored the way round it starts nearer the truth
        # (not reset reversed, which would restart the tracker from a known chain)
        flip = np.linalg.norm(X - G, axis=1).mean() > np.linalg.norm(X[::-1] - G, axis=1).mean()
        nodes, times, _ = run_clip(tr, clip.ys[k0 + 1 :])
        for Xk, Gk in zip([X, *nodes], clip.truth[k0:], strict=True):
            scores[name].add(Xk[::-1] if flip else Xk, Gk, clip.radius)
        scores[name].times += times
    for name in ("no hints", "told"):
        tr = ropecpd.Tracker(N_NODES, **CROSSING, **(clip.told if name == "told" else {}))
        G = clip.truth[-1]
        try:
            X = tr.initialize(clip.ys[-1])
        except ValueError:
            init[name].append(None)
            continue
        if np.linalg.norm(X - G, axis=1).mean() > np.linalg.norm(X[::-1] - G, axis=1).mean():
            X = X[::-1]
        s = Score()
        s.add(X, G, clip.radius)
        init[name].append(s)


def print_shape(shape: str, draws: int, scores: dict) -> None:
    peer_t = float(np.median(scores["pycpd"].times)) if scores["pycpd"].times else math.nan
    for k, name in enumerate(ESTIMATORS):
        sc = scores[name]
        if not sc.errors:
            continue
        lead = f"{shape if k == 0 else '':9} {draws if k == 0 else '':>5} {len(sc.errors):6d}"
        print(f"{lead} | {name:9} |" + sc.line(peer_t if name != "pycpd" else math.nan), flush=True)


def print_init(shape: str, init: dict) -> None:
    parts = []
    for name in ("no hints", "told"):
        res = init[name]
        ok = [s for s in res if s is not None]
        if not ok:
            parts.append(f"{name}: failed on all {len(res)}")
            continue
        mean = np.mean([s.errors[0].mean() for s in ok]) * 100
        order = sum(not s.order_bad[0] for s in ok)
        ou = f", over/under {sum(s.cross_right for s in ok)}/{sum(s.cross_total for s in ok)}"
        parts.append(
            f"{name}: mean {mean:.2f} cm, order kept {order}/{len(res)} (worst shift "
            f"{max(s.worst_shift for s in ok)})" + (ou if any(s.cross_total for s in ok) else "")
        )
    print(f"  initialize on the last frame ({shape}): " + "; ".join(parts), flush=True)


def run(kind: str, args: argparse.Namespace) -> dict:
    print(f"\n{kind}: " + ("geometric generator, depth camera above" if kind == "geometric" else "SimCell"))
    print(HEADER)
    traces = {}
    cell = None
    if kind == "cell":
        from app.sim import SimCell

        cell = SimCell(seed=args.seed)
    t0 = time.perf_counter()
    try:
        for si, shape in enumerate(crossings.SHAPES):
            if args.shapes and shape not in args.shapes:
                continue
            scores = {k: Score() for k in ESTIMATORS}
            init = {"no hints": [], "told": []}
            draws = args.draws if kind == "geometric" else args.cell_draws
            refused = 0
            for d in range(draws):
                rng = np.random.default_rng([args.seed, si, d, 0 if kind == "geometric" else 1])
                radius = None if kind == "geometric" else cell.tracking_hints().radius
                try:
                    seq, nref = crossings.draw_sequence(shape, rng, radius=radius)
                except RuntimeError:  # no valid motion from this generator: the draw is skipped
                    print(f"  (draw {d} of {shape}: no valid motion found; skipped)")
                    continue
                refused += nref
                clip = (
                    geometric_clip(seq, rng) if kind == "geometric" else cell_clip(cell, seq, args.seed + d)
                )
                trace = {} if d == 0 else None
                track(clip, scores, init, not args.no_peer, trace)
                if trace is not None:
                    traces[shape] = trace
            print_shape(shape, draws, scores)
            print_init(shape, init)
            if refused:
                print(f"  ({refused} draws of the motion refused: see bench/crossings.py)")
    finally:
        if cell is not None:
            cell.close()
    print(f"{kind}: {time.perf_counter() - t0:.0f} s")
    return traces


def plot(traces: dict, path: Path, title: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    shapes = [s for s in ("circle", "half knot", "knot") if s in traces]
    fig, axes = plt.subplots(len(shapes), 1, figsize=(6.4, 2.1 * len(shapes)), dpi=100, sharex=False)
    axes = np.atleast_1d(axes)
    for ax, shape in zip(axes, shapes, strict=True):
        tr = traces[shape]
        t = np.arange(len(tr["crossings"]))
        on = tr["crossings"] > 0
        ax.fill_between(t, 0, 1, where=on, transform=ax.get_xaxis_transform(), color="0.9", step="mid")
        for name, label in (
            ("no hints", "Tracker(50)"),
            ("told", "Tracker told camera, radius"),
            ("pycpd", "pycpd"),
        ):
            if name in tr:
                ax.plot(t, tr[name] * 100, label=label)
        ax.set_ylabel("mean node err (cm)")
        ax.set_title(f"{shape} (shaded: the truth crosses itself)", fontsize=9)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("frame")
    axes[0].legend(fontsize=7)
    fig.suptitle(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    print(f"plot: {path}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--draws", type=int, default=3, help="geometric draws per shape")
    ap.add_argument("--cell-draws", type=int, default=1, help="cell draws per shape")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--no-cell", action="store_true")
    ap.add_argument("--no-geometric", action="store_true")
    ap.add_argument("--no-peer", action="store_true")
    ap.add_argument("--shapes", nargs="+", choices=crossings.SHAPES, help="only these shapes")
    default_plot = Path(__file__).resolve().parents[1] / "docs" / "crossing_error.png"
    ap.add_argument("--plot", default=str(default_plot))
    args = ap.parse_args()
    t_start = time.perf_counter()
    print(
        "times: median CPU time of this process per frame (one BLAS thread), all estimators in this run; "
        f"load average {' '.join(f'{x:.1f}' for x in os.getloadavg())}\n{LEGEND}"
    )
    traces = {}
    if not args.no_geometric:
        traces = run("geometric", args)
    if not args.no_cell:
        cell_traces = run("cell", args)
        traces = traces or cell_traces
    if traces and args.plot:
        plot(
            traces, Path(args.plot), "first draw of each crossing shape, geometric generator, seen from above"
        )
    print(
        f"\nbenchmark time {time.perf_counter() - t_start:.0f} s; load average "
        f"{' '.join(f'{x:.1f}' for x in os.getloadavg())}"
    )


if __name__ == "__main__":
    main()
