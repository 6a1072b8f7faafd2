"""The shipped tasks, their scripted teacher, and how a repeat is judged against a task's goal.

Three tasks, each taught once on the training scene (``app.scenes.training_rope``: a straight rope
along x), one demonstration per step, through the console's own teaching path
(``app.teaching.TeachSession``: the rope state X_s comes from the tracker when a step starts, the
arm follows every waypoint by IK, grippers act at their waypoints, the step is saved to the task
library). The scripted teacher plays the operator: it reads grasp points off the tracked rope and
drags each waypoint where an operator would.

* ``z_shape`` (the paper's Fig. 4): a straight rope to a 'Z' in two steps. The right arm folds
  the left end back under the rope, the left arm folds the right end back over it.
* ``loop`` (the first stage of a knot, as in Fig. 10): four steps. The two folds of ``z_shape``,
  then the left arm swings the upper tail out of the way, then the right arm lifts the lower end
  over the middle of the rope and lays it down beyond: the rope crosses itself and closes a loop.
* ``knot`` (Fig. 10's overhand knot): seven steps of the left arm, the right arm for the last two
  (at the far side of the table, too near the left arm's base). Three lay the middle of the rope
  round into a loop, point by point; the fourth carries the tail back across the loop's first side
  (the tail on top: the loop is closed); the fifth lays the end round beside the loop; the sixth
  lays the loop's far side out over the tail, so that the end lies inside the loop, under its
  first side; the seventh lays the end out over the loop's other side. Along the rope from the
  standing end: under, over, under, over, under, over: a trefoil. Only laying strands over others
  (never passing one under) ties it because the sixth step lays a strand taught earlier over one
  laid later; an end only ever laid over the rope gives an unknot. The knot is judged by topology
  alone (``TaskSpec.knot``).

Every step is one move of one arm (``Move``): come down on the tracked node nearest a point,
close, lift, pass over some points, lay the rope down at a point, open, rise.

**Success.** A repeat succeeds when the task's last step has run and the rope's final shape is
near the goal shape recorded after teaching: ``shape_distance(goal, final) <= tolerance``. Shape
distance follows the paper's normalisation (Section V-A: each node set centred on its mean and
scaled to unit variance, here unit RMS radius), then the best rotation about the vertical and the
better of the two node orders; it is the RMS node-to-node distance left, in units of the RMS
radius (0 for the same shape anywhere on the table). The tolerance is half the distance from the
goal to the nearest state the task passes through on the way (the taught start of any step), so
a final rope counts only when it is nearer the goal than halfway to anything before it (about 0.3
for both shipped tasks). For ``loop`` the rope must also cross itself (``crossings``), with a
closed loop of at least ``LOOP_MIN_NODES`` nodes between the two strands of a crossing, one strand
lying on the other (``closed_loop``). The judge looks at the simulator's rope (the cell's ground
truth) where the cell has one, else at the tracked rope; the robots never see the ground truth, and the goal
shape of a shipped task is the simulator's rope after teaching.
"""

from __future__ import annotations

import argparse
import math
import shutil
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import numpy.typing as npt

import ropecpd
from app.loop import AT_WAYPOINT, FRAME_EVERY, clear_view, settle
from app.scenes import to_table
from app.teaching import Station, TeachSession, tool_down
from ropecpd import topology
from ropecpd.topology import crossings
from server.library import Library, Task

FloatArray = npt.NDArray[np.float64]

LOOP_MIN_NODES = 10
"""A crossing closes a loop when at least this many nodes lie between its two strands."""
GRASP_DZ = 0.004
"""The tool comes down this far above a tracked node's centre to grasp it, metres."""
ROPE_RADIUS = 0.008
"""The rope's radius, metres: a rope on the table has its centre this far above the top."""
APPROACH = 0.08
"""Height above the grasp and the place point at which the tool arrives and leaves, metres."""


