"""Strands dragged across strands in the simulated cell: do they ever pass through each other?

Each drag lays the cell's rope as a hairpin (a strand A of 20 nodes, a bend, and a leg running
back beside A), grasps a node of the leg with a hold like the cell's grasp (a fixed constraint of
the grasp's strength, 100 N, moved along a straight line with the cell's quintic time scaling at a
peak speed of 0.1-0.3 m/s, the arms' ``move_speed`` range) and drags it across A:

* ``over``: the held node is lifted 0.5-5 cm while it goes; the leg hangs from it onto A and
  must slide over it (at the low lifts the held node itself runs into A's side, and below about a
  centimetre it may push A ahead of it over the table instead);
* ``under``: A is first held up at two nodes 2.5-5 cm above the table (a bridge), and the leg is
  dragged along the table under it.

Everything (the layout's turn and place, the nodes held, lift, speed, where the drag ends) comes
from the drag's seed.

**Pass-through.** Seen from above, two strands that cross have one on top (``ropecpd.topology``'s
crossings of the chain, at every physics step). A crossing moves with the strands by at most a
segment per step at these speeds (2.5 mm a step against 2 cm segments), so each crossing is
followed from step to step (the crossing of segments (i, j) continues as one of (i +- 1, j +- 1));
strands that pass through each other show as a followed crossing whose upper strand changes (the
sign of the height between them flips while they still overlap in plan view). Crossings may appear
and vanish (at a strand's end, or two at once as a strand slides over another); that is no
pass-through. Also reported: the least height between the strands at any crossing (two strands of
radius r lying on one another are 2r apart; with the rope colliding as spheres, where one strand's
node sits in the gap between two of the other's, a little less), and the least distance between
the centres of any two nodes more than two apart along the rope (2r when touching; a sphere
slipping through the 4 mm gap between two neighbours of the other strand would come within 1.25 r
of both).

**Knots pulled tight** (``--pulls``). A strand pressed onto another while rope is drawn along
them can also sink through it slowly, with no upper strand ever changing: it settles level with
the lower one (where it lies over the gap between two of the other strand's spheres, four spheres
overlap by only 1.9 mm at the same height), and the two slide apart from there, the crossing gone
in plan view. This was first seen in the knot task's repeats, in the move that drags the loop's
far side over the tail while the loop's closing crossing holds it: that crossing sank level in
0.3 s and was gone before anything had moved a centimetre (seed 48007). So each pull lays a loose
overhand knot (``app.sim.shapes.overhand_knot``, the rope in the knot, its weave, its turn and
place drawn from the pull's seed), lets it settle, holds the two end capsules and draws them
5-15 cm further apart at 0.05-0.2 m/s, lets go and settles again. Reported: the knots that are
still trefoils after it (``ropecpd.topology.knot_type``), the least height between the strands at a
crossing while it is drawn, and crossing-steps at which strands crossing in plan view lie within a
rope radius of level (each then overlaps the other by more than half of itself: sinking through).

    .venv/bin/python bench/rope_crossing.py                 # 100 drags and 40 pulls at the cell's settings
    .venv/bin/python bench/rope_crossing.py --drags 40 --settings   # and at other settings
    .venv/bin/python bench/rope_crossing.py --setting "cell (default)" \
        --setting "spheres, not capsules (the cell before)"   # the two rope collision shapes
"""

from __future__ import annotations

import argparse
import dataclasses
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np
import pybullet as pb

from app.sim import SimCell, SimConfig
from app.sim.shapes import overhand_knot
from ropecpd.topology import Crossing, crossings, knot_type

HOLD_FORCE = 100.0
"""Strength of a hold, newtons: the cell's grasp constraint's."""
MODES = ("over", "under")


@dataclass(frozen=True)
class Drag:
    """What one drag did: the mode, its peak speed (m/s) and lift (m), the crossings followed (``followed``:
    crossing-steps), how many of them changed their upper strand (``flips``: pass-throughs), the
    least height between strands at a crossing and the least distance between nodes more than two
    apart (metres), and the crossings left at the end."""

    seed: int
    mode: str
    speed: float
    lift: float
    followed: int
    flips: int
    min_height: float
    min_gap: float
    end_crossings: int


