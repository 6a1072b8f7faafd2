"""Speed and accuracy of ropecpd.register beside pycpd and probreg, all in this one run.

Source: N nodes on a 1 m 3-D curve. Target: M points sampled at random along a deformed copy of
it, 3 mm Gaussian noise. beta=2, lam=3, mu=0.1, tol=1e-5, every library on the same normalized
sets (each centred and scaled to unit RMS radius, as the paper does). Errors are in millimetres,
in world units:

* shape error: mean distance from each registered node to the true (noise-free) deformed curve;
* node error: mean distance from each registered node to the deformed position of that node;
* dev. from exact: mean distance to the exact dense result (``method="dense"``).

Peak memory of the large case is the peak resident set of a child process that runs only that
case (it includes the interpreter and numpy, about 100 MB).

Times: every implementation runs with one BLAS thread, and the table gives the median CPU time
of this process per registration (what a single core would take on an idle machine, and nearly
immune to other load on a shared machine) beside the median wall-clock time.

    python bench/cpd_speed.py [--repeats 20] [--skip-big]
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy is imported
os.environ.setdefault("OMP_NUM_THREADS", "1")

import argparse  # noqa: E402
import json  # noqa: E402
import resource  # noqa: E402
import subprocess  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy.spatial import cKDTree  # noqa: E402

import ropecpd  # noqa: E402

BETA, LAM, MU, TOL = 2.0, 3.0, 0.1, 1e-5


def base_curve(s: np.ndarray) -> np.ndarray:
    return np.c_[s, 0.2 * np.sin(4 * s), 0.1 * np.cos(3 * s)]


def deform(P: np.ndarray) -> np.ndarray:
    Q = P.copy()
    Q[:, 1] += 0.08 * np.sin(5 * P[:, 0] + 0.3)
    Q[:, 2] += 0.05 * P[:, 0] ** 2
    return Q


def problem(N: int, M: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    X = base_curve(np.linspace(0, 1, N))
    truth = deform(X)
    Y = deform(base_curve(np.sort(rng.random(M)))) + rng.normal(0, 0.003, (M, 3))
    dense_curve = deform(base_curve(np.linspace(0, 1, 20001)))
    return X, Y, truth, cKDTree(dense_curve)


def normalize(P: np.ndarray):
    m = P.mean(0)
    s = float(np.sqrt(((P - m) ** 2).sum(1).mean()))
    return (P - m) / s, m, s


def errors(points, truth, curve_tree, exact=None) -> dict:
    out = {
        "shape_mm": 1000 * float(curve_tree.query(points)[0].mean()),
        "node_mm": 1000 * float(np.linalg.norm(points - truth, axis=1).mean()),
    }
    if exact is not None:
        out["dev_mm"] = 1000 * float(np.linalg.norm(points - exact, axis=1).mean())
    return out


def timed(fn, repeats: int):
    """(result, median CPU seconds, median wall seconds)."""
    out = fn()  # warm-up, and the result
    cpu, wall = [], []
    for _ in range(repeats):
        c, t = time.process_time(), time.perf_counter()
        fn()
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - t)
    return out, float(np.median(cpu)), float(np.median(wall))


def run_ours(X, Y, method="auto"):
    r = ropecpd.register(X, Y, beta=BETA, lam=LAM, mu=MU, tol=TOL, method=method)
    return r.points, r.iterations, r.method


def run_pycpd(X, Y):
    from pycpd import DeformableRegistration

    Xn, _, _ = normalize(X)
    Yn, my, sy = normalize(Y)
    reg = DeformableRegistration(X=Yn, Y=Xn, alpha=LAM, beta=BETA, w=MU, tolerance=TOL, max_iterations=150)
    TY, _ = reg.register()
    return TY * sy + my, reg.iteration, "pycpd"


def run_probreg(X, Y):
    from probreg import cpd

    Xn, _, _ = normalize(X)
    Yn, my, sy = normalize(Y)
    # probreg's beta is the square of the paper's; its lmd is the paper's lambda
    reg = cpd.NonRigidCPD(Xn, beta=BETA**2, lmd=LAM)
    res = reg.registration(Yn, w=MU, maxiter=150, tol=TOL)
    return res.transformation.transform(Xn) * sy + my, -1, "probreg"


def have(module: str) -> bool:
    try:
        __import__(module)
        return True
    except Exception:  # noqa: BLE001 - any import failure means the peer is not available
        return False


def case(N: int, M: int, repeats: int, with_dense: bool) -> list[dict]:
    X, Y, truth, tree = problem(N, M)
    rows = []
    exact = None
    if with_dense:
        (pts, it, meth), c, w = timed(lambda: run_ours(X, Y, "dense"), repeats)
        exact = pts
        rows.append(
            {
                "impl": "ropecpd dense",
                "ms": c * 1e3,
                "wall_ms": w * 1e3,
                "iters": it,
                "path": meth,
                **errors(pts, truth, tree),
            }
        )
    (pts, it, meth), c, w = timed(lambda: run_ours(X, Y, "auto"), repeats)
    rows.append(
        {
            "impl": "ropecpd auto",
            "ms": c * 1e3,
            "wall_ms": w * 1e3,
            "iters": it,
            "path": meth,
            **errors(pts, truth, tree, exact),
        }
    )
    peers = [("pycpd 2.0.0", "pycpd", run_pycpd), ("probreg 0.3.8", "probreg", run_probreg)]
    for name, mod, fn in peers:
        if not have(mod):
            rows.append({"impl": name, "skipped": f"{mod} is not installed (make bench installs it)"})
            continue
        reps = max(1, repeats if N * M <= 1e5 else repeats // 4)
        (pts, it, meth), c, w = timed(lambda fn=fn: fn(X, Y), reps)
        rows.append(
            {
                "impl": name,
                "ms": c * 1e3,
                "wall_ms": w * 1e3,
                "iters": it,
                "path": meth,
                **errors(pts, truth, tree, exact),
            }
        )
    return rows


def peak_rss_mb() -> float:
    """This process's peak resident set. VmHWM belongs to the address space exec made, whereas
    getrusage's ru_maxrss carries over the parent's peak through fork and exec."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def big_case_child(N: int, M: int) -> None:
    X, Y, truth, tree = problem(N, M)
    c, t = time.process_time(), time.perf_counter()
    r = ropecpd.register(X, Y, beta=BETA, lam=LAM, mu=MU, tol=TOL)
    dc, dt = time.process_time() - c, time.perf_counter() - t
    peak_mb = peak_rss_mb()
    row = {
        "impl": "ropecpd auto",
        "ms": dc * 1e3,
        "wall_ms": dt * 1e3,
        "iters": r.iterations,
        "path": r.method,
        "peak_MB": peak_mb,
        **errors(r.points, truth, tree),
    }
    print(json.dumps(row))