@dataclass(frozen=True)
class Move:
    """A scripted step: ``arm`` grasps the rope near ``grasp`` (x, y metres), lifts it by
    ``lift`` metres, passes over ``via`` (x, y points), lays it at ``place`` and lets go. Points
    are in the training frame (``app.scenes.to_table`` puts them on the table).

    from_end: grasp the node this many nodes in from an end of the chain, of the two such nodes
    the one nearer ``grasp`` (an operator grasps an end a little way in, or a point of the rope
    counted along it where strands lie close together); None grasps the tracked node nearest
    ``grasp``.
    """

    name: str
    arm: str
    grasp: tuple[float, float]
    place: tuple[float, float]
    via: tuple[tuple[float, float], ...] = ()
    lift: float = 0.05
    from_end: int | None = 1


@dataclass(frozen=True)
class TaskSpec:
    """A shipped task: its name, its steps as scripted moves, whether its goal is a loop, the knot
    it ties (judged by topology alone: ``Judge``) and how its rope is tracked (``tracker``, a name
    of ``server.library.TRACKERS``, kept in the task's library file; a rope that crosses itself
    needs "crossing"). taught_on_spheres: ``teach_shipped`` teaches it on the rope colliding as
    spheres (``SimConfig.rope_spheres``), the cell its scripted moves were laid out on; it is
    repeated on the cell's capsule rope like every task."""

    name: str
    moves: tuple[Move, ...]
    loop: bool = False
    description: str = ""
    knot: str | None = None
    tracker: str = "default"
    taught_on_spheres: bool = False


FOLD_LEFT = Move(
    "fold-left", "right", grasp=(-0.47, 0.0), via=((-0.35, -0.12),), place=(0.1, -0.15), from_end=4
)
FOLD_RIGHT = Move(
    "fold-right", "left", grasp=(0.47, 0.0), via=((0.35, 0.12),), place=(-0.1, 0.15), from_end=4
)

TASKS: dict[str, TaskSpec] = {
    "z_shape": TaskSpec(
        "z_shape",
        (FOLD_LEFT, FOLD_RIGHT),
        description="a straight rope to a 'Z' in two steps (Fig. 4)",
    ),
    "loop": TaskSpec(
        "loop",
        (
            FOLD_LEFT,
            Move("swing-tail", "left", grasp=(0.47, 0.0), via=((0.5, 0.1),), place=(0.38, 0.2), from_end=4),
            Move(
                "curl",
                "right",
                grasp=(0.1, -0.15),
                via=((0.2, -0.15),),
                place=(0.28, -0.08),
                # 3 cm: carried 1.5 cm up, the capsule rope's end (3 nodes past the grasp) came
                # to rest folded ahead of the grasp in some trials (seeds 12004, 12008), and
                # "cross" then laid it out past the loop: taught on capsules so, 15/20 on
                # 12000-12019; at 3 cm, 20/20 (12004's end trails again; 12008's still folds)
                lift=0.03,
                from_end=3,
            ),
            Move(
                "cross",
                "right",
                grasp=(0.28, -0.08),
                via=((0.28, -0.02),),
                place=(0.25, 0.12),
                lift=0.2,
                from_end=3,
            ),
        ),
        loop=True,
        description="four steps ending with the rope crossing itself in a closed loop (Fig. 10)",
    ),
    "knot": TaskSpec(
        "knot",
        (
            # curl the rope's middle round into a loop: each step lays the next point of it down
            Move("bend", "left", grasp=(-0.07, 0.0), place=(-0.095, 0.063), lift=0.03, from_end=21),
            Move("arc", "left", grasp=(-0.02, 0.046), place=(-0.136, 0.126), lift=0.03, from_end=24),
            Move("round", "left", grasp=(-0.062, 0.107), place=(-0.209, 0.107), lift=0.03, from_end=20),
            # the tail crosses over the loop's first side: the loop is closed
            Move("close", "left", grasp=(-0.151, 0.096), place=(-0.224, 0.051), lift=0.03, from_end=17),
            # the end goes round beside the loop, then the loop's far side is laid over it
            Move(
                "tail-round", "left", grasp=(0.088, 0.055), via=((0.02, 0.14),), place=(-0.1, 0.14), lift=0.03
            ),
            Move("over-tail", "right", grasp=(-0.171, 0.12), place=(-0.07, 0.22), lift=0.03, from_end=23),
            # the end, inside the loop now, goes out over the loop's other side
            Move("tuck", "right", grasp=(-0.105, 0.18), place=(-0.24, 0.22), lift=0.03),
        ),
        description="an overhand knot in seven steps of one arm (Fig. 10): a loop curled and closed, "
        "the tail laid round beside it, the loop's far side over the tail, the end out over the loop",
        knot="trefoil",
        # the moves' points were laid out on the sphere rope; taught on the capsule rope they
        # round the loop taller and close it only in "close", with two crossings where one was
        # taught, and the library ties 5/20 (50000-50019) against 17/20 (README, "The knot")
        taught_on_spheres=True,
    ),
}