def hairpin(rng: np.random.Generator, n: int = 50, length: float = 1.0) -> np.ndarray:
    """(n, 2) a hairpin: strand A along -x (nodes 0 to about 20), a bend of radius 7.5 cm, and a
    leg back along +x 15 cm beside A; turned by up to 30 degrees and shifted up to 5 cm."""
    R, la = 0.075, 0.40
    fine = np.linspace(0.0, 1.0, 400)
    a = np.column_stack([0.2 - la * fine, np.zeros_like(fine)])
    th = np.pi / 2 + np.pi * fine
    bend = np.column_stack([-0.2 + R * np.cos(th), -R + R * np.sin(th)])
    leg = np.column_stack([-0.2 + (length - la - np.pi * R) * fine, np.full_like(fine, -2 * R)])
    path = np.vstack([a, bend[1:], leg[1:]])
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(path, axis=0), axis=1))]
    at = (np.arange(n) + 0.5) * length / n
    xy = np.column_stack([np.interp(at, s, path[:, 0]), np.interp(at, s, path[:, 1])])
    xy -= xy.mean(axis=0)
    yaw = rng.uniform(-np.pi / 6, np.pi / 6)
    c, si = np.cos(yaw), np.sin(yaw)
    return xy @ np.array([[c, si], [-si, c]]) + rng.uniform(-0.05, 0.05, 2)


class Hold:
    """A rope node held like a grasp: a fixed constraint to the world moved to a target."""

    def __init__(self, cell: SimCell, node: int) -> None:
        self.client, self.body = cell.client, cell.rope_bodies[node]
        pos, orn = pb.getBasePositionAndOrientation(self.body, physicsClientId=self.client)
        self.start = np.array(pos)
        self.cid = pb.createConstraint(
            self.body, -1, -1, -1, pb.JOINT_FIXED, [0, 0, 0], [0, 0, 0], pos, [0, 0, 0, 1], orn,
            physicsClientId=self.client,
        )  # fmt: skip
        self.orn = orn
        pb.changeConstraint(self.cid, pos, orn, maxForce=HOLD_FORCE, physicsClientId=self.client)

    def move(self, pos: np.ndarray) -> None:
        c = self.client
        pb.changeConstraint(self.cid, pos.tolist(), self.orn, maxForce=HOLD_FORCE, physicsClientId=c)


def _profile(dist: float, speed: float, dt: float) -> np.ndarray:
    """Fractions (steps,) of a straight move of ``dist`` metres, quintic in time, peak ``speed``."""
    n = max(2, int(np.ceil(1.875 * dist / speed / dt)))
    u = np.arange(1, n + 1) / n
    return u * u * u * (10.0 - 15.0 * u + 6.0 * u * u)


class CrossingWatch:
    """Follows the crossings of a chain from step to step and counts changes of the upper strand."""

    def __init__(self) -> None:
        self.previous: list[Crossing] = []
        self.followed = 0
        self.flips = 0
        self.min_height = np.inf
        self.min_gap = np.inf

    def see(self, X: np.ndarray) -> list[Crossing]:
        now = crossings(X)
        for c in now:
            self.min_height = min(self.min_height, c.height)
            for p in self.previous:
                if abs(p.i - c.i) <= 1 and abs(p.j - c.j) <= 1:
                    self.followed += 1
                    self.flips += (p.over == p.i) != (c.over == c.i)
                    break
        d = np.linalg.norm(X[:, None] - X[None], axis=-1)
        far = np.abs(np.arange(len(X))[:, None] - np.arange(len(X))[None]) > 2
        self.min_gap = min(self.min_gap, float(d[far].min()))
        self.previous = now
        return now


