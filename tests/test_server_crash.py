"""Crash safety with a real process: ``ropecpd serve`` killed with SIGKILL mid-recording.

Nothing acknowledged before the kill is lost: every taught step answered 201 is in the library
file, which loads; every frame a session reported as saved reads back from the partial session
file, whole and equal to what the service answered; a new service starts on the same folder.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import httpx
import numpy as np
from netutil import free_port

from server.library import read_task
from server.session import read_session

EYE = np.eye(3).tolist()


def rope(n: int = 50, bend: float = 0.0) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return np.stack([t, bend * np.sin(np.pi * t), np.full(n, 0.01)], axis=1)


def cloud(shift: float, seed: int, m: int = 400) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.0, 1.0, m)
    return np.stack([u, np.full(m, shift), np.full(m, 0.01)], axis=1) + rng.normal(0.0, 0.002, (m, 3))


def start_server(recordings: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {k: v for k, v in os.environ.items() if k != "ROPECPD_TOKEN"}
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--recordings", str(recordings)],
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
    )
    base = f"http://127.0.0.1:{port}"
    deadline = time.monotonic() + 60
    while True:
        try:
            if httpx.get(f"{base}/health", timeout=1).status_code == 200:
                return proc, base
        except httpx.TransportError:
            pass
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()
            raise RuntimeError(f"server did not start: {proc.stderr.read().decode()[-2000:]}")
        time.sleep(0.1)


def step(name: str, bend: float) -> dict:
    return {
        "name": name,
        "state": rope(bend=bend).tolist(),
        "waypoints": {
            "left": [{"position": [0.2, 0.0, 0.1], "rotation": EYE, "gripper": "closed"}],
            "right": [],
        },
    }


def test_sigkill_mid_recording_loses_nothing_saved_before(tmp_path):
    recordings = tmp_path / "recordings"
    proc, base = start_server(recordings)
    taught: list[str] = []
    answers: dict[int, list] = {}
    stop = threading.Event()
    try:
        client = httpx.Client(base_url=base, timeout=30)
        assert client.post("/tasks/knot/steps", json=step("s0", 0.0)).status_code == 201
        taught.append("s0")
        sid = client.post("/sessions", json={"name": "run"}).json()["id"]
        tid = client.post("/trackers", json={"n_nodes": 50, "nodes": rope().tolist(), "session": sid}).json()[
            "id"
        ]
        for i in range(40):
            r = client.post(
                f"/trackers/{tid}/frames/raw", content=cloud(0.001 * i, i).astype("<f4").tobytes()
            )
            answers[r.json()["frame"]] = r.json()["nodes"]
        saved = client.post(f"/sessions/{sid}/flush").json()["saved_frames"]
        assert saved == 40

        def keep_teaching() -> None:  # library writes racing the kill
            c = httpx.Client(base_url=base, timeout=30)
            k = 1
            while not stop.is_set():
                try:
                    r = c.post("/tasks/knot/steps", json=step(f"s{k}", 0.01 * k))
                except httpx.TransportError:
                    return
                if r.status_code == 201:
                    taught.append(f"s{k}")
                k += 1

        def keep_streaming() -> None:  # frames racing the kill
            c = httpx.Client(base_url=base, timeout=30)
            i = 40
            while not stop.is_set():
                try:
                    r = c.post(
                        f"/trackers/{tid}/frames/raw", content=cloud(0.001 * i, i).astype("<f4").tobytes()
                    )
                except httpx.TransportError:
                    return
                answers[r.json()["frame"]] = r.json()["nodes"]
                i += 1

        workers = [threading.Thread(target=keep_teaching), threading.Thread(target=keep_streaming)]
        for w in workers:
            w.start()
        deadline = time.monotonic() + 30
        while (len(taught) < 5 or len(answers) < 80) and time.monotonic() < deadline:
            time.sleep(0.05)
        status = client.get(f"/sessions/{sid}").json()
        saved = status["saved_frames"]
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
        stop.set()
        for w in workers:
            w.join(30)
    finally:
        stop.set()
        if proc.poll() is None:
            proc.kill()
            proc.wait(10)
    assert proc.returncode == -signal.SIGKILL

    # the library file is whole and holds every acknowledged step
    task = read_task(recordings / "knot.mcap", recordings / "knot.mcap")
    names = [s.name for s in task.steps]
    assert len(taught) >= 5
    assert set(taught) <= set(names), (taught, names)

    # the partial session reads back to its last chunk: every saved frame, whole, as answered
    log = read_session(recordings / "sessions" / "run.mcap")
    assert log.truncated and log.stop_reason
    frames = [f.frame for f in log.frames]
    assert frames == list(range(len(frames)))
    assert len(frames) >= saved >= 40
    for f in log.frames:
        assert f.nodes.shape == (50, 3)
        np.testing.assert_allclose(f.nodes, answers[f.frame])

    # a new service starts on the same folder with the library and replays the partial session
    proc, base = start_server(recordings)
    try:
        client = httpx.Client(base_url=base, timeout=30)
        task = client.get("/tasks/knot").json()
        assert set(taught) <= {s["name"] for s in task["steps"]}
        replay = client.get("/recordings/sessions/run.mcap/replay").json()
        assert replay["truncated"] is True and replay["total_frames"] == len(frames)
        assert client.get("/health").json()["library_errors"] == []
    finally:
        proc.send_signal(signal.SIGTERM)
        proc.wait(20)