def spec(name: str) -> TaskSpec:
    """The shipped task ``name``; ``ValueError`` names the known ones."""
    try:
        return TASKS[name]
    except KeyError:
        raise ValueError(f"unknown task {name!r}; shipped tasks: {', '.join(TASKS)}") from None


# --------------------------------------------------------------------------------------------
# The scripted teacher


def grasp_node(move: Move, state: np.ndarray) -> int:
    """Index of the node of ``state`` (N, 3) that ``move`` grasps."""
    X = np.asarray(state, dtype=np.float64)
    target = to_table(move.grasp)
    if move.from_end is None:
        return int(np.argmin(np.linalg.norm(X[:, :2] - target, axis=1)))
    a, b = move.from_end, len(X) - 1 - move.from_end
    return a if np.linalg.norm(X[a, :2] - target) <= np.linalg.norm(X[b, :2] - target) else b


def move_waypoints(move: Move, state: np.ndarray) -> list[tuple[np.ndarray, np.ndarray, str]]:
    """(position (3,), rotation (3, 3), gripper) waypoints of ``move`` on the tracked rope
    ``state`` (N, 3) metres: above the grasp node, at it (close), lifted, via points, above the
    place point, down at it (open), up again."""
    X = np.asarray(state, dtype=np.float64)
    g = X[grasp_node(move, X)] + [0.0, 0.0, GRASP_DZ]
    g[2] = max(g[2], ROPE_RADIUS + GRASP_DZ)  # a node tracked into the table is grasped on it
    R = tool_down(move.arm)
    up = np.array([0.0, 0.0, APPROACH])
    lift = np.array([0.0, 0.0, move.lift])
    place = np.append(to_table(move.place), g[2])
    out = [(g + up, R, "open"), (g, R, "closed"), (g + lift, R, "closed")]
    out += [(np.append(to_table(v), g[2] + move.lift), R, "closed") for v in move.via]
    out += [(place + lift, R, "closed"), (place + [0, 0, 0.004], R, "open"), (place + up, R, "open")]
    return out


def demonstrate(teach: TeachSession, arm: str, waypoints: list[tuple[np.ndarray, np.ndarray, str]]) -> None:
    """Drag ``arm`` through the waypoints as an operator would: add each one, let the arm follow
    it by IK while the camera keeps tracking the rope, act the gripper there."""
    station = teach.station
    for p, R, gripper in waypoints:
        r = teach.add_waypoint(arm, p, R, gripper)
        if not r.ok:
            raise RuntimeError(r.detail)
        for _ in range(int(10.0 / FRAME_EVERY)):
            station.step(FRAME_EVERY)
            station.observe()
            if np.linalg.norm(station.cell.pose(arm).position - p) <= AT_WAYPOINT:
                break
        if not teach.wait_arms():
            at = station.cell.pose(arm).position
            raise RuntimeError(
                f"the {arm} arm did not reach {np.round(p, 3).tolist()} (it is at {np.round(at, 3).tolist()})"
            )
        station.observe()
    clear_view(station)


