"""How fast the console keeps the scene up to date, headless (no browser needed).

Run: ``.venv/bin/python bench/console_rate.py [--seconds 8]``. Target (issue 7): at least 10
scene updates per second with 5,000-point clouds while tracking.

Three figures, each from a real ``app.console.Console`` (viser server, both arms as URDFs, cell,
tracker):

1. **track + draw, 5,000-point clouds**: clouds of about 5,000 points from the simulated camera at
   680 x 510, taken beforehand while the left arm drags the rope; each update tracks one
   (``Tracker.update``) and puts it in the scene (cloud, rope line, nodes, arms). This is the
   console's own cost; a real camera renders nothing in this process.
2. **live loop, 5,000-point clouds**: the console's background loop as it runs (step the cell by
   the wall-clock time, render the simulated camera, track, draw), camera at 680 x 510.
3. **live loop, default camera**: the same with the cell's default 320 x 240 camera (the
   console's default; about 1,200 rope points).

With no browser connected viser serialises but sends nothing; wall-clock figures depend on the
machine and its load (this one has 2 cores); nothing here gates CI.
"""

from __future__ import annotations

import argparse
import socket
import tempfile
import time
from pathlib import Path

import numpy as np

from app.cell import Waypoint
from app.console import Console
from app.sim.camera import CameraModel
from app.sim.cell import SimCell, SimConfig
from app.teaching import Observation, tool_down

BIG = CameraModel(width=680, height=510)


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(cell: SimCell) -> Console:
    return Console.start(port=_port(), service_port=_port(), recordings=Path(tempfile.mkdtemp()), cell=cell)


def _drag_frames(cell: SimCell, n: int) -> list:
    """n clouds (all points) while the left arm drags the rope's nearest end sideways."""
    truth = cell.ground_truth()
    end = (
        truth[0]
        if np.linalg.norm(truth[0] - [0, 0.5, 0]) < np.linalg.norm(truth[-1] - [0, 0.5, 0])
        else truth[-1]
    )
    R = tool_down("left")
    cell.execute({"left": [Waypoint(end + [0, 0, 0.06], R), Waypoint(end + [0, 0, 0.0], R, "closed")]})
    frames = []
    for k in range(n):
        target = end + [0.25 * np.sin(k / n * np.pi), 0.0, 0.04]
        cell.follow("left", target, R)
        cell.step(0.05)
        frames.append(cell.cloud(None))
    return frames


def track_and_draw(seconds: float) -> tuple[float, float]:
    cell = SimCell(SimConfig(camera=BIG), seed=3, shape="bent")
    console = _start(cell)
    try:
        console._busy.set()  # pause the background loop: this figure drives the scene itself
        time.sleep(0.3)
        frames = _drag_frames(cell, 60)
        tracker = console.station.tracker
        count, start = 0, time.perf_counter()
        while time.perf_counter() - start < seconds:
            cloud = frames[count % len(frames)]
            nodes = tracker.update(cloud.points)
            console._last_q.clear()  # redraw both arms every time, as when they move
            console.draw_observation(Observation(cloud, nodes, cloud.time, tracker.quality))
            count += 1
        rate = count / (time.perf_counter() - start)
        return rate, float(np.mean([len(f.points) for f in frames]))
    finally:
        console.close()


def live(camera: CameraModel | None, seconds: float) -> tuple[float, float]:
    cell = SimCell(SimConfig() if camera is None else SimConfig(camera=camera), seed=3, shape="bent")
    console = _start(cell)
    try:
        time.sleep(1.0)
        t0 = time.monotonic()
        time.sleep(seconds)
        t1 = time.monotonic()
        points = len(console.station.latest.cloud.points)
        stamps = [t for t in console._updates if t0 <= t <= t1]  # the last 400 update times
        return len(stamps) / (t1 - t0), float(points)
    finally:
        console.close()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    args = ap.parse_args()
    print("console scene updates per second (target: >= 10 with 5,000-point clouds while tracking)")
    rows = [
        ("track + draw, 680x510 camera clouds", *track_and_draw(args.seconds)),
        ("live loop (sim + render + track + draw), 680x510", *live(BIG, args.seconds)),
        ("live loop, default 320x240 camera", *live(None, args.seconds)),
    ]
    for name, rate, points in rows:
        print(f"  {name:<52} {rate:6.1f} /s   {points:6.0f} points/cloud")


if __name__ == "__main__":
    main()
