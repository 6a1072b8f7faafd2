"""The tracker WebSocket stream against a real uvicorn on 127.0.0.1."""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager

import httpx
import numpy as np
import pytest
import uvicorn
from netutil import free_port
from websockets.exceptions import ConnectionClosed, InvalidStatus
from websockets.sync.client import connect

from server.app import create_app
from server.settings import Settings


def rope(n: int = 50, shift: float = 0.0) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return np.stack([t, np.full(n, shift), np.full(n, 0.01)], axis=1)


def cloud(shift: float = 0.0, m: int = 400, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.0, 1.0, m)
    return np.stack([u, np.full(m, shift), np.full(m, 0.01)], axis=1) + rng.normal(0.0, 0.002, (m, 3))


@contextmanager
def serving(tmp_path, **settings) -> Iterator[str]:
    port = free_port()
    app = create_app(Settings(recordings_dir=tmp_path / "recordings", port=port, **settings))
    server = uvicorn.Server(
        uvicorn.Config(app, host="127.0.0.1", port=port, log_level="warning", ws="websockets-sansio")
    )
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.02)
    try:
        yield f"127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(10)


def new_tracker(address: str, headers: dict | None = None) -> str:
    r = httpx.post(
        f"http://{address}/trackers", json={"n_nodes": 50, "nodes": rope().tolist()}, headers=headers
    )
    assert r.status_code == 201, r.text
    return r.json()["id"]


def test_a_stream_of_binary_and_json_frames_is_answered_frame_by_frame(tmp_path):
    with serving(tmp_path) as address:
        tid = new_tracker(address)
        with connect(f"ws://{address}/trackers/{tid}/stream") as ws:
            frames = []
            for i in range(30):
                shift = 0.002 * i
                if i % 3 == 0:
                    ws.send(json.dumps({"points": cloud(shift, seed=i).tolist()}))
                else:
                    ws.send(cloud(shift, seed=i).astype("<f4").tobytes())
                frames.append(json.loads(ws.recv(timeout=10)))
        assert [f["frame"] for f in frames] == list(range(30))
        last = np.asarray(frames[-1]["nodes"])
        assert last.shape == (50, 3)
        assert abs(last[:, 1].mean() - 0.058) < 0.01  # followed the rope across the frames
        assert all(f["fit"]["ok"] for f in frames[1:])
        status = httpx.get(f"http://{address}/trackers/{tid}").json()
        assert status["frames"] == 30


def test_bad_frames_on_a_stream_are_answered_with_errors_and_the_stream_goes_on(tmp_path):
    with serving(tmp_path, max_points=1000) as address:
        tid = new_tracker(address)
        with connect(f"ws://{address}/trackers/{tid}/stream") as ws:
            bad = [
                b"\x00" * 7,
                np.full((4, 3), np.nan, "<f4").tobytes(),
                np.zeros((1001, 3), "<f4").tobytes(),
                "not json",
                json.dumps({"cloud": []}),
                json.dumps({"points": [[1, 2]]}),
                json.dumps({"points": "abc"}),
            ]
            words = ["12 bytes", "NaN", "limit of 1000", "JSON", "'points'", "shape", "points"]
            for message, word in zip(bad, words, strict=True):
                ws.send(message)
                answer = json.loads(ws.recv(timeout=10))
                assert answer["frame"] is None and word in answer["error"], (word, answer)
            ws.send(cloud().astype("<f4").tobytes())
            answer = json.loads(ws.recv(timeout=10))
            assert answer["frame"] == 0 and len(answer["nodes"]) == 50


def test_streams_of_two_trackers_run_side_by_side(tmp_path):
    with serving(tmp_path) as address:
        ids = [new_tracker(address), new_tracker(address)]
        results: dict[str, list] = {}

        def run(tid: str, shift: float) -> None:
            with connect(f"ws://{address}/trackers/{tid}/stream") as ws:
                out = []
                for i in range(20):
                    ws.send(cloud(shift * (i + 1) / 20, seed=i).astype("<f4").tobytes())
                    out.append(json.loads(ws.recv(timeout=10)))
                results[tid] = out

        threads = [
            threading.Thread(target=run, args=(tid, s)) for tid, s in zip(ids, (0.03, -0.03), strict=True)
        ]
        for t in threads:
            t.start()
        for t in threads:
            t.join(60)
        ys = [np.asarray(results[tid][-1]["nodes"])[:, 1].mean() for tid in ids]
        assert ys[0] > 0.02 and ys[1] < -0.02  # each tracker followed its own rope
        assert [f["frame"] for f in results[ids[0]]] == list(range(20))


def test_a_stream_to_an_unknown_tracker_is_closed_with_4404(tmp_path):
    with serving(tmp_path) as address:
        with connect(f"ws://{address}/trackers/nope/stream") as ws:
            with pytest.raises(ConnectionClosed) as info:
                ws.recv(timeout=10)
        assert info.value.rcvd.code == 4404
        assert "no tracker" in info.value.rcvd.reason


def test_with_a_token_the_stream_needs_it(tmp_path):
    # bound to loopback here, but a token, once set, is checked everywhere
    with serving(tmp_path, token="s3cret") as address:
        headers = {"Authorization": "Bearer s3cret"}
        assert httpx.get(f"http://{address}/health").status_code == 401
        tid = new_tracker(address, headers)
        for url, extra in (
            (f"ws://{address}/trackers/{tid}/stream", None),
            (f"ws://{address}/trackers/{tid}/stream?token=wrong", None),
            (f"ws://{address}/trackers/{tid}/stream", {"Authorization": "Bearer wrong"}),
        ):
            with pytest.raises(InvalidStatus) as info:
                with connect(url, additional_headers=extra):
                    pass
            assert info.value.response.status_code == 403
        for url, extra in (
            (f"ws://{address}/trackers/{tid}/stream?token=s3cret", None),
            (f"ws://{address}/trackers/{tid}/stream", headers),
        ):
            with connect(url, additional_headers=extra) as ws:
                ws.send(cloud().astype("<f4").tobytes())
                assert json.loads(ws.recv(timeout=10))["tracker"] == tid