def teach_task(task: TaskSpec, station: Station, library: Library) -> list[ropecpd.Scenario]:
    """Teach every step of ``task`` once on the rope the station's cell holds now, then record the
    goal shape (the tracked rope after the last step). Returns the taught scenarios."""
    teach = TeachSession(station, library)
    if task.tracker != "default" or task.name in library.tasks:
        library.set_tracker(task.name, task.tracker)  # before the first step: every state tracked so
    out = []
    for move in task.moves:
        draft = teach.start_step(task.name, move.name)
        demonstrate(teach, move.arm, move_waypoints(move, draft.state))
        out.append(teach.save())
    library.set_goal(task.name, station.state())
    return out


# --------------------------------------------------------------------------------------------
# Judging a repeat


def normalized(X: np.ndarray) -> np.ndarray:
    """(N, 3) the nodes centred on their mean and scaled to unit RMS radius (the paper's
    normalisation of point sets before registration)."""
    Z = np.asarray(X, dtype=np.float64) - np.mean(X, axis=0)
    return Z / max(float(np.sqrt((Z**2).sum(axis=1).mean())), 1e-12)


def shape_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Shape distance of two ordered node chains (N, 3): RMS node-to-node distance after the
    paper's normalisation, the best rotation about z, and the better of the two node orders;
    in RMS radii (unit-free)."""
    A = normalized(a)
    best = math.inf
    for B in (normalized(b), normalized(np.asarray(b)[::-1])):
        # yaw Procrustes in the table plane, then the heights as they are
        h = (A[:, 0] * B[:, 1] - A[:, 1] * B[:, 0]).sum()
        c = (A[:, 0] * B[:, 0] + A[:, 1] * B[:, 1]).sum()
        t = math.atan2(-h, c)
        R = np.array([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]])
        best = min(best, float(np.sqrt(((A - B @ R.T) ** 2).sum(axis=1).mean())))
    return best


def closed_loop(nodes: np.ndarray, min_nodes: int = LOOP_MIN_NODES, radius: float = 0.008) -> bool:
    """The chain crosses itself with one strand lying on the other and at least ``min_nodes``
    nodes in the loop between them. Lying on it means the strands' centres are at least half a
    rope radius apart in height there (two strands side by side on the table differ by far less;
    a strand resting on another sits up to a diameter higher, less where it sags between nodes)."""
    return any(c.j - c.i >= min_nodes and c.height >= 0.5 * radius for c in crossings(nodes))


@dataclass(frozen=True)
class Verdict:
    """Whether a repeat reached the goal: success, the shape distance, whether a loop is closed
    (None: the goal has none), the knot tied (None: the goal ties none), and why, in a sentence."""

    success: bool
    distance: float
    loop: bool | None
    detail: str
    knot: str | None = None


def tolerance(goal: np.ndarray, states: list[np.ndarray]) -> float:
    """Half the shape distance from the goal to the nearest of ``states`` (the taught starts)."""
    return 0.5 * min(shape_distance(goal, X) for X in states)


@dataclass(frozen=True)
class Judge:
    """A task's judge, from its goal shape (N, 3) and the states it passes through (the taught
    starts): the final rope must be within ``tol`` of the goal in shape distance; where the goal
    closes a loop (``closed_loop``), the final rope must too; where the goal ties a knot
    (``ropecpd.topology.knot_type`` after the standard closure), the final rope must tie the same
    one, and then the knot alone decides (``shape`` False: a knot is judged by topology, not by
    shape distance). The same judge serves ``ropecpd repeat`` and the console's verdict."""

    goal: np.ndarray
    tol: float
    loop: bool
    knot: str | None
    shape: bool = True

    @staticmethod
    def of(goal: np.ndarray, tol: float, loop: bool = False) -> Judge:
        """The judge of a goal with shape tolerance ``tol`` (``tolerance``; loop: a closed loop is
        asked for even where the goal's own is not seen, as for a shipped task that says so)."""
        knot = topology.knot_type(goal)
        return Judge(
            goal=np.asarray(goal, dtype=np.float64),
            tol=tol,
            loop=loop or closed_loop(goal),
            knot=None if knot == "unknot" else knot,
            shape=knot == "unknot",
        )

    @staticmethod
    def of_task(task: Task) -> Judge:
        """The judge of a task of the library, from its goal and its taught steps' states."""
        if task.goal is None:
            raise ValueError(f"task {task.name!r} has no goal shape to judge against: set one first")
        return Judge.of(task.goal, tolerance(task.goal, [s.state for s in task.steps]))

    def verdict(self, final: np.ndarray) -> Verdict:
        """Success of a repeat whose rope ended as ``final`` (N, 3)."""
        d = shape_distance(self.goal, final)
        loop = closed_loop(final) if self.loop else None
        knot = topology.knot_type(final) if self.knot is not None else None
        ok = (
            (d <= self.tol or not self.shape)
            and (loop is None or loop)
            and (knot is None or knot == self.knot)
        )
        why = f"shape distance {d:.3f}" + (f" (tolerance {self.tol:.3f})" if self.shape else " (not judged)")
        if loop is not None:
            why += ", closed loop" if loop else ", no closed loop"
        if knot is not None:
            why += f", {knot}" + ("" if knot == self.knot else f" (the goal ties a {self.knot})")
        return Verdict(success=bool(ok), distance=d, loop=loop, detail=why, knot=knot)


