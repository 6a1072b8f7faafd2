"""Success rate of teach-and-repeat on the shipped tasks, and of failure recovery (issue 8).

Run: ``.venv/bin/python bench/repeat.py [--trials 50] [--failure-trials 20] [--seed S]
[--task NAME ...] [--json OUT.json] [--picture docs/trial.png]``; one task alone is also
``ropecpd repeat --task NAME --trials K [--json] [--inject-failures]``.

Targets: z_shape >= 95 % success over 50 trials; loop >= 85 % over 50 trials; >= 95 % of injected
failures flagged; after one taught recovery, >= 90 % of repeats of that failure recovered with no
help; at most 60 s per trial headless. Trials of a task run one after another in one cell; the
shipped task files in ``recordings/`` are copied, never changed. Wall-clock times depend on the
machine and its load; nothing here gates CI.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import failures, repeat  # noqa: E402

TARGETS = {"z_shape": 0.95, "loop": 0.85}
FLAGGED_TARGET = 0.95
RECOVERED_TARGET = 0.90
SECONDS_TARGET = 60.0


def row(name: str, value: str, target: str, ok: bool | None) -> None:
    mark = "" if ok is None else ("ok" if ok else "MISSED")
    print(f"  {name:<52} {value:>22}   target {target:<10} {mark}")


def _rope(ax, X: np.ndarray, color: str, label: str) -> None:
    """The rope X (N, 3) from above as the console draws it (``app.console.scene.under_segments``:
    where it passes under itself, the lower strand pale), the pale stretch drawn a node wider
    either side so that it shows at this scale."""
    from app.console.scene import under_segments

    under = np.zeros(len(X), dtype=bool)
    for k in under_segments(X):
        under[max(k - 1, 0) : k + 3] = True
    ax.plot(X[:, 0], X[:, 1], color=color, lw=2, label=label)
    for k in np.flatnonzero(under[:-1] & under[1:]):
        ax.plot(X[k : k + 2, 0], X[k : k + 2, 1], color="white", lw=2.6, solid_capstyle="butt")
        ax.plot(X[k : k + 2, 0], X[k : k + 2, 1], color=color, lw=2, alpha=0.3, solid_capstyle="butt")


def picture(path: Path, task: str = "z_shape", seed: int = 7) -> None:
    """Taught versus warped trajectories over the rope, one panel per step of one trial, and the
    final rope (where a rope passes under itself, its lower strand is drawn pale)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from app import tasks
    from app.loop import Repeater

    trial = repeat.new_trial(task, out=Path(repeat.default_recordings_dir() / "sessions" / "picture"))
    repeat.lay_trial_rope(trial.cell, seed)
    trial.station.restart_tracking()
    trial.station.observe()
    reports = Repeater(trial.station, trial.library).run_task(task)  # the loop ``ropecpd repeat`` runs
    plans = [r.plan for r in reports if r.status == "done"]
    final = trial.cell.ground_truth()
    steps = trial.task.steps
    verdict = tasks.judge(
        trial.spec, trial.task.goal, final, tasks.tolerance(trial.task.goal, [s.state for s in steps])
    )
    trial.cell.close()
    n = len(plans) + 1
    cols = min(n, 4)
    rows = -(-n // cols)
    fig, axes = plt.subplots(rows, cols, figsize=(3.4 * cols, 3.0 * rows + 0.4), squeeze=False)
    axes = axes.ravel()
    for ax, p in zip(axes, plans, strict=False):
        step = trial.task.find(p.plan.step)
        X_s, X_t = step.state, p.observation.nodes
        ax.plot(X_s[:, 0], X_s[:, 1], color="0.6", lw=2, label="taught rope")
        _rope(ax, X_t, "tab:red", "rope now (tracked)")
        for arm in p.taught:
            ax.plot(*p.taught[arm][:, :2].T, "--", color="tab:blue", lw=1.2, label="taught trajectory")
            ax.plot(*p.warped[arm][:, :2].T, "-", color="tab:green", lw=1.5, label="warped trajectory")
            ax.plot(*p.warped[arm][1, :2], "o", color="tab:green", ms=4)
        ax.set_title(f"{p.plan.step}: similarity {p.plan.similarity:.0%}", fontsize=9)
    last = axes[len(plans)]
    if trial.spec.knot is None:
        goal = trial.task.goal
        last.plot(goal[:, 0], goal[:, 1], color="0.6", lw=2, label="goal")
    _rope(last, final, "tab:red", "final rope")
    if trial.spec.knot is None:
        last.set_title("goal and final rope", fontsize=9)
    else:  # the knot, close up
        last.set_title(f"final rope (simulator), closed: {verdict.knot}", fontsize=9)
    everything = np.vstack([final] + [p.observation.nodes for p in plans])
    lo, hi = everything[:, :2].min(axis=0) - 0.08, everything[:, :2].max(axis=0) + 0.08
    for ax in axes:
        ax.set_aspect("equal")
        ax.set_xlim(lo[0], hi[0])
        ax.set_ylim(lo[1], hi[1])
        ax.tick_params(labelsize=7)
    if trial.spec.knot is not None:
        from ropecpd.topology import crossings

        at = np.array([c.point for c in crossings(final)] or [final[:, :2].mean(axis=0)])
        mid, half = at.mean(axis=0), 0.1
        last.set_xlim(mid[0] - half, mid[0] + half)
        last.set_ylim(mid[1] - half, mid[1] + half)
    for ax in axes[n:]:
        ax.axis("off")
    handles, labels = axes[0].get_legend_handles_labels()
    uniq = dict(zip(labels, handles, strict=True))
    fig.legend(uniq.values(), uniq.keys(), loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.06, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=72)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--trials", type=int, default=50, help="trials per task (0: failures only)")
    p.add_argument("--failure-trials", type=int, default=20)
    p.add_argument("--seed", type=int, default=1000)
    p.add_argument("--task", action="append", choices=sorted(TARGETS))
    p.add_argument("--no-failures", action="store_true")
    p.add_argument("--jobs", type=int, default=None, help="worker processes (default: the cores)")
    p.add_argument("--json", type=Path, help="write every summary to this file")
    p.add_argument("--picture", type=Path, help="draw a trial (taught vs warped) to this PNG")
    p.add_argument("--picture-task", default="z_shape", help="the task of --picture (default z_shape)")
    p.add_argument("--picture-seed", type=int, default=7, help="the trial seed of --picture")
    args = p.parse_args(argv)
    out: dict[str, object] = {}
    for task in (args.task or list(TARGETS)) if args.trials > 0 else []:
        s = repeat.repeat(task, args.trials, args.seed, jobs=args.jobs)
        out[task] = s
        t = s["seconds_per_trial"]
        print(
            f"{task} ({s['trials']} trials, seeds {args.seed}-{args.seed + args.trials - 1}, "
            f"{s['jobs']} processes, {s['seconds']:.0f} s in all)"
        )
        row(
            "success rate",
            f"{s['success_rate']:.0%} ({s['successes']}/{s['trials']})",
            f">= {TARGETS[task]:.0%}",
            s["success_rate"] >= TARGETS[task],
        )
        secs = f"{t['mean']:.1f} / {t['max']:.1f} s"
        row("time per trial (mean / max)", secs, f"<= {SECONDS_TARGET:.0f} s", t["max"] <= SECONDS_TARGET)
        for name, v in s["similarities"].items():
            row(f"similarity at {name} (mean / min)", f"{v['mean']:.0%} / {v['min']:.0%}", "", None)
        v = s["tracked_verdict"]
        agree = f"{v['both'] + v['neither']}/{s['trials']}"
        row("the same judge on the tracked rope agrees", agree, "", None)
        g = s["goal_checks"]
        confirmed = f"{g['trials_checked'] - g['not_reached_at_first']}/{g['trials_checked']}"
        row("goal confirmed by the camera at the first check", confirmed, "", None)
        for f in s["failures"]:
            print(f"    trial {f['trial']} (seed {f['seed']}): {f['reason']}")
        print(f"    recordings: {s['recordings']}")
    if not args.no_failures:
        task = (args.task or ["z_shape"])[0]
        s = failures.repeat_with_failures(task, args.failure_trials, args.seed + 5000)
        out[f"{task}+failures"] = s
        c = s["injected"]
        print(
            f"{task} with injected failures ({args.failure_trials} trials, kinds alternating: "
            f"{', '.join(failures.Injections(task).kinds)})"
        )
        flagged = f"{c['flagged_rate']:.0%} ({c['flagged']}/{c['injected']})"
        by = ", ".join(f"{k} {v}" for k, v in c.get("flagged_by", {}).items())
        row(
            f"failures flagged (< 80 %, crossings, the step astray or the rope disturbed: {by or 'none'})",
            flagged,
            f">= {FLAGGED_TARGET:.0%}",
            c["flagged_rate"] >= FLAGGED_TARGET,
        )
        row("retried (the struck step run again at once)", f"{c['retried']}", "", None)
        row("caught by the goal check after the last step", f"{c.get('caught_at_goal', 0)}", "", None)
        row("missed (acted as if nothing happened)", f"{c['missed']}", "0", c["missed"] == 0)
        row("  of them with the task done all the same", f"{c.get('absorbed', 0)}", "", None)
        row("recoveries taught (scripted)", f"{c['recoveries_taught']}", "", None)
        row("stopped at the cap on recovery moves", f"{c['capped']}", "", None)
        row(
            "repeats recovered by their taught recovery",
            f"{c['recovered_rate']:.0%} ({c['recovered_automatically']}/{c['repeats_after_recovery']})",
            f">= {RECOVERED_TARGET:.0%}",
            c["recovered_rate"] >= RECOVERED_TARGET,
        )
        row(
            "repeats recovered with no help (the recovery or the step again)",
            f"{c['unaided_rate']:.0%} ({c['recovered_unaided']}/{c['repeats_after_recovery']})",
            f">= {RECOVERED_TARGET:.0%}",
            c["unaided_rate"] >= RECOVERED_TARGET,
        )
        t = s["seconds_per_trial"]
        secs = f"{t['mean']:.1f} / {t['max']:.1f} s"
        row("time per trial (mean / max)", secs, f"<= {SECONDS_TARGET:.0f} s", t["max"] <= SECONDS_TARGET)
        for kind, k in c["by_kind"].items():
            print(
                f"    {kind}: injected {k['injected']}, flagged {k['flagged']}, retried {k['retried']}, "
                f"absorbed {k.get('absorbed', 0)}, repeats {k['repeats']}, recovered {k['recovered']} "
                f"({k.get('unaided', 0)} with no help)"
            )
        print(f"    recordings: {s['recordings']}")
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out))
    if args.picture:
        picture(args.picture, args.picture_task, args.picture_seed)
        print(f"picture: {args.picture}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
