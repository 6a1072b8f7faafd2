"""How fast the console keeps the scene up to date, headless (no browser needed).

Run: ``.venv/bin/python bench/console_rate.py [--seconds 8]``. Target (issue 7): at least 10
scene updates per second with 5,000-point clouds while tracking.

Every figure comes from a real ``app.console.Console`` (viser server, both arms as URDFs, cell,
tracker, service). An update counts only when it carries a cloud newer than the last counted one
(a later cell time) and the rope tracked in it; each row says how many points those clouds had and
how old they were when drawn (from reading the cell's state for the render to the scene handles
being set).

1. **live, console camera (pipelined)**: the console's own loop (step the cell by the wall-clock
   time, take a cloud of the camera at 680 x 510 through ``app.sim.mirror.MirrorCamera``, track,
   draw) while the left arm, holding the rope's end, sweeps it 20 cm back and forth by
   lead-through. The loop reads the cell's poses and a child process renders and segments them
   while the loop tracks, draws and steps; a cloud's age counts from the reading of its poses.
   **in the loop**: the same camera rendered in the loop itself, one frame after the other.
2. **live, SimCell.cloud**: the same with the cell's own ``cloud`` (pybullet's tiny renderer on
   the whole image, table included): what the console did before.
3. **track + draw**: clouds of the same camera recorded beforehand while dragging, with the
   arm's joints; each update tracks one and draws it and the arm as it stood (the console's own
   cost, as with a real camera's frames; nothing simulated or rendered).

4. **executing**: the console repeating a step of the shipped ``z_shape`` task ("Repeat one
   step", on the trial rope ``ropecpd repeat`` lays) while it is measured: the cloud, the tracked
   rope and the arms drawn from the task loop's frames (``app.loop.Repeater``'s ``on_frame``, every
   camera frame of the cell's clock, ``Console.frame_period``, through the camera's pipeline)
   over the step's motion, in alternation with the console idle (its own loop, the arms still)
   on the same rope, ``--executing-rounds`` of each. Target (issue 15): at least 90 % of the idle
   rate.

The console takes no frame sooner than its camera would give one (``CameraModel.fps``, 30), so
the live rows top out near 30 updates/s; ``--fps`` sets the console camera's rate for a run (a
high rate shows what the loop itself can do).
5. **streaming to Foxglove**: the live row with ``--foxglove``, in alternating windows (ABBA per
   round, ``--foxglove-rounds``): no viewer, and a viewer subscribed to every topic (cloud, rope,
   estimate, arms, link frames, camera image) in a process of its own reading everything
   (``python -m server.live_client``, as Foxglove would). Target (issue 18): within 10 % of the
   updates without. Then a viewer that subscribes to every topic and stops reading (SIGSTOP) for
   ``--stalled-seconds`` (120): how much the console's memory (this process) grows, target at
   most 50 MB, and its update rate meanwhile (the cell must not wait for it).

With no browser connected viser serialises but sends nothing; the row "Chromium connected" has a
headless Chromium (software WebGL, on the same 2 cores) showing the console while it is measured
(skipped without Chromium, or with --no-browser). "renders/s": frames the mirror renderer drew
(a frame whose poses are all unchanged is not drawn again). Wall-clock figures depend on the
machine and its load (this one has 2 cores, shared): the load average is printed with them.
Nothing here gates CI.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from app.cell import Waypoint
from app.console import CAMERA, HEADLESS_CHROMIUM_ARGS, CameraCell, Console
from app.sim.cell import SimCell, SimConfig
from app.teaching import Observation, tool_down

ROOT = Path(__file__).resolve().parent.parent
SWEEP = 0.2  # metres either way
RUN = SimpleNamespace(camera=CAMERA)  # the console camera of this run (--fps)
SWEEP_PERIOD = 4.0  # seconds


def _port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _start(
    cell: SimCell,
    mirror: bool = True,
    pipeline: bool = True,
    foxglove: int | None = None,
    recordings: Path | None = None,
) -> Console:
    return Console.start(
        port=_port(),
        service_port=_port(),
        recordings=recordings or Path(tempfile.mkdtemp()),
        cell=cell,
        mirror_camera=mirror,
        camera_pipeline=pipeline,
        foxglove=foxglove,
    )


def _grasp_end(console: Console) -> np.ndarray:
    """Close the left gripper on the rope end nearer the left arm; returns that end."""
    cell = console.station.cell
    truth = cell.ground_truth()
    base = np.array([0.0, 0.5, 0.0])
    end = truth[0] if np.linalg.norm(truth[0] - base) < np.linalg.norm(truth[-1] - base) else truth[-1]
    R = tool_down("left")
    with console.station.lock:
        out = cell.execute(
            {"left": [Waypoint("left", end + [0, 0, 0.06], R), Waypoint("left", end, R, "closed")]}
        )
    if not out.ok:
        raise RuntimeError(f"could not grasp the rope's end: {out.detail}")
    return end


def _counted(updates: list, t0: float, t1: float) -> list:
    """Updates drawn in [t0, t1] that carry a newer cloud than the previous counted one."""
    out, last = [], -np.inf
    for u in updates:
        if t0 <= u.drawn <= t1 and u.cell_time > last and u.nodes > 0:
            out.append(u)
            last = u.cell_time
    return out


def _browser(url: str):  # -> a context manager holding a headless Chromium on the console
    """Headless Chromium (Debian's, through Playwright) showing the console, so that viser
    really sends every update over its websocket; None when there is none."""
    import contextlib

    chromium = os.environ.get("ROPECPD_CHROMIUM", "/usr/bin/chromium")
    if not os.path.exists(chromium):
        return None

    @contextlib.contextmanager
    def run():
        from playwright.sync_api import sync_playwright

        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=chromium, args=HEADLESS_CHROMIUM_ARGS, headless=True)
            page = browser.new_page(viewport={"width": 1100, "height": 680})
            page.goto(url)
            page.wait_for_selector("canvas", timeout=60_000)
            try:
                yield page
            finally:
                browser.close()

    return run()


@contextlib.contextmanager
def _sweeping(console: Console) -> Iterator[None]:
    """The left arm grasps the rope's end and sweeps it +-SWEEP by lead-through (the operator
    dragging the rope), for as long as the block runs."""
    cell = console.station.cell
    with console.live.hold():  # the loop waits while the arm grasps the rope
        time.sleep(0.3)
        end = _grasp_end(console)
    stop = threading.Event()

    def sweep() -> None:
        R, t_start = tool_down("left"), time.monotonic()
        while not stop.is_set():
            phase = 2 * np.pi * (time.monotonic() - t_start) / SWEEP_PERIOD
            with console.station.lock:
                cell.follow("left", end + [SWEEP * np.sin(phase), 0.0, 0.04], R)
            time.sleep(0.05)

    driver = threading.Thread(target=sweep, daemon=True)
    driver.start()
    time.sleep(1.0)
    try:
        yield
    finally:
        stop.set()
        driver.join()


def _window(console: Console, seconds: float) -> dict[str, float]:
    """The scene's updates over the next ``seconds``: rate, points, cloud ages, renders, load."""
    seen = console.station.cell
    camera = seen.camera if isinstance(seen, CameraCell) else None

    def frames() -> int:  # rendered here, and delivered by the render process
        return camera.renderer.rendered + camera.streamed if camera is not None else 0

    rendered0 = frames()
    load0 = os.getloadavg()[0]
    t0 = time.monotonic()
    time.sleep(seconds)
    t1 = time.monotonic()
    load1 = os.getloadavg()[0]
    rendered = (frames() - rendered0) if camera is not None else float("nan")
    if camera is not None and camera.broken:
        print(f"  (the camera pipeline was off: {camera.broken})")
    ups = _counted(list(console.scene.updates), t0, t1)
    ages = np.array([u.age for u in ups if u.age is not None])
    pts = np.array([u.points for u in ups])
    return {
        "rate": len(ups) / (t1 - t0),
        "points_median": float(np.median(pts)) if len(pts) else 0.0,
        "points_min": float(pts.min()) if len(pts) else 0.0,
        "age_median": float(np.median(ages)) if len(ages) else float("nan"),
        "age_p90": float(np.percentile(ages, 90)) if len(ages) else float("nan"),
        "load": 0.5 * (load0 + load1),
        "rendered": rendered / (t1 - t0),
    }


