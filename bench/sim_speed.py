"""Figures of the simulated cell: speed, camera, IK, rope stretch, and tracking on its clouds.

Run: ``.venv/bin/python bench/sim_speed.py [--seed S] [--ik N] [--tracker-only [--seeds K]
[--depth-only]]``. Targets (issue 5): the
simulation at least 5x real time with both arms and the rope; a camera cloud in at most 40 ms; IK
median at most 0.5 ms with at least 98 % success on reachable targets over the table; the rope
stretching by at most 5 % under a grasp-and-pull; ``ropecpd.Tracker`` within 1 cm mean of the
ground truth while an arm drags the rope. Wall-clock figures depend on the machine and its load;
nothing here gates CI.
"""

from __future__ import annotations

import argparse
import os
import time

import numpy as np
from scipy.spatial.transform import Rotation

import ropecpd
from app.cell import Waypoint
from app.sim import SimCell, SimConfig
from app.sim.cell import arm_base
from app.sim.kinematics import HOME, PandaKinematics
from app.teaching import Hold


def row(name: str, value: str, target: str, ok: bool | None) -> None:
    mark = "" if ok is None else ("ok" if ok else "MISSED")
    print(f"  {name:<48} {value:>18}   target {target:<12} {mark}")


def down(cell: SimCell, arm: str) -> np.ndarray:
    return cell.kinematics(arm).fk(HOME)[1]


def nearest_node(gt: np.ndarray, point: tuple[float, float], nodes: slice = slice(None)) -> int:
    idx = np.arange(len(gt))[nodes]
    return int(idx[np.argmin(np.linalg.norm(gt[idx, :2] - np.asarray(point), axis=1))])


def grasp_waypoints(g: np.ndarray, r: np.ndarray, arm: str = "left") -> list[Waypoint]:
    at = g + [0.0, 0.0, 0.004]
    return [Waypoint(arm, at + [0, 0, 0.08], r), Waypoint(arm, at, r), Waypoint(arm, at, r, "closed")]


def bench_speed(cell: SimCell, seed: int) -> None:
    cfg = cell.config
    print(f"simulation speed (time step {cfg.time_step:.4f} s, {cfg.solver_iterations} solver iterations)")
    cell.reset(seed, "s")
    t, c = time.perf_counter(), time.process_time()
    cell.step(5.0)
    idle, idle_cpu = 5.0 / (time.perf_counter() - t), 5.0 / (time.process_time() - c)
    row("idle (arms holding, rope at rest)", f"{idle:.1f}x real time", ">= 5x", idle >= 5)
    row("  the same per CPU second of this process", f"{idle_cpu:.1f}x", "", None)

    cell.reset(seed, "s")
    gt = cell.ground_truth()
    g = gt[nearest_node(gt, (0.0, 0.5), slice(10, 40))]
    rl, rr = down(cell, "left"), down(cell, "right")
    left = grasp_waypoints(g, rl) + [
        Waypoint("left", g + [0.0, 0.0, 0.12], rl, "closed"),
        Waypoint("left", g + [0.15, -0.15, 0.05], rl, "closed"),
        Waypoint("left", g + [0.15, -0.15, 0.015], rl, "closed"),
        Waypoint("left", g + [0.15, -0.15, 0.015], rl, "open"),
        Waypoint("left", g + [0.15, -0.15, 0.1], rl, "open"),
    ]
    # the right arm moves on its own side meanwhile
    right_path = ([-0.2, -0.2, 0.3], [-0.3, -0.25, 0.2], [-0.1, -0.2, 0.35], [-0.25, -0.15, 0.25])
    right = [Waypoint("right", p, rr) for p in right_path]
    t, c = time.perf_counter(), time.process_time()
    out = cell.execute({"left": left, "right": right})
    wall, cpu = time.perf_counter() - t, time.process_time() - c
    moving = out.duration / wall
    row(
        f"both arms moving, left drags the rope ({out.status})",
        f"{moving:.1f}x real time",
        ">= 5x",
        moving >= 5,
    )
    row("  the same per CPU second of this process", f"{out.duration / cpu:.1f}x", "", None)
    print(f"  ({out.duration:.1f} s simulated in {wall:.2f} s, IK planning included; load average {load()})")


def load() -> str:
    try:
        return " ".join(f"{x:.1f}" for x in os.getloadavg())
    except OSError:
        return "unknown"


def bench_camera(cell: SimCell, seed: int) -> None:
    cam = cell.config.camera
    print(f"camera cloud ({cam.width}x{cam.height}, tiny renderer, segmentation, noise, voxel grid)")
    cell.reset(seed, "random")
    for target, label in ((200, "downsampled to ~200 points"), (None, "every rope pixel")):
        times, cpu, sizes = [], [], []
        for _ in range(15):
            t, c = time.perf_counter(), time.process_time()
            cloud = cell.cloud(target)
            times.append(time.perf_counter() - t)
            cpu.append(time.process_time() - c)
            sizes.append(len(cloud.points))
        med = 1e3 * float(np.median(times))
        row(f"{label} ({int(np.median(sizes))} points)", f"{med:.1f} ms median", "<= 40 ms", med <= 40)
        row("  the same in CPU time of this process", f"{1e3 * np.median(cpu):.1f} ms", "", None)


