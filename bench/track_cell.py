"""The tracker in the cell while a task is repeated: node error against the simulator's rope.

Run: ``.venv/bin/python bench/track_cell.py [--task knot] [--trials 6] [--seed 30000]``. Each
trial runs through the one task loop (``app.repeat.repeat`` with a campaign whose frame hook reads
the simulator's capsule centres beside the station's estimate, the loop untouched): every frame
the station tracked, while the arms move and hide the rope and between steps, node i against
capsule i (the chain's either end first, whichever is nearer). Per trial: frames, mean node
error, the worst frame's mean and its worst node, the share of frames with any node more than
5 cm off, and how the trial ended. The robots never see the simulator's rope; this bench does,
to score what they see. Wall-clock figures depend on the machine; nothing here gates CI.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import repeat  # noqa: E402
from app.repeat import Trial, TrialHooks, TrialResult  # noqa: E402
from app.station import Observation  # noqa: E402

LOST = 0.05
"""A frame with a node this far from its capsule (m) counts as lost."""


def node_errors(nodes: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N,) distance of node i to capsule i, the chain read from whichever end fits better."""
    a = np.linalg.norm(nodes - truth, axis=1)
    b = np.linalg.norm(nodes[::-1] - truth, axis=1)
    return a if a.mean() <= b.mean() else b


class TrackingCampaign:
    """Scores every frame the station tracks against the simulator's rope."""

    desc = "track in the cell"

    def __init__(self) -> None:
        self.frames: dict[int, list[np.ndarray]] = {}

    def hooks(self, index: int) -> TrialHooks:
        errs = self.frames.setdefault(index, [])

        def on_frame(trial: Trial, obs: Observation) -> None:
            truth = trial.cell.ground_truth()
            if truth is not None and truth.shape == obs.nodes.shape:
                errs.append(node_errors(obs.nodes, truth))

        return TrialHooks(on_frame=on_frame)

    def after(self, trial: Trial, index: int, result: TrialResult) -> None:
        pass

    def report(self, results: list[TrialResult]) -> dict[str, Any]:
        rows = []
        for r in results:
            E = np.array(self.frames.get(r.index, []))
            if not len(E):
                continue
            rows.append(
                {
                    "seed": r.seed,
                    "frames": len(E),
                    "mean_cm": 100 * float(E.mean()),
                    "worst_frame_cm": 100 * float(E.mean(axis=1).max()),
                    "worst_node_cm": 100 * float(E.max()),
                    "lost_share": float(np.mean(E.max(axis=1) > LOST)),
                    "success": r.success,
                    "reason": r.reason,
                }
            )
        return {"tracking": rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="knot")
    p.add_argument("--trials", type=int, default=6)
    p.add_argument("--seed", type=int, default=30000)
    args = p.parse_args(argv)
    s = repeat.repeat(args.task, args.trials, args.seed, campaign=TrackingCampaign())
    seeds = f"{args.seed}-{args.seed + args.trials - 1}"
    print(f"{args.task}, seeds {seeds}: node i against capsule i, every tracked frame")
    head = ("seed", "frames", "mean cm", "worst frame", "worst node", "> 5 cm")
    print("  {:>6} {:>6} {:>8} {:>11} {:>10} {:>7}  trial".format(*head))
    for row in s["tracking"]:
        end = "tied/reached" if row["success"] else row["reason"][:60]
        print(
            f"  {row['seed']:>6} {row['frames']:>6} {row['mean_cm']:>8.2f} {row['worst_frame_cm']:>11.2f} "
            f"{row['worst_node_cm']:>10.1f} {100 * row['lost_share']:>6.0f}%  {end}"
        )
    rows = s["tracking"]
    if rows:
        w = np.array([r["frames"] for r in rows], float)
        mean = float(np.average([r["mean_cm"] for r in rows], weights=w))
        lost = float(np.average([r["lost_share"] for r in rows], weights=w))
        print(f"  all {int(w.sum())} frames: mean {mean:.2f} cm, {100 * lost:.0f}% with a node > 5 cm off")
    print(f"  success {s['successes']}/{s['trials']}; {s['seconds']:.0f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