def live(seconds: float, mirror: bool, browser: bool = False, pipeline: bool = True) -> dict[str, float]:
    cell = SimCell(SimConfig(camera=RUN.camera), seed=3, shape="bent")
    console = _start(cell, mirror, pipeline)
    viewer = _browser(console.url) if browser else None
    if browser and viewer is None:
        console.close()
        return {}
    try:
        with contextlib.ExitStack() as stack:
            if viewer is not None:
                stack.enter_context(viewer)
                end = time.monotonic() + 60
                while not console.server.get_clients() and time.monotonic() < end:
                    time.sleep(0.1)
            with _sweeping(console):
                return _window(console, seconds)
    finally:
        console.close()


@contextlib.contextmanager
def _foxglove_viewer(url: str, *, stalled: bool = False) -> Iterator[subprocess.Popen]:
    """A Foxglove viewer in a process of its own (``python -m server.live_client``: subscribed to
    every topic, image included, reading everything, as Foxglove itself would). stalled: once
    subscribed it is stopped (SIGSTOP) and reads nothing more."""
    proc = subprocess.Popen(
        [sys.executable, "-m", "server.live_client", url], stdout=subprocess.PIPE, text=True, cwd=ROOT
    )
    try:
        assert proc.stdout is not None
        if proc.stdout.readline().strip() != "subscribed":
            raise RuntimeError("the viewer did not subscribe")
        time.sleep(1.0)  # every channel advertised and subscribed (images, arms) by now
        if stalled:
            os.kill(proc.pid, signal.SIGSTOP)
        yield proc
    finally:
        if stalled:
            os.kill(proc.pid, signal.SIGCONT)
        proc.send_signal(signal.SIGINT)
        try:
            proc.communicate(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.communicate()


def _thread_cpu(native_id: int | None) -> float:
    """CPU seconds (user + system) the thread ``native_id`` of this process has used."""
    import psutil

    for t in psutil.Process().threads():
        if t.id == native_id:
            return t.user_time + t.system_time
    return float("nan")


def foxglove(seconds: float, rounds: int) -> list[tuple[str, dict[str, float]]]:
    """The live row with the console streaming to Foxglove (``--foxglove``), in alternating
    windows of ``seconds``: no viewer, then a viewer subscribed to every topic, and back (ABBA
    each round, so that a drift of the machine's load weighs on both alike). Besides the rate,
    the CPU time the scene loop's thread spends per update, and how much of it went into
    streaming (``CellStream.frame``): figures the machine's load bends less than wall time."""
    cell = SimCell(SimConfig(camera=RUN.camera), seed=3, shape="bent")
    console = _start(cell, foxglove=0)
    stream = console.stream
    assert stream is not None
    spent = [0.0]
    frame = stream.frame

    def timed(*args: object, **kw: object) -> None:
        t = time.thread_time()
        frame(*args, **kw)  # type: ignore[arg-type]
        spent[0] += time.thread_time() - t

    stream.frame = timed  # type: ignore[method-assign]
    loop = next(t.native_id for t in threading.enumerate() if t.name == "console-loop")  # the scene loop
    windows: dict[bool, list[dict[str, float]]] = {False: [], True: []}
    try:
        with _sweeping(console):
            for r in range(rounds):
                for watched in (False, True, True, False) if r % 2 == 0 else (True, False, False, True):
                    with _foxglove_viewer(console.foxglove_url) if watched else contextlib.nullcontext():
                        cpu0, spent0, n0 = _thread_cpu(loop), spent[0], console.scene.drawn
                        row = _window(console, seconds)
                        drawn = max(1, console.scene.drawn - n0)
                        row["loop_ms"] = 1e3 * (_thread_cpu(loop) - cpu0) / drawn
                        row["stream_ms"] = 1e3 * (spent[0] - spent0) / drawn
                        windows[watched].append(row)
    finally:
        console.close()

    def mean(rows: list[dict[str, float]]) -> dict[str, float]:
        return {k: float(np.nanmean([r[k] for r in rows])) for k in rows[0]}

    for watched, rows in windows.items():
        rates = ", ".join(f"{r['rate']:.1f}" for r in rows)
        m = mean(rows)
        print(
            f"  ({'a viewer' if watched else 'no viewer'}: {rates} updates/s, window by window; the loop's "
            f"CPU {m['loop_ms']:.1f} ms an update, {m['stream_ms']:.2f} ms of it streaming)"
        )
    return [
        (f"  no viewer ({len(windows[False])} windows)", mean(windows[False])),
        (f"  viewer on every topic ({len(windows[True])} windows)", mean(windows[True])),
    ]


def stalled_viewer(seconds: float) -> dict[str, float]:
    """A viewer that subscribes to every topic and then stops reading, for ``seconds``: the
    console's memory (this process's resident set) and its update rate meanwhile."""
    import psutil

    me = psutil.Process()
    cell = SimCell(SimConfig(camera=RUN.camera), seed=3, shape="bent")
    console = _start(cell, foxglove=0)
    try:
        with _sweeping(console):
            before = _window(console, 8.0)
            with _foxglove_viewer(console.foxglove_url, stalled=True):
                rss0 = peak = me.memory_info().rss
                t0 = time.monotonic()
                rates = []
                while time.monotonic() - t0 < seconds:
                    rates.append(_window(console, 5.0)["rate"])
                    peak = max(peak, me.memory_info().rss)
                rss1 = me.memory_info().rss
    finally:
        console.close()
    return {
        "rate_before": before["rate"],
        "rate_stalled": float(np.mean(rates)),
        "rate_stalled_min": float(np.min(rates)),
        "grown_peak_mb": (peak - rss0) / 1e6,
        "grown_end_mb": (rss1 - rss0) / 1e6,
        "seconds": time.monotonic() - t0,
    }


def _drag_frames(console: Console, n: int) -> list:
    """n (cloud, left arm's joints) from the console's camera while the left arm drags the
    rope's end."""
    cell = console.station.cell
    end = _grasp_end(console)
    R = tool_down("left")
    frames = []
    for k in range(n):
        with console.station.lock:
            cell.follow("left", end + [SWEEP * np.sin(k / n * np.pi), 0.0, 0.04], R)
            cell.step(0.05)
            js = cell.joints("left")
            frames.append((cell.cloud(None), np.concatenate([js.positions, [js.gripper_width / 2]])))
    return frames


def track_and_draw(seconds: float) -> dict[str, float]:
    cell = SimCell(SimConfig(camera=RUN.camera), seed=3, shape="bent")
    console = _start(cell)
    try:
        with console.live.hold():  # the loop waits: this figure drives the scene itself
            time.sleep(0.3)
            frames = _drag_frames(console, 60)
            tracker = console.station.tracker
            load0 = os.getloadavg()[0]
            count, start = 0, time.perf_counter()
            while time.perf_counter() - start < seconds:
                cloud, q = frames[count % len(frames)]
                nodes = tracker.update(cloud.points)
                console.scene.arms["left"].update(q)  # the arm as it stood for that frame
                console.draw_observation(Observation(cloud, nodes, cloud.time, tracker.quality))
                count += 1
            rate = count / (time.perf_counter() - start)
        pts = np.array([len(f.points) for f, _ in frames])
        return {
            "rate": rate,
            "points_median": float(np.median(pts)),
            "points_min": float(pts.min()),
            "age_median": float("nan"),
            "age_p90": float("nan"),
            "load": 0.5 * (load0 + os.getloadavg()[0]),
            "rendered": float("nan"),
        }
    finally:
        console.close()


def executing(seconds: float, rounds: int) -> list[tuple[str, dict[str, float]]]:
    """The console idle, then repeating a step of ``z_shape`` ("Repeat one step"), ``rounds``
    times on a new trial rope each: the scene's updates while the arms are still (``seconds``)
    and over each step's motion (from its first part to its last, as ``on_progress`` says)."""
    import shutil

    lib = Path(tempfile.mkdtemp())
    shutil.copy(ROOT / "recordings" / "z_shape.mcap", lib)
    cell = SimCell(SimConfig(camera=RUN.camera), seed=0, shape="straight")
    console = _start(cell, recordings=lib)
    panel = console.repeat_panel
    moving: list[float] = []  # wall-clock times of the motion's parts
    shown = panel.show_progress

    def progress(p) -> None:  # noqa: ANN001 - app.loop.Progress
        if p.phase == "executing":
            moving.append(time.monotonic())
        shown(p)

    console.repeater.on_progress = progress
    rows: dict[str, list[dict[str, float]]] = {"idle": [], "executing": []}
    try:
        console.choose_task("z_shape")
        for r in range(rounds):
            done = console.actions.start("Resetting", lambda r=r: panel.reset(r, "trial"))
            assert done is not None
            done.result(timeout=120)
            time.sleep(1.0)
            rows["idle"].append(_window(console, seconds))
            moving.clear()
            load0 = os.getloadavg()[0]
            run = console.actions.start("Repeating one step", panel.repeat_one)
            assert run is not None
            run.result(timeout=600)
            if len(moving) < 2:
                raise RuntimeError(f"round {r}: the step did not move ({panel.text.content})")
            t0, t1 = moving[0], moving[-1]
            ups = _counted(list(console.scene.updates), t0, t1)
            pts = np.array([u.points for u in ups])
            ages = np.array([u.age for u in ups if u.age is not None])
            rows["executing"].append(
                {
                    "rate": len(ups) / (t1 - t0),
                    "points_median": float(np.median(pts)) if len(pts) else 0.0,
                    "points_min": float(pts.min()) if len(pts) else 0.0,
                    "age_median": float(np.median(ages)) if len(ages) else float("nan"),
                    "age_p90": float(np.percentile(ages, 90)) if len(ages) else float("nan"),
                    "load": 0.5 * (load0 + os.getloadavg()[0]),
                    "rendered": float("nan"),
                    "seconds": t1 - t0,
                }
            )
    finally:
        console.close()
    for kind, rs in rows.items():
        print(f"  ({kind}: " + ", ".join(f"{x['rate']:.1f}" for x in rs) + " updates/s, round by round)")

    def median(rs: list[dict[str, float]]) -> dict[str, float]:
        values = {k: np.array([x[k] for x in rs]) for k in rs[0]}
        return {
            k: float(np.median(v[~np.isnan(v)])) if (~np.isnan(v)).any() else float("nan")
            for k, v in values.items()
        }

    return [
        (f"  idle, arms still ({rounds} windows, median)", median(rows["idle"])),
        (f"  executing a z_shape step ({rounds} motions, median)", median(rows["executing"])),
    ]


def _print(rows: list[tuple[str, dict[str, float] | None]]) -> None:
    print(
        f"  {'':<38} {'updates/s':>9} {'points (median, min)':>21}"
        f" {'cloud age ms (median, p90)':>27} {'renders/s':>9} {'load':>5}"
    )
    for name, r in rows:
        if r is None:
            print(f"  {name}")
            continue
        age = "-" if np.isnan(r["age_median"]) else f"{1000 * r['age_median']:.0f}, {1000 * r['age_p90']:.0f}"
        pts = f"{r['points_median']:.0f}, {r['points_min']:.0f}"
        renders = "-" if np.isnan(r["rendered"]) else f"{r['rendered']:.1f}"
        print(f"  {name:<40} {r['rate']:9.1f} {pts:>21} {age:>27} {renders:>9} {r['load']:5.2f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=8.0)
    ap.add_argument("--fps", type=float, default=CAMERA.fps, help="the console camera's frame rate")
    ap.add_argument(
        "--no-browser", action="store_true", help="skip the row with a headless Chromium connected"
    )
    ap.add_argument("--foxglove-rounds", type=int, default=3, help="ABBA rounds of the Foxglove rows")
    ap.add_argument("--stalled-seconds", type=float, default=120.0, help="how long a viewer stalls")
    ap.add_argument("--only-foxglove", action="store_true", help="only the Foxglove rows")
    ap.add_argument("--executing-rounds", type=int, default=3, help="idle / executing rounds")
    ap.add_argument("--only-executing", action="store_true", help="only the idle and executing rows")
    args = ap.parse_args()
    RUN.camera = dataclasses.replace(CAMERA, fps=args.fps)
    print("console scene updates per second (target: >= 10 with 5,000-point clouds while tracking)")
    print(
        f"camera {CAMERA.width} x {CAMERA.height} at {RUN.camera.fps:g} fps;"
        f" the left arm sweeps the rope's end +-{SWEEP * 100:.0f} cm"
    )
    rows: list[tuple[str, dict[str, float] | None]] = []
    if not args.only_foxglove:
        run = executing(args.seconds, args.executing_rounds)
        rows += [("the console while the arms execute, alternating with it idle:", None), *run]
        ratio = run[1][1]["rate"] / run[0][1]["rate"]
        if args.only_executing:
            _print(rows)
            print(f"  executing: {ratio:.2f} x the idle updates (target: >= 0.90)")
            return
    if not args.only_foxglove and not args.only_executing:
        lives: list[tuple[str, dict[str, float] | None]] = [
            ("live, console camera (pipelined)", live(args.seconds, mirror=True)),
            ("live, console camera, in the loop", live(args.seconds, mirror=True, pipeline=False)),
            ("live, SimCell.cloud (whole image)", live(args.seconds, mirror=False)),
            ("track + draw, recorded clouds", track_and_draw(args.seconds)),
        ]
        if not args.no_browser:
            row = live(args.seconds, mirror=True, browser=True)
            if row:
                lives.insert(1, ("live, console camera, Chromium connected", row))
        rows = lives + rows
    fox = foxglove(args.seconds, args.foxglove_rounds)
    rows += [("live, console camera, streaming to Foxglove (--foxglove), alternating:", None), *fox]
    _print(rows)
    fox_ratio = fox[1][1]["rate"] / fox[0][1]["rate"]
    if not args.only_foxglove:
        print(f"  executing: {ratio:.2f} x the idle updates (target: >= 0.90)")
    print(f"  a Foxglove viewer on every topic: {fox_ratio:.2f} x the updates without (target: >= 0.90)")
    st = stalled_viewer(args.stalled_seconds)
    print(
        f"  a viewer that stops reading, {st['seconds']:.0f} s: the console's memory grew "
        f"{st['grown_peak_mb']:.1f} MB at most ({st['grown_end_mb']:.1f} MB at the end; target: <= 50); "
        f"{st['rate_stalled']:.1f} updates/s meanwhile (slowest 5 s: {st['rate_stalled_min']:.1f}), "
        f"{st['rate_before']:.1f} before"
    )


if __name__ == "__main__":
    main()