def judge(task: TaskSpec, goal: np.ndarray, final: np.ndarray, tol: float) -> Verdict:
    """Success of a repeat of a shipped task whose rope ended as ``final`` (N, 3), against the
    goal (N, 3), with shape tolerance ``tol`` (see ``tolerance``): :class:`Judge`. A task that
    ties a knot (``TaskSpec.knot``) is judged by that knot alone: tied when the final rope, closed
    far outside the knot (``ropecpd.topology.closed``), is that knot."""
    if task.knot is not None:
        return Judge(goal=np.asarray(goal, float), tol=tol, loop=False, knot=task.knot, shape=False).verdict(
            final
        )
    return Judge.of(goal, tol, loop=task.loop).verdict(final)


# --------------------------------------------------------------------------------------------
# Teaching the shipped tasks: python -m app.tasks [--task NAME] [--out DIR]


def teach_shipped(name: str, out: Path, seed: int = 0) -> Path:
    """Teach task ``name`` on its training scene in a fresh simulated cell and write
    ``out/<name>.mcap`` (its steps, goal shape and tracker setting); an existing file is replaced.
    A task judged by shape keeps the simulator's rope after the last step as its goal (the judge
    compares the simulator's ropes); a task that ties a knot (``TaskSpec.knot``), judged by
    topology, keeps the tracked goal, so that every state its planner matches comes from the
    tracker. A task ``taught_on_spheres`` is taught on the rope colliding as spheres."""
    from app.scenes import training_rope
    from app.sim import SimCell, SimConfig

    task = spec(name)
    work = Path(tempfile.mkdtemp(prefix=f"ropecpd-teach-{name}-"))
    library = Library(work).load()
    with SimCell(SimConfig(rope_spheres=task.taught_on_spheres), seed=seed) as cell:
        cell.reset(seed, nodes=training_rope(cell.config.rope_nodes, cell.config.rope_length))
        station = Station(cell)
        settle(station)
        teach_task(task, station, library)
        truth = cell.ground_truth()
        if truth is not None and task.knot is None:
            # a task judged by shape keeps the simulator's goal (the judge compares the
            # simulator's ropes); a knot, judged by topology, keeps its tracked goal
            library.set_goal(name, truth)
    out.mkdir(parents=True, exist_ok=True)
    target = out / f"{name}.mcap"
    shutil.copy(work / f"{name}.mcap", target)
    shutil.rmtree(work, ignore_errors=True)
    return target


def main(argv: list[str] | None = None) -> int:
    from server.settings import default_recordings_dir

    p = argparse.ArgumentParser(prog="python -m app.tasks", description="teach the shipped tasks")
    p.add_argument("--task", action="append", choices=sorted(TASKS), help="default: every task")
    p.add_argument("--out", type=Path, default=default_recordings_dir())
    args = p.parse_args(argv)
    for name in args.task or list(TASKS):
        t = time.perf_counter()
        path = teach_shipped(name, args.out)
        print(f"{name}: taught in {time.perf_counter() - t:.0f} s -> {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