def bench_ik(n: int, seed: int) -> None:
    print(f"inverse kinematics (pinocchio, DLS on log6), {n} reachable targets over the table")
    rng = np.random.default_rng(seed)
    kin = PandaKinematics(arm_base(SimConfig().arm_y))  # the left arm
    targets = []
    while len(targets) < n:  # reachable by construction: the pose of some joint configuration
        p, r = kin.fk(rng.uniform(kin.lower, kin.upper))
        if abs(p[0]) < 0.6 and abs(p[1]) < 0.42 and 0.005 < p[2] < 0.5 and r[2, 2] < -0.5:
            targets.append((p, r))
    times, ok, pos_err, rot_err = [], 0, [], []
    warm_times = []
    for p, r in targets:
        t = time.perf_counter()
        res = kin.ik(p, r)
        times.append(time.perf_counter() - t)
        if res.success:
            ok += 1
            p2, r2 = kin.fk(res.q)
            pos_err.append(np.linalg.norm(p2 - p))
            rot_err.append(np.degrees(Rotation.from_matrix(r2.T @ r).magnitude()))
            # warm start: the next pose of a motion 5 mm on, from this solution
            t = time.perf_counter()
            kin.ik(p + [0.005, 0.0, 0.0], r, q0=res.q)
            warm_times.append(time.perf_counter() - t)
    med = 1e3 * float(np.median(times))
    rate = ok / n
    row("median time, cold (from home)", f"{med:.3f} ms", "<= 0.5 ms", med <= 0.5)
    row("success rate", f"{100 * rate:.1f} %", ">= 98 %", rate >= 0.98)
    row("mean time, cold", f"{1e3 * np.mean(times):.3f} ms", "", None)
    row("median time, warm start (5 mm step)", f"{1e3 * np.median(warm_times):.3f} ms", "", None)
    row(
        "worst IK->FK error of the solved",
        f"{1e3 * max(pos_err):.3f} mm {max(rot_err):.3f} deg",
        "1 mm 0.5 deg",
        max(pos_err) <= 1e-3 and max(rot_err) <= 0.5,
    )


def bench_stretch(cell: SimCell, seed: int) -> None:
    print("rope stretch under grasp-and-pull (sum of link gaps / rope length)")
    worst_total, worst_link = 0.0, 0.0
    for s, shape in ((seed, "straight"), (seed + 1, "s"), (seed + 2, "random")):
        cell.reset(s, shape)
        gt = cell.ground_truth()
        r = down(cell, "left")
        end = 0 if gt[0, 1] > gt[-1, 1] else 49  # the end nearer the left arm
        g = gt[end]
        out = cell.execute({"left": grasp_waypoints(g, r)})
        assert out.events and out.events[-1].grasped, out
        # pull along the table, away from the rope's other end, as fast as lead-through allows
        away = g[:2] - gt[49 - end, :2]
        away /= np.linalg.norm(away)
        goal = g + np.r_[away * 0.25, 0.03]
        goal[:2] = np.clip(goal[:2], [-0.5, -0.3], [0.5, 0.35])
        cell.follow("left", goal, r)
        for _ in range(60):
            cell.step(1.0 / 30.0)
            gaps = cell.link_gaps()
            worst_total = max(worst_total, gaps.sum() / cell.config.rope_length)
            worst_link = max(worst_link, gaps.max() / (cell.config.rope_length / cell.config.rope_nodes))
    row("worst whole-rope stretch", f"{100 * worst_total:.2f} %", "<= 5 %", worst_total <= 0.05)
    row("worst single link stretch", f"{100 * worst_link:.1f} %", "", None)


def distance_to_polyline(points: np.ndarray, chain: np.ndarray) -> np.ndarray:
    """(K,) distance of each point to the polyline through ``chain`` (N, 3), metres."""
    a, ab = chain[:-1], np.diff(chain, axis=0)
    t = np.clip(np.einsum("knd,nd->kn", points[:, None] - a[None], ab) / np.einsum("nd,nd->n", ab, ab), 0, 1)
    return np.linalg.norm(points[:, None] - (a[None] + t[..., None] * ab[None]), axis=-1).min(axis=1)


def lead_through(cell: SimCell, arm: str, path: list[np.ndarray], r: np.ndarray, speed: float, rate: float):
    """Drag the arm's target along a polyline at ``speed`` m/s, as an operator drags a waypoint;
    yields after every camera frame period (1 / rate s)."""
    here = cell.pose(arm).position
    for p in path:
        p = np.asarray(p, dtype=float)
        n = max(1, int(np.ceil(np.linalg.norm(p - here) / (speed / rate))))
        for i in range(1, n + 1):
            cell.follow(arm, here + (p - here) * i / n, r)
            cell.step(1.0 / rate)
            yield
        here = p
    for _ in range(int(rate * 0.5)):  # let it come to rest
        cell.step(1.0 / rate)
        yield


