"""Do the EM paths of ropecpd still give what they gave, and as fast? (issue 14, "One EM driver")

Reference outputs of every EM user, saved from one version of the package and compared with
another's:

* ``ropecpd.register`` (nonrigid) on seeded synthetic pairs: each method and the fast paths
  ``auto`` picks (low-rank kernel, cell / grid / float32 E-steps), 2-D and 3-D, the three
  ``normalize`` modes, a given sigma^2, a warm start, rigid and similarity pre-alignment, an
  occluded target; points, W, sigma^2, iterations, log-likelihood, objective, P1, Pt1,
  transform and Jacobian at other points, the method string;
* ``ropecpd.register_rigid`` (rigid and similarity);
* the planner on the shipped task libraries (``recordings/*.mcap``, read with
  ``server.library.read_task`` as the service does): ``Planner.plan`` decisions on perturbed
  copies of every scenario's state (step, similarities, needs_recovery), the chain registration
  (points, sigma^2, iterations, likelihoods) and every arm's warped trajectory; also
  ``register_chain`` directly and the plain-CPD planner (``order_weight=0``);
* ``TemplateSet.compare`` (the similarity's search): eta, fits, placement;
* ``Tracker.update`` over DEFORM clips (``../shared/data/deform``, clouds synthesised as
  bench/track_real.py does, a fixed prefix of frames): estimates, sigma^2 and iteration counts,
  with the configurations that reach every branch of the tracker's EM (camera shift, LLE,
  anchors, visibility weights).

Bounds: 1e-10 on every number (differences relative to max(1, |reference|), so metres for
points), 1e-6 m on tracker estimates (and 1e-6 relative on tracker sigma^2), and exact equality
for counts, names and flags.

    .venv/bin/python bench/equivalence.py --save /work/runs/em_ref
    .venv/bin/python bench/equivalence.py --compare /work/runs/em_ref
    .venv/bin/python bench/equivalence.py --speed /path/to/base/tree [--repeats 20]

``--speed`` loads the package of another tree (the base) under the name ``ropecpd_base`` in this
same process and runs the workloads of bench/cpd_speed.py (register at (50, 200) auto and at
(500, 5000) dense and auto), bench/track_real.py (Tracker.update per frame on DEFORM clips) and
bench/plan_accuracy.py (Planner.plan with ten scenarios) on both, interleaved call by call
(alternating which goes first), one BLAS thread, CPU time; it prints the median time of each and
new / base (the target of issue 14: new / base <= 1 / 0.95 = 1.053).
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import importlib.util  # noqa: E402
import math  # noqa: E402
import pickle  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402
from types import ModuleType  # noqa: E402

import numpy as np  # noqa: E402

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(HERE.parent))

import ropecpd  # noqa: E402

DATA = HERE.parents[1] / "shared" / "data"
BOUND = 1e-10
TRACK_BOUND = 1e-6


# --------------------------------------------------------------------------------------------
# Workloads


def curve_pair(N: int, M: int, seed: int, D: int = 3, outliers: float = 0.0, occlude: bool = False):
    """Source N nodes on a smooth curve; target M noisy points along a deformed copy."""
    rng = np.random.default_rng(seed)

    def curve(s):
        P = np.c_[s, 0.2 * np.sin(4 * s), 0.1 * np.cos(3 * s)]
        return P[:, :D]

    def deform(P):
        Q = P.copy()
        Q[:, 1] += 0.08 * np.sin(5 * P[:, 0] + 0.3)
        if D == 3:
            Q[:, 2] += 0.05 * P[:, 0] ** 2
        return Q

    X = curve(np.linspace(0, 1, N))
    s = np.sort(rng.random(M))
    if occlude:
        s = s[(s < 0.4) | (s > 0.6)]
    Y = deform(curve(s)) + rng.normal(0, 0.003, (len(s), D))
    if outliers:
        k = int(outliers * len(Y))
        Y = np.vstack([Y, rng.uniform(Y.min(0) - 0.2, Y.max(0) + 0.2, (k, D))])
    return X, Y


def probe(Y: np.ndarray, seed: int = 99) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = Y.min(0) - 0.1, Y.max(0) + 0.1
    return rng.uniform(lo, hi, (40, Y.shape[1]))


def registration_items(pkg: ModuleType) -> dict:
    out: dict = {}
    cases = [
        # name, (N, M, seed, D, outliers, occlude), register keywords
        ("small_auto", (50, 200, 0, 3, 0.0, False), {}),
        ("small_dense", (50, 200, 1, 3, 0.05, False), {"method": "dense"}),
        ("small_fast", (50, 400, 2, 3, 0.0, False), {"method": "fast"}),
        ("2d_dense", (40, 150, 3, 2, 0.0, False), {"method": "dense"}),
        ("world_units", (50, 200, 4, 3, 0.0, False), {"normalize": False}),
        ("shared", (50, 200, 5, 3, 0.0, False), {"normalize": "shared", "sigma2": 0.01}),
        ("tol0", (30, 100, 6, 3, 0.0, False), {"tol": 0.0, "max_iter": 25, "lam": 10.0, "beta": 1.0}),
        ("occluded", (50, 300, 7, 3, 0.1, True), {"mu": 0.2}),
        ("prealign_rigid", (50, 200, 8, 3, 0.0, False), {"prealign": "rigid"}),
        ("prealign_sim", (50, 200, 9, 3, 0.0, False), {"prealign": "similarity"}),
        ("mid_auto", (500, 5000, 10, 3, 0.0, False), {}),
        ("mid_dense", (500, 5000, 10, 3, 0.0, False), {"method": "dense"}),
        ("lowrank_auto", (320, 2000, 11, 3, 0.02, False), {}),
        ("big_grid", (200, 20000, 12, 3, 0.0, False), {}),
        ("big_fast", (100, 20000, 13, 3, 0.05, False), {"method": "fast"}),
    ]
    for name, (N, M, seed, D, outl, occ), kw in cases:
        X, Y = curve_pair(N, M, seed, D, outl, occ)
        r = pkg.register(X, Y, **kw)
        Z = probe(Y)
        rec = {
            "points": r.points,
            "W": r.W,
            "sigma2": r.sigma2,
            "iterations": r.iterations,
            "converged": r.converged,
            "method": r.method,
            "log_likelihood": r.log_likelihood,
            "objective": r.objective,
            "explained": r.explained,
            "P1": r.P1,
            "Pt1": r.Pt1,
            "estep_error": r.estep_error,
            "transform": r.transform(Z),
            "jacobian": r.jacobian(Z),
        }
        if r.prealign is not None:
            p = r.prealign
            rec.update(pre_R=p.R, pre_t=p.t, pre_s=p.s, pre_sigma2=p.sigma2, pre_it=p.iterations)
        out.update({f"register/{name}/{k}": v for k, v in rec.items()})
    # warm start from the W of a first run
    X, Y = curve_pair(50, 200, 14)
    r0 = pkg.register(X, Y, max_iter=5, tol=0.0)
    r = pkg.register(X, Y, w0=r0.W, sigma2=r0.sigma2)
    out["register/warm/points"] = r.points
    out["register/warm/iterations"] = r.iterations
    out["register/warm/objective"] = r.objective

    for name, (N, M, seed, scale, kw) in {
        "rigid": (50, 200, 20, False, {}),
        "similarity": (50, 300, 21, True, {"mu": 0.2}),
        "rigid_fast": (100, 20000, 22, False, {"method": "fast"}),
        "rigid_2d": (40, 100, 23, False, {"sigma2": 0.05}),
    }.items():
        D = 2 if name.endswith("2d") else 3
        X, Y = curve_pair(N, M, seed, D)
        rng = np.random.default_rng(seed)
        if D == 3:
            from scipy.spatial.transform import Rotation

            Rt = Rotation.from_rotvec(rng.normal(0, 0.3, 3)).as_matrix()
        else:
            a = rng.normal(0, 0.3)
            Rt = np.array([[math.cos(a), -math.sin(a)], [math.sin(a), math.cos(a)]])
        Y = (1.3 if scale else 1.0) * Y @ Rt.T + rng.normal(0, 0.1, D)
        r = pkg.register_rigid(X, Y, scale=scale, **kw)
        rec = {
            "R": r.R,
            "t": r.t,
            "s": r.s,
            "points": r.points,
            "sigma2": r.sigma2,
            "iterations": r.iterations,
            "converged": r.converged,
            "log_likelihood": r.log_likelihood,
        }
        out.update({f"register_rigid/{name}/{k}": v for k, v in rec.items()})
    return out


def shipped_tasks() -> list:
    from server.library import read_task

    return [read_task(p) for p in sorted((HERE.parent / "recordings").glob("*.mcap"))]


def perturbed(X: np.ndarray, rng: np.random.Generator, amount: float) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    c = X.mean(axis=0)
    R = Rotation.from_euler("z", rng.uniform(-25, 25), degrees=True).as_matrix()
    s = np.linspace(0, 1, len(X))[:, None]
    bend = amount * np.sin(np.pi * s * rng.uniform(1, 3) + rng.uniform(0, 6)) * np.array([[1.0, -0.5, 0.0]])
    return (X - c) @ R.T + c + bend + rng.normal(0, 0.003, X.shape) + [*rng.uniform(-0.05, 0.05, 2), 0]


def planner_items(pkg: ModuleType) -> dict:
    """Planner decisions on the shipped tasks (this package's Planner over the library's scenarios)."""
    out: dict = {}
    rng = np.random.default_rng(30)
    for task in shipped_tasks():
        scen = task.scenarios()
        planners = {"chain": pkg.Planner(scen, threshold=task.threshold)}
        planners["plain"] = pkg.Planner(scen, threshold=task.threshold, order_weight=0.0)
        currents = []
        for s in scen:
            currents += [perturbed(s.state, rng, a) for a in (0.0, 0.03, 0.12)]
        for pname, planner in planners.items():
            for i, Y in enumerate(currents):
                d = planner.plan(Y)
                key = f"plan/{task.name}/{pname}/{i}"
                out[f"{key}/step"] = d.step
                out[f"{key}/needs_recovery"] = d.needs_recovery
                out[f"{key}/similarities"] = np.array(list(d.similarities.values()))
                reg = d.registration
                out[f"{key}/points"] = reg.points
                out[f"{key}/sigma2"] = reg.sigma2
                out[f"{key}/iterations"] = reg.nonrigid.iterations
                out[f"{key}/converged"] = reg.nonrigid.converged
                out[f"{key}/log_likelihood"] = reg.nonrigid.log_likelihood
                out[f"{key}/objective"] = reg.nonrigid.objective
                for arm, tr in d.scenario.trajectories.items():
                    P, R = pkg.warp_poses(reg, tr.positions, tr.rotations)
                    out[f"{key}/warp/{arm}/positions"] = P
                    out[f"{key}/warp/{arm}/rotations"] = R
    # register_chain directly, reversed order included
    chain = sys.modules[pkg.__name__ + ".planner"].register_chain
    for task in shipped_tasks()[:1]:
        for j, s in enumerate(task.scenarios()):
            for k, flip in enumerate((False, True)):
                Y = perturbed(s.state, rng, 0.05)
                Y = Y[::-1].copy() if flip else Y
                al = pkg.align_on_table(s.state, Y)
                for kappa in (0.0, 1.0, 3.0):
                    r = chain(s.state, Y, al, order_weight=kappa)
                    key = f"register_chain/{j}/{k}/{kappa:g}"
                    out[f"{key}/points"] = r.points
                    out[f"{key}/reversed"] = r.reversed
                    out[f"{key}/iterations"] = r.nonrigid.iterations
                    out[f"{key}/objective"] = r.nonrigid.objective
                    out[f"{key}/P1"] = r.nonrigid.P1
    return out


def similarity_items(pkg: ModuleType) -> dict:
    out: dict = {}
    rng = np.random.default_rng(40)
    for task in shipped_tasks():
        states = [s.state for s in task.scenarios()]
        ts = pkg.TemplateSet.from_states(states)
        for i, X in enumerate(states):
            Y = perturbed(X, rng, 0.04)
            for j, a in enumerate(ts.compare(Y)):
                key = f"similarity/{task.name}/{i}/{j}"
                out[f"{key}/eta"] = a.eta
                out[f"{key}/fits"] = np.array([a.fit_current, a.fit_template])
                out[f"{key}/R"] = a.R
                out[f"{key}/t"] = a.t
                out[f"{key}/iterations"] = a.iterations
    return out


TRACK_FRAMES = 40  # of each clip, at 30 Hz


def deform_clips(per_rope: int = 2):
    """[(name, start chain, camera, clouds, markers)] for DEFORM eval clips, as bench/track_real.py."""
    import track_real

    rng = np.random.default_rng(50)
    clips = []
    for rope in ("DLO1", "DLO2", "DLO3"):
        data = np.load(DATA / "deform" / f"{rope}.npz")
        rate = float(data["rate_hz"])
        idx = np.round(np.arange(0, data["eval"].shape[1], rate / 30.0)).astype(int)[:TRACK_FRAMES]
        for ci in range(per_rope):
            frames = data["eval"][ci][idx].astype(np.float64)
            top = frames.reshape(-1, 3)
            camera = np.array([top[:, 0].mean(), top[:, 1].mean(), top[:, 2].max() + 1.0])
            scene = track_real.Scene(camera=camera, sampling=track_real.clouds.Sampling(radius=0.008))
            occl = np.linspace(1 / 3, 2 / 3, len(frames)) if ci % 2 else [None] * len(frames)
            ys = [track_real.synth_cloud(m, scene, rng, o) for m, o in zip(frames, occl, strict=True)]
            start = track_real.resample_chain(track_real.centreline(frames[0], 0.0005), 50)
            clips.append((f"{rope}/{ci}", start, camera, ys, frames))
    return clips


def tracker_configs(camera: np.ndarray) -> dict:
    cam = tuple(float(c) for c in camera)
    return {
        "bench": {"radius": 0.008, "camera": cam},
        "no_hints": {},
        "lle": {"radius": 0.008, "camera": cam, "gamma": 1.0, "inextensible": True},
        "anchored": {"radius": 0.008, "predict": 0.5},
    }


def tracker_items(pkg: ModuleType, clips) -> dict:
    out: dict = {}
    for name, start, camera, ys, frames in clips:
        for cname, kw in tracker_configs(camera).items():
            if cname in ("lle", "anchored") and not name.endswith("/0"):
                continue
            tr = pkg.Tracker(50, **kw)
            tr.reset(start)
            est, sig, its = [], [], []
            for f, Y in enumerate(ys):
                anchors = visible = None
                if cname == "anchored":
                    anchors = {0: frames[f][0]}
                    visible = np.ones(50)
                    visible[20:26] = 0.0 if f % 3 else 0.4
                nodes = tr.update(Y, anchors=anchors, visible=visible)
                est.append(nodes)
                q = tr.quality
                sig.append(q.sigma2)
                its.append(q.iterations)
            key = f"tracker/{name}/{cname}"
            out[f"{key}/nodes"] = np.stack(est)
            out[f"{key}/sigma2"] = np.array(sig)
            out[f"{key}/iterations"] = np.array(its)
    return out


def compute(pkg: ModuleType) -> dict:
    out = {}
    t = time.perf_counter()
    for part in (registration_items, planner_items, similarity_items):
        out.update(part(pkg))
        print(f"  {part.__name__}: {time.perf_counter() - t:.1f} s", file=sys.stderr)
    out.update(tracker_items(pkg, deform_clips()))
    print(f"  tracker_items: {time.perf_counter() - t:.1f} s", file=sys.stderr)
    return out


# --------------------------------------------------------------------------------------------
# Compare


def difference(ref, new, relative: bool = False) -> float:
    """Largest difference of two values: relative to max(1, |ref|) for numbers (to |ref| with
    ``relative``), 0 / inf otherwise."""
    if isinstance(ref, str | bool | np.bool_) or (isinstance(ref, np.ndarray) and ref.dtype.kind in "biu"):
        return 0.0 if np.array_equal(np.asarray(ref), np.asarray(new)) else math.inf
    if isinstance(ref, int):
        return 0.0 if ref == new else math.inf
    a, b = np.asarray(ref, dtype=float), np.asarray(new, dtype=float)
    if a.shape != b.shape:
        return math.inf
    if a.size == 0:
        return 0.0
    same_nan = np.isnan(a) & np.isnan(b)
    d = np.abs(a - b) / (np.abs(a) if relative else np.maximum(1.0, np.abs(a)))
    d = np.where(same_nan, 0.0, d)
    return float(np.nan_to_num(d, nan=math.inf).max())


def bound_of(key: str) -> float:
    return TRACK_BOUND if key.startswith("tracker/") else BOUND


def compare(ref: dict, new: dict) -> bool:
    groups: dict[str, list[tuple[str, float]]] = {}
    ok = True
    for key in ref:
        relative = key.startswith("tracker/") and key.endswith("/sigma2")
        d = difference(ref[key], new[key], relative) if key in new else math.inf
        group = "/".join(key.split("/")[:1] + [key.split("/")[-1]])
        groups.setdefault(group, []).append((key, d))
    print(f"{'item':44} {'n':>5} {'max diff':>10} {'bound':>8}  worst")
    for group, rows in sorted(groups.items()):
        key, d = max(rows, key=lambda r: r[1])
        b = bound_of(key)
        flag = "ok" if d <= b else "MISS"
        ok &= d <= b
        print(f"{group:44} {len(rows):5d} {d:10.3g} {b:8.0e}  {flag:4} {key if d > 0 else ''}")
    missing = sorted(set(ref) - set(new))
    if missing:
        print(f"missing in the new outputs: {missing[:5]}")
        ok = False
    print("all within bounds" if ok else "SOME ITEMS MISS THEIR BOUNDS")
    return ok


# --------------------------------------------------------------------------------------------
# Speed


def load_base(tree: Path) -> ModuleType:
    """The ``ropecpd`` package of another tree, imported as ``ropecpd_base`` (relative imports
    inside it resolve to its own modules)."""
    init = tree / "ropecpd" / "__init__.py"
    spec = importlib.util.spec_from_file_location(
        "ropecpd_base", init, submodule_search_locations=[str(init.parent)]
    )
    mod = importlib.util.module_from_spec(spec)
    sys.modules["ropecpd_base"] = mod
    spec.loader.exec_module(mod)
    return mod


def interleaved(fns: dict, calls: list, repeats: int) -> dict[str, list[float]]:
    """CPU seconds of each implementation per call, alternating which runs first."""
    times: dict[str, list[float]] = {k: [] for k in fns}
    names = list(fns)
    for r in range(repeats):
        for i, args in enumerate(calls):
            order = names if (r + i) % 2 == 0 else names[::-1]
            for k in order:
                t = time.process_time()
                fns[k](*args)
                times[k].append(time.process_time() - t)
    return times


def report(label: str, times: dict[str, list[float]]) -> None:
    b, n = float(np.median(times["base"])), float(np.median(times["new"]))
    print(f"{label:44} base {1e3 * b:9.3f} ms   new {1e3 * n:9.3f} ms   new/base {n / b:6.3f}")


def speed(base_tree: Path, repeats: int) -> None:
    import plan_accuracy as pa

    base = load_base(base_tree)
    pkgs = {"base": base, "new": ropecpd}
    print(f"base {base.__file__}\nnew  {ropecpd.__file__}\nmedian CPU time per call, interleaved")
    big = max(3, repeats // 2)
    cases = ((50, 200, "auto", 2 * repeats), (500, 5000, "dense", big), (500, 5000, "auto", big))
    for N, M, method, reps in cases:
        X, Y = curve_pair(N, M, 0)
        fns = {k: (lambda X, Y, p=p, m=method: p.register(X, Y, method=m)) for k, p in pkgs.items()}
        interleaved(fns, [(X, Y)], 1)  # warm-up
        report(f"cpd_speed register ({N}, {M}) {method}", interleaved(fns, [(X, Y)], reps))

    # tracker per frame: two trackers in lock-step over the same clouds
    clips = deform_clips(per_rope=1)
    times: dict[str, list[float]] = {"base": [], "new": []}
    for _, start, camera, ys, _ in clips * max(1, repeats // 5):
        cam = tuple(float(c) for c in camera)
        trs = {k: p.Tracker(50, radius=0.008, camera=cam) for k, p in pkgs.items()}
        for tr in trs.values():
            tr.reset(start)
        for r, Y in enumerate(ys):
            order = ["base", "new"] if r % 2 else ["new", "base"]
            for k in order:
                t = time.process_time()
                trs[k].update(Y)
                times[k].append(time.process_time() - t)
    report(f"track_real Tracker.update per frame ({len(times['new'])} frames)", times)

    # plan time, ten scenarios, as bench/plan_accuracy.py
    rng = np.random.default_rng(0)
    taught = pa.taught_states()
    rec = [pa.failure_state(pa.FAILURE_KINDS[i], rng) for i in range(6)]
    planners = {
        k: p.Planner(
            [p.Scenario(n, X) for n, X in taught.items()]
            + [p.Scenario(f"recovery {i}", R, kind="recovery") for i, R in enumerate(rec)]
        )
        for k, p in pkgs.items()
    }
    currents = [pa.test_state(taught[pa.STEPS[i % 4]], rng) for i in range(20)] + [
        pa.failure_state(pa.FAILURE_KINDS[i % 6], rng) for i in range(20)
    ]
    fns = {k: (lambda Y, pl=pl: pl.plan(Y)) for k, pl in planners.items()}
    interleaved(fns, [(Y,) for Y in currents[:3]], 1)
    times = interleaved(fns, [(Y,) for Y in currents], big)
    report("plan_accuracy Planner.plan, 10 scenarios", times)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    g = ap.add_mutually_exclusive_group(required=True)
    g.add_argument("--save", type=Path, metavar="DIR")
    g.add_argument("--compare", type=Path, metavar="DIR")
    g.add_argument("--speed", type=Path, metavar="BASE_TREE")
    ap.add_argument("--repeats", type=int, default=20)
    args = ap.parse_args()
    if args.speed:
        speed(args.speed, args.repeats)
        return
    out = compute(ropecpd)
    if args.save:
        args.save.mkdir(parents=True, exist_ok=True)
        with open(args.save / "refs.pkl", "wb") as f:
            pickle.dump(out, f)
        print(f"saved {len(out)} items to {args.save / 'refs.pkl'}")
        return
    with open(args.compare / "refs.pkl", "rb") as f:
        ref = pickle.load(f)
    sys.exit(0 if compare(ref, out) else 1)


if __name__ == "__main__":
    main()
