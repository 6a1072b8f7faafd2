"""Task-planning accuracy: does the planner pick the right taught step, and flag what it never saw?

A task of four taught rope states like the paper's knotting steps (Fig. 10): straight, a bend,
a loop, a crossing; 1 m ropes of 50 nodes on the table. Test states are each step placed
differently (shifted up to 5 cm, turned up to 20 degrees), bent a little (the tangent direction
changed smoothly by up to 10 degrees along the rope), with 3 mm tracking noise per node and up to
1 % stretch. Failure states come from families unlike any step: zigzags, spirals, hairpin folds,
figure-eights, random tangles and crumpled 3-D piles.

Targets (issue 4): right step for >= 99 % of test states; >= 95 % of failure states flagged with
<= 2 % false alarms on the test states. Also prints the similarity distributions, the plan time
for ten scenarios, and the rigid-motion warp error of the planner beside plain nonrigid CPD.

    .venv/bin/python bench/plan_accuracy.py [--per-step 150] [--failures 300] [--seed 0] [--plot PATH]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from scipy.spatial.transform import Rotation

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

import ropecpd  # noqa: E402
from ropecpd import Planner, Scenario, warp_poses  # noqa: E402
from ropecpd.planner import register_chain  # noqa: E402
from ropecpd.similarity import SIGMA_FRACTION, TemplateSet  # noqa: E402
from ropecpd.topology import crossings  # noqa: E402

N = 50
LENGTH = 1.0
STEPS = ("straight", "bend", "loop", "crossing")


# ------------------------------------------------------------------------------------------
# Rope shapes


def from_tangent(theta: np.ndarray, z: np.ndarray | None = None, length: float = LENGTH) -> np.ndarray:
    """Planar chain of N nodes from the tangent angle theta(s) sampled finely along [0, length]."""
    s = np.linspace(0.0, length, len(theta))
    ds = np.diff(s)
    mid = 0.5 * (theta[1:] + theta[:-1])
    x = np.concatenate([[0.0], np.cumsum(np.cos(mid) * ds)])
    y = np.concatenate([[0.0], np.cumsum(np.sin(mid) * ds)])
    si = np.linspace(0.0, length, N)
    P = np.stack([np.interp(si, s, x), np.interp(si, s, y), np.zeros(N)], axis=1)
    if z is not None:
        P[:, 2] = np.interp(si, s, z)
    return P - P.mean(axis=0)


S_FINE = np.linspace(0.0, 1.0, 4001)


def smooth_turn(total: float, a: float, b: float) -> np.ndarray:
    """Tangent angle turning by ``total`` radians smoothly between fractions a and b of the rope."""
    u = np.clip((S_FINE - a) / (b - a), 0.0, 1.0)
    return total * (u - np.sin(2 * np.pi * u) / (2 * np.pi))


def lift_crossings(P: np.ndarray, height: float = 0.012, earlier: bool = False) -> np.ndarray:
    """Lay one strand over the other at each plan-view crossing of P (``ropecpd.topology.crossings``)
    and where the chain passes within 2 cm of an earlier part: the later strand raised (its nodes
    there and one either side: a rope laid over another rises before it and falls after);
    ``earlier``: the earlier strand instead (the same plan view, each crossing the other way round)."""
    lift = np.zeros(N, dtype=bool)
    for c in crossings(P):
        seg = c.i if earlier else c.j
        lift[seg : seg + 2] = True
    for i in range(N):
        near = np.flatnonzero(np.linalg.norm(P[: max(0, i - 5), :2] - P[i, :2], axis=1) < 0.02)
        if len(near):
            lift[near if earlier else i] = True
    lift[1:] |= lift[:-1].copy()
    lift[:-1] |= lift[1:].copy()
    P = P.copy()
    P[lift, 2] = np.maximum(P[lift, 2], height)
    return P


def taught_states() -> dict[str, np.ndarray]:
    return {
        "straight": from_tangent(0 * S_FINE),
        "bend": from_tangent(smooth_turn(np.radians(150), 0.35, 0.75)),
        "loop": lift_crossings(from_tangent(smooth_turn(np.radians(360), 0.25, 0.75))),
        "crossing": lift_crossings(from_tangent(smooth_turn(np.radians(250), 0.1, 0.9))),
    }


def perturb_tangent(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    """A smooth tangent-angle change along the rope, at most ``max_deg`` degrees anywhere."""
    d = np.zeros_like(S_FINE)
    for k in range(1, 4):
        d += rng.normal() / k * np.sin(k * np.pi * S_FINE + rng.uniform(0, 2 * np.pi))
    d -= d.mean()
    return d / max(np.abs(d).max(), 1e-12) * np.radians(rng.uniform(0.0, max_deg))


def tangent_of(P: np.ndarray) -> np.ndarray:
    """Tangent angle of a planar chain, resampled onto S_FINE (unwrapped)."""
    d = np.diff(P[:, :2], axis=0)
    th = np.unwrap(np.arctan2(d[:, 1], d[:, 0]))
    mid = (np.arange(N - 1) + 0.5) / (N - 1)
    return np.interp(S_FINE, mid, th)


def test_state(X: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """The taught state X placed a little differently, bent a little, stretched, with noise."""
    theta = tangent_of(X) + perturb_tangent(rng, 10.0)
    Y = from_tangent(theta, length=LENGTH * rng.uniform(0.99, 1.01))
    if X[:, 2].max() > 0:  # the same strand on top, where the crossing now is
        Y = lift_crossings(Y)
    yaw = rng.uniform(-20.0, 20.0)
    shift = np.array([*rng.uniform(-0.05, 0.05, 2), 0.0])
    Y = Rotation.from_euler("z", yaw, degrees=True).apply(Y) + shift
    return Y + rng.normal(0.0, 0.003, Y.shape)


def failure_state(kind: str, rng: np.random.Generator) -> np.ndarray:
    """A rope state from a family unlike any taught step."""
    if kind == "zigzag":
        waves = rng.uniform(1.5, 3.5)
        th = np.radians(rng.uniform(70, 140)) * np.sin(2 * np.pi * waves * S_FINE + rng.uniform(0, 2 * np.pi))
        P = from_tangent(th)
    elif kind == "spiral":
        turns = rng.uniform(1.2, 2.5)
        P = lift_crossings(from_tangent(2 * np.pi * turns * S_FINE ** rng.uniform(1.5, 2.5)))
    elif kind == "hairpin":
        at = rng.uniform(0.3, 0.7)
        P = lift_crossings(from_tangent(smooth_turn(np.pi * rng.choice([-1, 1]), at - 0.04, at + 0.04)))
    elif kind == "figure8":
        P = lift_crossings(from_tangent(2 * np.pi * np.sin(np.pi * S_FINE) * rng.uniform(0.9, 1.2)))
    elif kind == "tangle":
        kappa = np.cumsum(rng.normal(0, 1.0, len(S_FINE)))
        kappa = kappa - kappa.mean()
        th = np.cumsum(kappa) / len(S_FINE)
        th = th / max(np.ptp(th), 1e-9) * np.radians(rng.uniform(400, 800))
        P = lift_crossings(from_tangent(th))
    elif kind == "mirrored":
        # a taught crossing the other way round: the same plan view, the other strand on top
        turn = (np.radians(360), 0.25, 0.75) if rng.random() < 0.5 else (np.radians(250), 0.1, 0.9)
        flat = from_tangent(smooth_turn(*turn) + perturb_tangent(rng, 10.0))
        P = lift_crossings(flat, earlier=True)
    elif kind == "pile":
        steps = rng.normal(0, 1, (N - 1, 3))
        steps[:, 2] *= 0.3
        steps = 0.02 * steps / np.linalg.norm(steps, axis=1, keepdims=True)
        # a persistent random walk: each segment mostly continues the previous direction
        for i in range(1, N - 1):
            steps[i] = 0.6 * steps[i - 1] + 0.4 * steps[i]
            steps[i] *= 0.02 / np.linalg.norm(steps[i])
        P = np.concatenate([[np.zeros(3)], np.cumsum(steps, axis=0)])
        P[:, 2] -= P[:, 2].min()
        P -= P.mean(axis=0)
    else:
        raise ValueError(kind)
    yaw = rng.uniform(-180, 180)
    P = Rotation.from_euler("z", yaw, degrees=True).apply(P) + [*rng.uniform(-0.1, 0.1, 2), 0.0]
    return P + rng.normal(0.0, 0.003, P.shape)


FAILURE_KINDS = ("zigzag", "spiral", "hairpin", "figure8", "tangle", "pile", "mirrored")


# ------------------------------------------------------------------------------------------
# Reporting


def percentiles(values: list[float]) -> str:
    v = np.asarray(values)
    q = np.percentile(v, [0, 1, 5, 50, 95, 99, 100])
    return "  ".join(f"{x:.3f}" for x in q)


def warp_errors(
    taught: dict[str, np.ndarray], rng: np.random.Generator, trials: int
) -> dict[str, dict[str, list[float]]]:
    """Max pose errors for rigid motions of the rope: the planner's registration (chain-order
    prior), the same without the prior, and plain nonrigid CPD.

    Two pose sets: 200 poses over a 1 m x 1 m x 0.3 m workspace, and one pose 8 cm above each node.
    """
    k = 200
    work = np.column_stack([rng.uniform(-0.5, 0.5, k), rng.uniform(-0.5, 0.5, k), rng.uniform(0.0, 0.3, k)])
    out: dict[str, dict[str, list[float]]] = {}
    names = list(taught)
    for i in range(trials):
        X = taught[names[i % len(names)]]
        G = Rotation.from_euler("z", rng.uniform(5, 15) * rng.choice([-1, 1]), degrees=True)
        shift = np.array([*rng.uniform(-0.05, 0.05, 2), 0.0])
        Y = G.apply(X) + shift
        alignment = TemplateSet.from_states([X]).compare(Y)[0]
        regs = {
            "planner": register_chain(X, Y, alignment),
            "table": ropecpd.register_on_table(X, Y),
            "plain": ropecpd.register(X, Y),
        }
        for where, P in (("workspace", work), ("8 cm above", X + [0.0, 0.0, 0.08])):
            R = Rotation.random(len(P), random_state=i)
            truth_p, truth_R = G.apply(P) + shift, G * R
            for label, reg in regs.items():
                Pw, Rw = warp_poses(reg, P, R.as_matrix())
                rot = (Rotation.from_matrix(Rw) * truth_R.inv()).magnitude()
                e = out.setdefault(f"{label}|{where}", {"mm": [], "deg": []})
                e["mm"].append(1e3 * float(np.linalg.norm(Pw - truth_p, axis=1).max()))
                e["deg"].append(float(np.degrees(rot.max())))
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--per-step", type=int, default=150, help="test states per taught step")
    ap.add_argument("--failures", type=int, default=300, help="failure states")
    ap.add_argument("--seed", type=int, default=0)
    default_plot = Path(__file__).resolve().parents[1] / "docs" / "plan_accuracy.png"
    ap.add_argument("--plot", type=Path, default=default_plot)
    ap.add_argument("--no-plot", action="store_true")
    args = ap.parse_args()
    rng = np.random.default_rng(args.seed)

    taught = taught_states()
    planner = Planner([Scenario(name, X, index=i) for i, (name, X) in enumerate(taught.items())])
    # eq. (12) alone, crossings not compared: what the crossing rule adds
    plain = Planner(planner.scenarios, crossing_height=None)
    print(
        f"RopeCPD plan accuracy: {len(taught)} taught steps, N = {N} nodes, {LENGTH:.0f} m rope, "
        f"threshold {planner.threshold}, reference sigma = {SIGMA_FRACTION} x rope length"
    )
    print("\nsimilarity between the taught steps (row template, column current):")
    print(" " * 10 + "".join(f"{n:>10}" for n in STEPS))
    for a in STEPS:
        print(f"{a:>10}" + "".join(f"{ropecpd.similarity(taught[a], taught[b]):10.3f}" for b in STEPS))

    # test states of each step
    labels = [*STEPS, "recovery"]
    confusion = {t: dict.fromkeys(labels, 0) for t in [*STEPS, "failure"]}
    eta_true: list[float] = []
    eta_other: list[float] = []
    eta_fail: list[float] = []
    fail_by_kind: dict[str, list[bool]] = {k: [] for k in FAILURE_KINDS}
    plain_kind: dict[str, list[bool]] = {k: [] for k in FAILURE_KINDS}
    plain_alarms = 0
    for name in STEPS:
        for _ in range(args.per_step):
            Y = test_state(taught[name], rng)
            d = planner.plan(Y)
            plain_alarms += plain.plan(Y).needs_recovery
            confusion[name]["recovery" if d.needs_recovery else d.step] += 1
            eta_true.append(d.similarities[name])
            eta_other.append(max(v for k, v in d.similarities.items() if k != name))
            if not d.needs_recovery and d.step != name:
                print(f"  wrong step: {name} planned as {d.step} ({dict(d.similarities)})")
    for i in range(args.failures):
        kind = FAILURE_KINDS[i % len(FAILURE_KINDS)]
        Y = failure_state(kind, rng)
        d = planner.plan(Y)
        plain_kind[kind].append(plain.plan(Y).needs_recovery)
        confusion["failure"]["recovery" if d.needs_recovery else d.step] += 1
        eta_fail.append(d.eta)
        fail_by_kind[kind].append(d.needs_recovery)

    n_test = args.per_step * len(STEPS)
    right = sum(confusion[n][n] for n in STEPS)
    false_alarms = sum(confusion[n]["recovery"] for n in STEPS)
    flagged = confusion["failure"]["recovery"]
    print(f"\nconfusion (rows: truth, columns: decision; 'recovery' = needs_recovery), seed {args.seed}:")
    print(" " * 10 + "".join(f"{c:>10}" for c in labels))
    for t, row in confusion.items():
        print(f"{t:>10}" + "".join(f"{row[c]:10d}" for c in labels))
    pct = 100 / n_test
    print(f"\nright step (of test states):          {right}/{n_test} = {pct * right:.2f} %   target >= 99 %")
    print(
        f"false alarms (test states flagged):   {false_alarms}/{n_test} = {pct * false_alarms:.2f} %"
        "   target <= 2 %"
    )
    print(
        f"failure states flagged:               {flagged}/{args.failures} = "
        f"{100 * flagged / args.failures:.2f} %   target >= 95 %"
    )
    print("  by family: " + ", ".join(f"{k} {sum(v)}/{len(v)}" for k, v in fail_by_kind.items()))
    plain_flagged = sum(sum(v) for v in plain_kind.values())
    print(
        f"without the crossing rule (eq. 12 alone): failures flagged {plain_flagged}/{args.failures} = "
        f"{100 * plain_flagged / args.failures:.2f} %, false alarms {plain_alarms}/{n_test}"
    )
    print("  by family: " + ", ".join(f"{k} {sum(v)}/{len(v)}" for k, v in plain_kind.items()))

    print("\nsimilarity distributions (percentiles 0, 1, 5, 50, 95, 99, 100):")
    print(f"  test state vs its own step:      {percentiles(eta_true)}")
    print(f"  test state vs best other step:   {percentiles(eta_other)}")
    print(f"  failure state vs best step:      {percentiles(eta_fail)}")

    # plan time for ten scenarios: the four steps and six recoveries
    ten = Planner(
        [Scenario(n, X) for n, X in taught.items()]
        + [Scenario(f"recovery {i}", failure_state(FAILURE_KINDS[i], rng), kind="recovery") for i in range(6)]
    )
    currents = [test_state(taught[STEPS[i % 4]], rng) for i in range(20)] + [
        failure_state(FAILURE_KINDS[i % 6], rng) for i in range(20)
    ]
    for Y in currents[:3]:
        ten.plan(Y)
    # wall time, and this process's CPU time (other processes on a shared machine inflate the first)
    rows = {"test": [], "failure": []}
    for _ in range(3):
        for i, Y in enumerate(currents):
            w0, c0 = time.perf_counter(), time.process_time()
            ten.similarities(Y)
            w1, c1 = time.perf_counter(), time.process_time()
            ten.plan(Y)
            w2, c2 = time.perf_counter(), time.process_time()
            rows["test" if i < 20 else "failure"].append((w1 - w0, w2 - w1, c1 - c0, c2 - c1))
    print("\nplan time, 10 scenarios (4 steps + 6 recoveries), medians over 60 plans each   target < 10 ms")
    print(
        f"  {'current state':<15}{'wall: plan':>12}{'similarities':>14}{'register':>10}"
        f"{'cpu: plan':>12}{'similarities':>14}{'register':>10}"
    )
    for kind, r in rows.items():
        a = 1e3 * np.median(np.asarray(r), axis=0)
        print(
            f"  {kind:<15}{a[1]:10.2f}ms{a[0]:12.2f}ms{a[1] - a[0]:8.2f}ms"
            f"{a[3]:10.2f}ms{a[2]:12.2f}ms{a[3] - a[2]:8.2f}ms"
        )
    print(f"  (os.getloadavg: {', '.join(f'{x:.1f}' for x in os.getloadavg())} on {os.cpu_count()} CPUs)")

    w = warp_errors(taught, rng, 20)
    print("\nwarp_poses after a rigid motion of the rope (turned 5-15 deg, shifted <= 5 cm), 20 trials;")
    print("per trial the worst pose; median and max over trials:")
    for key, e in w.items():
        label, where = key.split("|")
        name = {
            "planner": "register_chain (planner)",
            "table": "register_on_table",
            "plain": "plain ropecpd.register",
        }[label]
        mm, deg = e["mm"], e["deg"]
        print(
            f"  {name:<28} {where:<11} position {statistics.median(mm):8.3f} / {max(mm):8.3f} mm, "
            f"rotation {statistics.median(deg):6.3f} / {max(deg):6.3f} deg"
        )

    if not args.no_plot:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        fig, ax = plt.subplots(figsize=(7, 3.2), dpi=100)
        bins = np.linspace(0, 1, 51)
        ax.hist(eta_true, bins, alpha=0.6, label="test state vs its step")
        ax.hist(eta_other, bins, alpha=0.6, label="test state vs best other step")
        ax.hist(eta_fail, bins, alpha=0.6, label="failure state vs best step")
        ax.axvline(planner.threshold, color="k", lw=1, ls="--")
        ax.set_xlabel("similarity eta")
        ax.set_ylabel("states")
        ax.set_yscale("log")
        ax.legend(fontsize=8, loc="upper center")
        ax.set_title(f"RopeCPD planner: {n_test} test states, {args.failures} failure states", fontsize=9)
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot)
        print(f"\nplot: {args.plot}")


if __name__ == "__main__":
    main()