def bench_tracker(
    cell: SimCell,
    seed: int,
    rate: float = 30.0,
    speed: float = 0.15,
    anchored: bool = True,
    depth: bool = False,
    seeds: int = 1,
) -> None:
    how = "the held nodes anchored to the hand (forward kinematics)" if anchored else "clouds only"
    if depth:
        how += ", and the depth image (nodes the arm hides get no points)"
    print(
        f"ropecpd.Tracker on camera clouds ({rate:.0f} Hz) while the left arm grasps the rope and drags it "
        f"along the table ({100 * speed:.0f} cm/s); {how}"
    )
    results = []
    runs = [
        (b + k, shape) for b in range(seed, seed + seeds) for k, shape in enumerate(("s", "bent", "random"))
    ]
    for s, shape in runs:
        cell.reset(s, shape)
        gt = cell.ground_truth()
        # the truth is the centres of the rope's equal capsules, one node each: the rope goes on
        # half a capsule (half a node spacing) past each end node (the cell's tracking hints)
        tracker = ropecpd.Tracker(**cell.tracking_hints().tracker_config())
        tracker.reset(gt)
        r = down(cell, "left")
        g = gt[nearest_node(gt, (0.0, 0.5), slice(10, 40))]
        errors: list[float] = []
        shape_errors: list[float] = []
        times: list[float] = []
        at = g + [0.0, 0.0, 0.004]
        phases = [
            ([at + [0, 0, 0.08], at], False),
            (
                [at + [0, 0, 0.03], at + [0.15, -0.1, 0.03], at + [0.2, -0.2, 0.03], at + [0.0, -0.25, 0.03]],
                True,
            ),
        ]
        held: Hold | None = None
        grasped = False
        for path, grasp in phases:
            if grasp and cell.close_gripper("left"):
                grasped = True
                # what the robot knows of what it holds (no ground truth): the tracked node
                # nearest the hand at the grasp and its two neighbours, as the station holds them
                held = Hold.of(tracker.nodes, cell.pose("left"))
            for _ in lead_through(cell, "left", path, r, speed, rate):
                cloud, visible = cell.cloud_and_view() if depth else (cell.cloud(), None)
                anchors = held.anchors(cell.pose("left")) if held is not None and anchored else None
                t = time.process_time()
                nodes = tracker.update(cloud.points, anchors=anchors, visible=visible)
                times.append(time.process_time() - t)
                truth = cell.ground_truth()
                errors.append(float(np.mean(np.linalg.norm(nodes - truth, axis=1))))
                shape_errors.append(float(np.mean(distance_to_polyline(nodes, truth))))
        moved = float(np.max(np.linalg.norm(cell.ground_truth() - gt, axis=1)))
        results.append(
            (
                f"{shape} {s}" if seeds > 1 else shape,
                np.mean(errors),
                np.max(errors),
                np.mean(shape_errors),
                np.median(times),
                moved,
                len(errors),
                grasped,
            )
        )
    for shape, mean, worst, along, med, moved, frames, grasped in results:
        print(
            f"  {shape:<9} {frames} frames, {'grasped' if grasped else 'GRASP MISSED (no anchors)'}, "
            f"rope moved up to {100 * moved:.0f} cm: node error mean "
            f"{100 * mean:.2f} cm (worst frame {100 * worst:.2f} cm); node to true centreline "
            f"{100 * along:.2f} cm; update {1e3 * med:.2f} ms CPU median"
        )
    overall = float(np.mean([res[1] for res in results]))
    shape_only = float(np.mean([res[3] for res in results]))
    over = f" ({len(results)} runs, reset seeds {seed}-{seed + seeds + 1})" if seeds > 1 else ""
    row(f"mean node error (node i vs capsule i){over}", f"{100 * overall:.2f} cm", "<= 1 cm", overall <= 0.01)
    row("mean distance of nodes to the true centreline", f"{100 * shape_only:.2f} cm", "", None)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--ik", type=int, default=1000, help="IK targets")
    ap.add_argument("--tracker-only", action="store_true", help="only the tracking-while-dragging part")
    ap.add_argument(
        "--seeds", type=int, default=1, help="tracking: the three shapes from each of this many seeds on"
    )
    ap.add_argument(
        "--depth-only", action="store_true", help="tracking: only the depth-aware row (the full tracker)"
    )
    args = ap.parse_args()
    with SimCell(seed=args.seed) as cell:
        if not args.tracker_only:
            bench_speed(cell, args.seed)
            bench_camera(cell, args.seed)
            bench_ik(args.ik, args.seed)
            bench_stretch(cell, args.seed)
        bench_tracker(cell, args.seed, anchored=True, depth=True, seeds=args.seeds)
        if not args.depth_only:
            bench_tracker(cell, args.seed, anchored=True, seeds=args.seeds)
            bench_tracker(cell, args.seed, anchored=False, seeds=args.seeds)


if __name__ == "__main__":
    main()