def drag(cell: SimCell, seed: int, mode: str) -> Drag:
    """One seeded drag of a leg of the rope across strand A (see the module docstring)."""
    rng = np.random.default_rng([seed, MODES.index(mode)])
    cfg = cell.config
    cell.reset(seed, nodes=hairpin(rng, cfg.rope_nodes, cfg.rope_length))
    dt = cfg.time_step
    watch = CrossingWatch()
    if mode == "under":  # hold A up at two nodes first: a bridge
        height = rng.uniform(0.025, 0.05)
        bridge = [Hold(cell, int(rng.integers(1, 4))), Hold(cell, int(rng.integers(16, 19)))]
        for u in _profile(height, 0.15, dt):
            for h in bridge:
                h.move(h.start + [0.0, 0.0, u * height])
            cell.step(dt)
        cell.step(0.3)
    X = cell.ground_truth()
    g = int(rng.integers(38, 48))
    hold = Hold(cell, g)
    # across A: from the leg to the far side of A, perpendicular to A give or take 20 degrees
    a_dir = X[0, :2] - X[19, :2]
    a_dir /= np.linalg.norm(a_dir)
    normal = np.array([-a_dir[1], a_dir[0]])
    if normal @ (X[g, :2] - X[10, :2]) > 0:
        normal = -normal
    turn = rng.uniform(-np.pi / 9, np.pi / 9)
    way = np.array([[np.cos(turn), -np.sin(turn)], [np.sin(turn), np.cos(turn)]]) @ normal
    side = abs((X[g, :2] - X[10, :2]) @ normal)
    dist = side + rng.uniform(0.1, 0.15)
    lift = rng.uniform(0.005, 0.05) if mode == "over" else 0.001
    goal = hold.start + np.append(dist * way, lift)
    speed = float(rng.uniform(0.1, 0.3))
    for u in _profile(float(np.linalg.norm(goal - hold.start)), speed, dt):
        hold.move(hold.start + u * (goal - hold.start))
        cell.step(dt)
        watch.see(cell.ground_truth())
    for _ in range(int(0.3 / dt)):
        cell.step(dt)
        last = watch.see(cell.ground_truth())
    return Drag(
        seed=seed,
        mode=mode,
        speed=speed,
        lift=lift,
        followed=watch.followed,
        flips=watch.flips,
        min_height=float(watch.min_height),
        min_gap=float(watch.min_gap),
        end_crossings=len(last),
    )


@dataclass(frozen=True)
class Pull:
    """What one knot pull did: whether the knot is still a trefoil after it, the least height
    between strands at a crossing while it was drawn (metres), crossing-steps within a radius of
    level (``sunk``) out of those seen (``followed``), and the upper strand changes (``flips``)."""

    seed: int
    kept: bool
    min_height: float
    sunk: int
    followed: int
    flips: int


def draw_ends_apart(
    cell: SimCell, each: float, fractions: Iterable[float], on_step: Callable[[], None] | None = None
) -> None:
    """Hold the rope's two end capsules and draw each ``each`` metres outwards along the line
    through them, on the table: one physics step per fraction of the way (``on_step`` after
    each); then let go."""
    X = cell.ground_truth()
    out = (X[-1] - X[0]) * [1.0, 1.0, 0.0]
    out /= np.linalg.norm(out)
    ends = [(Hold(cell, 0), -out), (Hold(cell, len(X) - 1), out)]
    for u in fractions:
        for hold, away in ends:
            hold.move(hold.start + u * each * away)
        cell.step(cell.config.time_step)
        if on_step is not None:
            on_step()
    for hold, _ in ends:
        pb.removeConstraint(hold.cid, physicsClientId=hold.client)


