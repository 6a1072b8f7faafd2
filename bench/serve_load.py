"""Load on the service: a real ``ropecpd serve`` process on loopback, driven like an integrator would.

Measured, in one run:

1. one WebSocket stream of 400-point frames (raw float32) into a 50-node tracker: frames per
   second and round-trip percentiles (send to answer), frames sent one after another;
2. ten trackers at once, one stream each;
3. JSON frames over HTTP (``POST /trackers/{id}/frames``, keep-alive);
4. a soak: streams and JSON frames for ``--soak-minutes`` (default 1; ``--soak-minutes 10`` for
   the full run), with the server's resident memory sampled; growth is measured from the end of
   the first minute (warm-up) to the end.

Targets (issue 6): >= 200 frames/s with p99 <= 10 ms on the stream, >= 100 JSON frames/s, memory
growth <= 5 % over the soak. Client and server share this machine's cores, so the figures are
a lower bound on what the service does alone. Nothing here gates CI.

    .venv/bin/python bench/serve_load.py [--frames 3000] [--soak-minutes 1] [--json OUT.json]
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import httpx
import numpy as np
import psutil
from websockets.sync.client import connect

N_NODES = 50
N_POINTS = 400


def rope_cloud(i: int, rng: np.random.Generator, m: int = N_POINTS) -> np.ndarray:
    """Frame i of a 1 m rope swaying across the table (about 2 mm per frame at the middle)."""
    u = rng.uniform(0.0, 1.0, m)
    phase = 0.05 * i
    y = 0.05 * np.sin(phase) * np.sin(np.pi * u)
    return np.stack([u, y, np.full(m, 0.01)], axis=1) + rng.normal(0.0, 0.002, (m, 3))


def rope_nodes() -> list[list[float]]:
    t = np.linspace(0.0, 1.0, N_NODES)
    return np.stack([t, 0 * t, np.full(N_NODES, 0.01)], axis=1).tolist()


def frames(count: int, seed: int = 0) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    return [rope_cloud(i, rng) for i in range(count)]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``ropecpd serve`` in its own process."""

    def __init__(self, recordings: Path, blas_threads: int | None = 1):
        self.port = free_port()
        env = {k: v for k, v in os.environ.items() if k != "ROPECPD_TOKEN"}
        if blas_threads:  # frames are small: one BLAS thread per frame beats a pool fighting the others
            env["OPENBLAS_NUM_THREADS"] = env["OMP_NUM_THREADS"] = str(blas_threads)
        cmd = [
            sys.executable,
            "-m",
            "app.cli",
            "serve",
            "--port",
            str(self.port),
            "--recordings",
            str(recordings),
        ]
        self.proc = subprocess.Popen(cmd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        self.base = f"http://127.0.0.1:{self.port}"
        self.ws = f"ws://127.0.0.1:{self.port}"
        deadline = time.monotonic() + 60
        while True:
            try:
                if httpx.get(f"{self.base}/health", timeout=1).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError("the server did not start")
            time.sleep(0.1)
        self.ps = psutil.Process(self.proc.pid)

    def rss_mb(self) -> float:
        return self.ps.memory_info().rss / 2**20

    def tracker(self) -> str:
        r = httpx.post(f"{self.base}/trackers", json={"n_nodes": N_NODES, "nodes": rope_nodes()}, timeout=30)
        r.raise_for_status()
        return r.json()["id"]

    def delete(self, tid: str) -> None:
        httpx.delete(f"{self.base}/trackers/{tid}", timeout=30)

    def stop(self) -> None:
        self.proc.send_signal(signal.SIGTERM)
        try:
            self.proc.wait(20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


async def _stream(url: str, payloads: list[bytes], count: int) -> tuple[np.ndarray, float, int, np.ndarray]:
    from websockets.asyncio.client import connect as aconnect

    rtt = np.empty(count)
    update = np.zeros(count)
    errors = 0
    async with aconnect(url, max_size=2**24, compression=None) as ws:
        for k in range(20):  # warm-up
            await ws.send(payloads[k % len(payloads)])
            await ws.recv()
        t_start = time.perf_counter()
        for k in range(count):
            t0 = time.perf_counter()
            await ws.send(payloads[k % len(payloads)])
            answer = await ws.recv()
            rtt[k] = time.perf_counter() - t0
            if '"error"' in answer[:12]:
                errors += 1
            else:
                update[k] = json.loads(answer)["timing"]["update_ms"] / 1e3
        wall = time.perf_counter() - t_start
    return rtt, wall, errors, update


def stream(
    server: Server, tid: str, payloads: list[bytes], count: int
) -> tuple[np.ndarray, float, int, np.ndarray]:
    """Send ``count`` frames one after another on one WebSocket (an asyncio client, so no thread
    hop on this side); round trips (s), wall time, errors, and the time the tracker itself took
    per frame (s, as the service reports it)."""
    return asyncio.run(_stream(f"{server.ws}/trackers/{tid}/stream", payloads, count))


def pct(rtt: np.ndarray) -> dict[str, float]:
    return {f"p{q}_ms": float(np.percentile(rtt, q) * 1e3) for q in (50, 90, 99)} | {
        "max_ms": float(rtt.max() * 1e3)
    }


def bench_stream(server: Server, payloads: list[bytes], count: int) -> dict:
    tid = server.tracker()
    rtt, wall, errors, update = stream(server, tid, payloads, count)
    server.delete(tid)
    return {
        "frames": count,
        "fps": count / wall,
        "errors": errors,
        **pct(rtt),
        "tracker_p50_ms": float(np.median(update) * 1e3),
        "overhead_p50_ms": float(np.median(rtt - update) * 1e3),
    }


def bench_parallel(server: Server, payloads: list[bytes], trackers: int, count: int) -> dict:
    ids = [server.tracker() for _ in range(trackers)]

    async def run_all() -> list[tuple[np.ndarray, float, int, np.ndarray]]:
        return await asyncio.gather(
            *(
                _stream(f"{server.ws}/trackers/{tid}/stream", payloads[k:] + payloads[:k], count)
                for k, tid in enumerate(ids)
            )
        )

    t0 = time.perf_counter()
    results = asyncio.run(run_all())
    wall = time.perf_counter() - t0
    for tid in ids:
        server.delete(tid)
    rtt = np.concatenate([r[0] for r in results])
    return {
        "trackers": trackers,
        "frames": trackers * count,
        "fps_total": trackers * count / wall,
        "fps_per_tracker": count / wall,
        "errors": sum(r[2] for r in results),
        **pct(rtt),
    }


def bench_json(server: Server, clouds: list[np.ndarray], count: int) -> dict:
    tid = server.tracker()
    bodies = [json.dumps({"points": c.tolist()}) for c in clouds]
    rtt = np.empty(count)
    with httpx.Client(base_url=server.base, timeout=30, headers={"content-type": "application/json"}) as c:
        for k in range(10):
            c.post(f"/trackers/{tid}/frames", content=bodies[k % len(bodies)])
        t_start = time.perf_counter()
        for k in range(count):
            t0 = time.perf_counter()
            r = c.post(f"/trackers/{tid}/frames", content=bodies[k % len(bodies)])
            rtt[k] = time.perf_counter() - t0
            r.raise_for_status()
        wall = time.perf_counter() - t_start
    server.delete(tid)
    return {"frames": count, "fps": count / wall, **pct(rtt)}


def bench_soak(server: Server, payloads: list[bytes], clouds: list[np.ndarray], minutes: float) -> dict:
    """Streams plus JSON frames plus tracker churn for ``minutes``; RSS sampled every few seconds."""
    stop = threading.Event()
    counts = {"frames": 0, "json": 0, "trackers": 0}
    lock = threading.Lock()

    def streamer(seed: int) -> None:
        while not stop.is_set():  # a new tracker and connection every 500 frames: churn
            tid = server.tracker()
            with connect(f"{server.ws}/trackers/{tid}/stream", max_size=2**24, compression=None) as ws:
                for k in range(500):
                    if stop.is_set():
                        break
                    ws.send(payloads[(k + seed) % len(payloads)])
                    ws.recv()
                    with lock:
                        counts["frames"] += 1
            server.delete(tid)
            with lock:
                counts["trackers"] += 1

    def poster() -> None:
        bodies = [json.dumps({"points": c.tolist()}) for c in clouds[:50]]
        tid = server.tracker()
        with httpx.Client(
            base_url=server.base, timeout=30, headers={"content-type": "application/json"}
        ) as c:
            k = 0
            while not stop.is_set():
                c.post(f"/trackers/{tid}/frames", content=bodies[k % len(bodies)]).raise_for_status()
                k += 1
                with lock:
                    counts["json"] += 1
                time.sleep(0.01)

    workers = [threading.Thread(target=streamer, args=(s,)) for s in (0, 7)] + [
        threading.Thread(target=poster)
    ]
    for w in workers:
        w.start()
    samples: list[tuple[float, float]] = []
    t0 = time.monotonic()
    duration = minutes * 60.0
    warmup = min(60.0, duration / 5)
    while (elapsed := time.monotonic() - t0) < duration:
        samples.append((elapsed, server.rss_mb()))
        time.sleep(min(5.0, max(0.5, duration / 100)))
    samples.append((time.monotonic() - t0, server.rss_mb()))
    stop.set()
    for w in workers:
        w.join(60)
    after_warmup = [m for t, m in samples if t >= warmup]
    base = after_warmup[0]
    end = float(np.median([m for _, m in samples[-3:]]))
    return {
        "minutes": minutes,
        "frames": counts["frames"],
        "json_frames": counts["json"],
        "trackers_created": counts["trackers"],
        "rss_start_mb": samples[0][1],
        "rss_after_warmup_mb": base,
        "rss_end_mb": end,
        "rss_peak_mb": max(m for _, m in samples),
        "growth_pct": 100.0 * (end - base) / base,
        "warmup_s": warmup,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=3000, help="frames on the single stream")
    parser.add_argument("--parallel-frames", type=int, default=300, help="frames per tracker, ten at once")
    parser.add_argument("--json-frames", type=int, default=500)
    parser.add_argument("--soak-minutes", type=float, default=1.0)
    parser.add_argument("--json", type=Path, help="write the figures here too")
    parser.add_argument(
        "--blas-threads", type=int, default=1, help="OPENBLAS_NUM_THREADS for the server (0: leave as is)"
    )
    args = parser.parse_args()

    clouds = frames(200)
    payloads = [c.astype("<f4").tobytes() for c in clouds]
    with tempfile.TemporaryDirectory(prefix="ropecpd-bench-") as tmp:
        server = Server(Path(tmp) / "recordings", args.blas_threads)
        try:
            blas = args.blas_threads or "default"
            print(
                f"server pid {server.proc.pid} on {server.base}; {os.cpu_count()} CPUs shared with the "
                f"client, load average {os.getloadavg()[0]:.1f} at start; server BLAS threads {blas}"
            )
            single = bench_stream(server, payloads, args.frames)
            print(
                f"WebSocket, 1 tracker ({N_NODES} nodes, {N_POINTS} points): {single['fps']:.0f} frames/s, "
                f"round trip p50 {single['p50_ms']:.2f} ms, p90 {single['p90_ms']:.2f} ms, "
                f"p99 {single['p99_ms']:.2f} ms, max {single['max_ms']:.1f} ms, errors {single['errors']}"
                f"   [target >= 200 frames/s, p99 <= 10 ms]"
            )
            print(
                f"  of which the tracker itself: p50 {single['tracker_p50_ms']:.2f} ms; service, transport "
                f"and client: p50 {single['overhead_p50_ms']:.2f} ms"
            )
            par = bench_parallel(server, payloads, 10, args.parallel_frames)
            print(
                f"WebSocket, 10 trackers at once: {par['fps_total']:.0f} frames/s in total "
                f"({par['fps_per_tracker']:.0f} per tracker), round trip p50 {par['p50_ms']:.2f} ms, "
                f"p99 {par['p99_ms']:.2f} ms, errors {par['errors']}"
            )
            js = bench_json(server, clouds, args.json_frames)
            print(
                f"JSON frames over HTTP: {js['fps']:.0f} frames/s, p50 {js['p50_ms']:.2f} ms, "
                f"p99 {js['p99_ms']:.2f} ms   [target >= 100 frames/s]"
            )
            soak = bench_soak(server, payloads, clouds, args.soak_minutes)
            print(
                f"soak {soak['minutes']:g} min ({soak['frames']} stream frames, {soak['json_frames']} JSON "
                f"frames, {soak['trackers_created']} trackers created and deleted): RSS "
                f"{soak['rss_start_mb']:.1f} MB at start, "
                f"{soak['rss_after_warmup_mb']:.1f} MB after {soak['warmup_s']:.0f} s warm-up, "
                f"{soak['rss_end_mb']:.1f} MB at the end (peak {soak['rss_peak_mb']:.1f}): "
                f"growth {soak['growth_pct']:+.2f} %   [target <= 5 %]"
            )
            ok = (
                single["fps"] >= 200
                and single["p99_ms"] <= 10
                and js["fps"] >= 100
                and soak["growth_pct"] <= 5
                and single["errors"] == par["errors"] == 0
            )
            print("all targets met" if ok else "SOME TARGETS MISSED")
            if args.json:
                args.json.write_text(
                    json.dumps({"stream": single, "parallel": par, "json": js, "soak": soak}, indent=2)
                )
        finally:
            server.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