def print_table(title: str, rows: list[dict]) -> None:
    print(f"\n## {title}")
    print(
        f"{'implementation':16} {'cpu ms':>9} {'wall ms':>9} {'iters':>6} "
        f"{'shape mm':>9} {'node mm':>8} {'dev mm':>8}  path"
    )
    ours = next((r for r in rows if r["impl"] == "ropecpd auto"), None)
    for r in rows:
        if "skipped" in r:
            print(f"{r['impl']:16} skipped: {r['skipped']}")
            continue
        dev = f"{r['dev_mm']:8.4f}" if "dev_mm" in r else f"{'-':>8}"
        it = r["iters"] if r["iters"] >= 0 else "?"
        extra = f"  peak {r['peak_MB']:.0f} MB" if "peak_MB" in r else ""
        print(
            f"{r['impl']:16} {r['ms']:9.2f} {r['wall_ms']:9.2f} {it!s:>6} "
            f"{r['shape_mm']:9.3f} {r['node_mm']:8.3f} {dev}  {r['path']}{extra}"
        )
    if ours:
        for r in rows:
            if r is not ours and "ms" in r and not r["impl"].startswith("ropecpd"):
                print(
                    f"  ropecpd auto is {r['ms'] / ours['ms']:.1f}x faster than {r['impl']} in CPU time "
                    f"({r['wall_ms'] / ours['wall_ms']:.1f}x wall-clock)"
                )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--skip-big", action="store_true")
    ap.add_argument("--big-child", nargs=2, type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.big_child:
        big_case_child(*args.big_child)
        return
    print(
        f"ropecpd {ropecpd.__version__}; beta={BETA} lam={LAM} mu={MU} tol={TOL}; "
        f"medians of {args.repeats} runs; one BLAS thread; load average {os.getloadavg()[0]:.1f}"
    )
    print_table("(N, M) = (50, 200)", case(50, 200, args.repeats, with_dense=False))
    print_table("(N, M) = (500, 5000)", case(500, 5000, max(3, args.repeats // 4), with_dense=True))
    if not args.skip_big:
        out = subprocess.run(
            [sys.executable, __file__, "--big-child", "1000", "100000"],
            capture_output=True,
            text=True,
            check=True,
        )
        row = json.loads(out.stdout.strip().splitlines()[-1])
        print_table("(N, M) = (1000, 100000), one run in a child process", [row])
        print("  peers not run at this size: pycpd keeps an (M, N, D) array (2.4 GB) and takes minutes")


if __name__ == "__main__":
    main()