def tighten(cell: SimCell, seed: int) -> Pull:
    """One seeded pull of a loose overhand knot's two ends (see the module docstring)."""
    rng = np.random.default_rng([seed, 7])
    cfg = cell.config
    knot = overhand_knot(
        n_nodes=cfg.rope_nodes,
        length=cfg.rope_length,
        radius=cfg.rope_radius,
        loop_length=float(rng.uniform(0.5, 0.65)),
        weave=float(rng.uniform(0.3, 0.45)),
    )
    yaw = rng.uniform(-np.pi, np.pi)
    c, si = np.cos(yaw), np.sin(yaw)
    knot[:, :2] = knot[:, :2] @ np.array([[c, si], [-si, c]]) + rng.uniform(-0.05, 0.05, 2)
    cell.reset(seed, nodes=knot)
    cell.step(1.0)
    distance = float(rng.uniform(0.05, 0.15))
    watch = CrossingWatch()
    sunk = 0

    def look() -> None:
        nonlocal sunk
        sunk += sum(abs(x.height) < cfg.rope_radius for x in watch.see(cell.ground_truth()))

    draw_ends_apart(cell, distance, _profile(distance, float(rng.uniform(0.05, 0.2)), cfg.time_step), look)
    cell.step(0.5)
    return Pull(
        seed=seed,
        kept=knot_type(cell.ground_truth()) == "trefoil",
        min_height=float(watch.min_height),
        sunk=sunk,
        followed=watch.followed,
        flips=watch.flips,
    )


def pulls(config: SimConfig, count: int, first_seed: int = 0) -> list[Pull]:
    """``count`` knot pulls from seeds ``first_seed`` on, in one cell."""
    with SimCell(config) as cell:
        return [tighten(cell, first_seed + k) for k in range(count)]


def pull_summary(name: str, out: list[Pull], seconds: float) -> str:
    return (
        f"  {name:<34} pulls {len(out):>3}  still a trefoil {sum(p.kept for p in out):>3}  "
        f"sank level {sum(p.sunk > 0 for p in out):>3} ({sum(p.sunk for p in out)} crossing-steps of "
        f"{sum(p.followed for p in out)})  flips {sum(p.flips for p in out)}  "
        f"least height {min(p.min_height for p in out) * 1000:5.1f} mm  {seconds:5.1f} s"
    )


def run(config: SimConfig, drags: int, first_seed: int = 0) -> list[Drag]:
    """``drags`` drags, half over and half under, from seeds ``first_seed`` on, in one cell."""
    with SimCell(config) as cell:
        return [drag(cell, first_seed + k, MODES[k % 2]) for k in range(drags)]


def summary(name: str, out: list[Drag], seconds: float) -> str:
    flips = sum(d.flips for d in out)
    through = sum(d.flips > 0 for d in out)
    crossed = sum(d.end_crossings > 0 for d in out)
    h = min(d.min_height for d in out)
    gap = min(d.min_gap for d in out)
    return (
        f"  {name:<34} drags {len(out):>3}  passed through {through:>3} ({flips} flips)  "
        f"crossing at the end {crossed:>3}  least height {h * 1000:5.1f} mm  least gap {gap * 1000:5.1f} mm  "
        f"{seconds:5.1f} s"
    )


SETTINGS = {
    "cell (default)": {},
    "1/60 s step": {"time_step": 1.0 / 60.0},
    "10 solver iterations": {"solver_iterations": 10},
    "spheres, not capsules (the cell before)": {"rope_spheres": True},
    "1/30 s step": {"time_step": 1.0 / 30.0},
    "4 mm radius (12 mm gaps)": {"rope_radius": 0.004},
}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drags", type=int, default=100)
    ap.add_argument("--pulls", type=int, default=40, help="knots pulled tight (0: none)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--settings", action="store_true", help="also at other physics settings")
    ap.add_argument("--setting", action="append", choices=list(SETTINGS), help="only these settings")
    args = ap.parse_args()
    base = SimConfig()
    names = args.setting or (list(SETTINGS) if args.settings else list(SETTINGS)[:1])
    print(f"{args.drags} drags from seed {args.seed} (half over, half under), {args.pulls} knot pulls")
    for name in names:
        config = dataclasses.replace(base, **SETTINGS[name])
        t = time.perf_counter()
        if args.drags:
            out = run(config, args.drags, args.seed)
            print(summary(name, out, time.perf_counter() - t), flush=True)
            for mode in MODES:
                part = [d for d in out if d.mode == mode]
                print(summary(f"  {mode}", part, 0.0).rstrip("0. s"))
        if args.pulls:
            t = time.perf_counter()
            done = pulls(config, args.pulls, args.seed)
            print(pull_summary(name, done, time.perf_counter() - t), flush=True)


if __name__ == "__main__":
    main()
