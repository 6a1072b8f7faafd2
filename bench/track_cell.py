"""The tracker in the cell while a task is repeated: node error against the simulator's rope.

Run: ``.venv/bin/python bench/track_cell.py [--task knot] [--trials 6] [--seed 30000]
[--decisions]``. Each trial runs through the one task loop (``app.repeat.repeat`` with a
campaign whose frame hook reads the simulator's capsule centres beside the station's estimate,
the loop untouched): every frame the station tracked, while the arms move and hide the rope and
between steps, node i against capsule i (the chain's either end first, whichever is nearer). Per
trial: frames, mean node error, the worst frame's mean and its worst node, the share of frames
with any node more than 5 cm off, and how the trial ended. With ``--decisions``, also the rope
each decision was made on, as the planner got it: the mean node error; how far the chain lies
from the simulator's rope at worst (its shape) and how far it has slid along it (the median,
over nodes, of how far along the simulator's rope node i lies from capsule i: a chain on the rope
but numbered a node or two off grasps the wrong place); and whether its
crossings read as the simulator's, as the planner counts them (``ropecpd.topology.crossing_code``
over ``ropecpd.planner.sure_crossings``' height and angle: the same strands on top, in the same
order). The robots never see the simulator's rope; this bench does, to score what
they see. Wall-clock figures depend on the machine; nothing here gates CI.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from app import repeat  # noqa: E402
from app.repeat import Trial, TrialHooks, TrialResult  # noqa: E402
from app.station import Observation  # noqa: E402
from app.teaching import RepeatPlan  # noqa: E402
from ropecpd import topology  # noqa: E402
from ropecpd.planner import CROSSING_ANGLE, CROSSING_HEIGHT, off_course  # noqa: E402

LOST = 0.05
"""A frame with a node this far from its capsule (m) counts as lost."""


def _oriented(nodes: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """``nodes`` read from whichever end puts node i nearer capsule i, on average."""
    a = np.linalg.norm(nodes - truth, axis=1).mean()
    b = np.linalg.norm(nodes[::-1] - truth, axis=1).mean()
    return nodes if a <= b else nodes[::-1]


def node_errors(nodes: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N,) distance of node i to capsule i, the chain read from whichever end fits better."""
    return np.linalg.norm(_oriented(nodes, truth) - truth, axis=1)


def slide(nodes: np.ndarray, truth: np.ndarray) -> float:
    """How far node i lies along the simulator's rope ``truth`` (N, 3) from capsule i, metres:
    the median over nodes of the distance, along the capsules' polyline, between node i's nearest
    point on it and capsule i (the chain read from whichever end fits better). A chain lying on
    the rope but numbered off by k nodes reads about k spacings; so does one whose two halves
    slid k spacings apart, either way."""
    X = _oriented(nodes, truth)
    seg = np.diff(truth, axis=0)
    length = np.linalg.norm(seg, axis=1)
    at = np.r_[0.0, np.cumsum(length)]
    t = np.einsum("kmd,md->km", X[:, None, :] - truth[None, :-1], seg) / np.maximum(length**2, 1e-12)
    t = np.clip(t, 0.0, 1.0)
    foot = truth[None, :-1] + t[..., None] * seg[None]
    j = np.linalg.norm(foot - X[:, None, :], axis=2).argmin(axis=1)
    along = at[j] + t[np.arange(len(X)), j] * length[j]
    return float(np.median(np.abs(along - at)))


def _code(X: np.ndarray) -> tuple[tuple[int, int], ...]:
    """The rope's crossings as the planner counts them (``ropecpd.planner.sure_crossings``' height
    and angle) in ``topology.crossing_code``'s form."""
    return topology.crossing_code(X, CROSSING_HEIGHT, CROSSING_ANGLE)


@dataclass
class Decision:
    """The rope one decision was made on, against the simulator's."""

    decision: int
    step: str = ""
    mean_cm: float = 0.0
    off_rope_cm: float = 0.0
    slide_cm: float = 0.0
    crossings_agree: bool = True


class TrackingCampaign:
    """Scores every frame the station tracks against the simulator's rope, and with
    ``decisions`` the rope each decision was made on."""

    desc = "track in the cell"

    def __init__(self, decisions: bool = False) -> None:
        self.frames: dict[int, list[np.ndarray]] = {}
        self.decisions: dict[int, list[Decision]] = {}
        self.watch = decisions

    def hooks(self, index: int) -> TrialHooks:
        errs = self.frames.setdefault(index, [])
        seen = self.decisions.setdefault(index, [])

        def on_frame(trial: Trial, obs: Observation) -> None:
            truth = trial.cell.ground_truth()
            if truth is not None and truth.shape == obs.nodes.shape:
                errs.append(node_errors(obs.nodes, truth))

        def on_plan(trial: Trial, rp: RepeatPlan) -> None:
            truth = trial.cell.ground_truth()
            X = rp.observation.nodes
            if truth is None or truth.shape != X.shape:
                return
            seen.append(
                Decision(
                    decision=len(seen),
                    step=rp.plan.step + (" (asks for a recovery)" if rp.plan.needs_recovery else ""),
                    mean_cm=100 * float(node_errors(X, truth).mean()),
                    off_rope_cm=100 * float(off_course(X, truth).max()),
                    slide_cm=100 * slide(X, truth),
                    crossings_agree=_code(X) == _code(truth),
                )
            )

        return TrialHooks(on_frame=on_frame, on_plan=on_plan if self.watch else None)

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
                    "decisions": [asdict(d) for d in self.decisions.get(r.index, [])],
                }
            )
        return {"tracking": rows}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--task", default="knot")
    p.add_argument("--trials", type=int, default=6)
    p.add_argument("--seed", type=int, default=30000)
    p.add_argument("--decisions", action="store_true", help="the rope of each decision, too")
    args = p.parse_args(argv)
    s = repeat.repeat(args.task, args.trials, args.seed, campaign=TrackingCampaign(args.decisions))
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
        for d in row["decisions"]:
            print(
                f"         decision {d['decision']}: node error {d['mean_cm']:.1f} cm, off the rope "
                f"{d['off_rope_cm']:.1f} cm at worst, slid {d['slide_cm']:.1f} cm along it, crossings "
                f"{'as' if d['crossings_agree'] else 'NOT as'} the simulator's -> {d['step']}"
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
