"""The live stream to Foxglove (``server.live``), read by a client written to Foxglove's WebSocket
protocol (``server.live_client``: subprotocol ``foxglove.sdk.v1``, payloads decoded with the
schemas the server advertised), and the layout shipped for it."""

from __future__ import annotations

import contextlib
import inspect
import json
import os
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import numpy as np
import psutil
import pytest
from netutil import free_port
from websockets.exceptions import InvalidStatus

from server import messages
from server.foxglove_layout import layout, pretty, scene_topics
from server.live import CONSOLE_TRACKER, HOST, LiveServer, LiveStream
from server.live_client import LiveClient
from server.recordings import RecordingReader
from server.session import (
    CAMERA_IMAGE,
    CELL_ARMS,
    CELL_TF,
    DECISION,
    GRASP,
    GRID,
    SessionRecorder,
    SessionStream,
    tracker_topic,
    waypoints_topic,
)
from server.topics import Mesh, Transform

ROOT = Path(__file__).resolve().parent.parent
EYE = np.eye(3).tolist()
FIT = {"sigma2": 1e-5, "explained": 0.9, "ok": True, "lost": False, "reason": ""}
TIMING = {"update_ms": 1.0, "total_ms": 1.2}


def rope(n: int = 50, bend: float = 0.0, shift: float = 0.0) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return np.stack([t, bend * np.sin(np.pi * t) + shift, np.full(n, 0.01)], axis=1)


def cloud(shift: float = 0.0, m: int = 400, seed: int = 0) -> np.ndarray:
    rng = np.random.default_rng(seed)
    u = rng.uniform(0.0, 1.0, m)
    return np.stack([u, np.full(m, shift), np.full(m, 0.01)], axis=1) + rng.normal(0.0, 0.002, (m, 3))


def step_body(name: str, state: np.ndarray) -> dict:
    return {
        "name": name,
        "state": state.tolist(),
        "waypoints": {
            "left": [
                {"position": [0.2, 0.0, 0.1], "rotation": EYE, "gripper": "open"},
                {"position": [0.2, 0.0, 0.02], "rotation": EYE, "gripper": "closed"},
            ],
            "right": [{"position": [0.8, 0.0, 0.1], "rotation": EYE}],
        },
    }


@contextlib.contextmanager
def serving(tmp_path: Path, *args: str, env: dict[str, str] | None = None) -> Iterator[tuple[str, int, str]]:
    """``ropecpd serve --foxglove PORT`` in a process of its own: (service URL, live port, pid)."""
    port, live = free_port(), free_port()
    environ = {k: v for k, v in os.environ.items() if k != "ROPECPD_TOKEN"} | (env or {})
    cmd = [sys.executable, "-m", "app.cli", "serve", "--port", str(port), "--foxglove", str(live)]
    cmd += ["--recordings", str(tmp_path / "recordings"), *args]
    proc = subprocess.Popen(cmd, env=environ, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, cwd=ROOT)
    base = f"http://127.0.0.1:{port}"
    headers = {"Authorization": f"Bearer {environ['ROPECPD_TOKEN']}"} if "ROPECPD_TOKEN" in environ else {}
    deadline = time.monotonic() + 60
    try:
        while True:
            try:
                if httpx.get(f"{base}/health", timeout=1, headers=headers).status_code == 200:
                    break
            except httpx.TransportError:
                pass
            if proc.poll() is not None or time.monotonic() > deadline:
                raise RuntimeError(f"the service did not start: {proc.stderr.read().decode()[-2000:]}")
            time.sleep(0.1)
        yield base, live, str(proc.pid)
    finally:
        proc.terminate()
        try:
            proc.wait(10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(10)


# --------------------------------------------------------------------------------------------
# A real client of the protocol


def test_serve_streams_clouds_ropes_and_decisions_that_a_protocol_client_decodes(tmp_path):
    with serving(tmp_path) as (base, live, _):
        http = httpx.Client(base_url=base, timeout=30)
        assert http.post("/tasks/t/steps", json=step_body("straight", rope())).status_code == 201
        assert http.post("/tasks/t/steps", json=step_body("bend", rope(bend=0.2))).status_code == 201
        tid = http.post("/trackers", json={"n_nodes": 50, "nodes": rope().tolist()}).json()["id"]
        sent = cloud(0.01, seed=1)
        first = http.post(f"/trackers/{tid}/frames", json={"points": sent.tolist()}).json()
        http.post("/tasks/t/plan", json={"state": first["nodes"]}).raise_for_status()

        with LiveClient(f"ws://127.0.0.1:{live}") as client:
            assert client.ws.subprotocol == "foxglove.sdk.v1"
            assert client.server_info["name"] == "RopeCPD"
            topics = [tracker_topic(tid, k) for k in ("cloud", "rope", "estimate")] + [DECISION]
            channels = client.wait_for(topics)  # advertised: they were logged before we came
            assert {t: (c.encoding, c.schema_name) for t, c in channels.items()} == {
                tracker_topic(tid, "cloud"): ("protobuf", "foxglove.PointCloud"),
                tracker_topic(tid, "rope"): ("protobuf", "foxglove.SceneUpdate"),
                tracker_topic(tid, "estimate"): ("json", "ropecpd.TrackerEstimate"),
                DECISION: ("json", "ropecpd.PlannerDecision"),
            }
            client.subscribe(channels.values())
            time.sleep(0.3)  # the subscription reaches the server
            sent = cloud(0.012, seed=2)
            second = http.post(f"/trackers/{tid}/frames", json={"points": sent.tolist()}).json()
            plan = http.post("/tasks/t/plan", json={"state": second["nodes"]}).json()

            got = client.decode(client.receive_topic(tracker_topic(tid, "cloud")))
            assert got.frame_id == "world" and got.point_stride == 12
            assert [f.name for f in got.fields] == ["x", "y", "z"]
            points = np.frombuffer(got.data, dtype="<f4").reshape(-1, 3)
            np.testing.assert_allclose(points, sent, atol=1e-6)  # float32 on the wire

            scene = client.decode(client.receive_topic(tracker_topic(tid, "rope")))
            line = scene.entities[0].lines[0]
            np.testing.assert_allclose([[p.x, p.y, p.z] for p in line.points], second["nodes"])

            estimate = client.decode(client.receive_topic(tracker_topic(tid, "estimate")))
            assert estimate["frame"] == second["frame"] == 1 and estimate["cloud_points"] == 400

            decision = client.decode(client.receive_topic(DECISION))  # validated by its JSON schema
            assert decision["step"] == plan["step"] == "straight"
            assert decision["similarities"] == pytest.approx(plan["similarities"])
            assert decision["needs_recovery"] is plan["needs_recovery"] is False


def test_the_older_subprotocol_and_none_are_refused():
    with LiveStream(0) as stream:
        for offered in ("foxglove.websocket.v1", None):
            with pytest.raises(InvalidStatus):
                LiveClient(stream.url, subprotocol=offered, timeout=5)
        with LiveClient(stream.url, timeout=5) as client:
            assert client.server_info["op"] == "serverInfo"


def test_live_and_recorded_carry_the_same_topics_schemas_encodings_and_bytes(tmp_path):
    """The same calls on a session recording and on the live stream, on the same clock, give the
    same channels and the same payloads, byte for byte."""
    mesh = Mesh("left/panda_link1", "left/panda_link1", rope(4), np.array([[0, 1, 2], [1, 2, 3]]))
    tf = [Transform("world", "left/panda_link0", np.eye(4)), Transform("world", "camera", np.eye(4))]
    decision = messages.DecisionRecord(
        task="t",
        step="a",
        kind="step",
        similarities={"a": 0.9, "b": 0.3},
        similarity=0.9,
        threshold=0.8,
        needs_recovery=False,
        time=1.0,
    )
    grasp = messages.GraspRecord(arm="left", waypoint=1, gripper="closed", grasped=True, time=2.0)

    def session(out: SessionStream) -> None:
        out.frame(CONSOLE_TRACKER, 0, cloud(), rope(), FIT, TIMING)
        out.decision(decision, {"left": (rope(3), np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)))}, [rope(5)])
        out.event(GRASP, grasp)
        out.cell(tf)
        out.arm_meshes([mesh])
        out.image(np.arange(4 * 6 * 3, dtype=np.uint8).reshape(4, 6, 3), "camera")

    def clock():  # the same times for both
        return iter(range(1_700_000_000_000_000_000, 1_800_000_000_000_000_000, 1_000_000)).__next__

    with SessionRecorder(tmp_path / "s.mcap", clock=clock()) as recorder:
        session(recorder)
    reader = RecordingReader(tmp_path / "s.mcap", strict=True)
    recorded = {m.topic: (m.schema_name, m.message_encoding, m.data) for m in reader.messages()}
    recorded_schemas = {
        ch.topic: (reader.schemas[ch.schema_id].encoding, reader.schemas[ch.schema_id].data)
        for ch in reader.channels.values()
    }

    with LiveStream(0) as stream, LiveClient(stream.url) as client:
        session(stream)  # makes and advertises every channel
        channels = client.wait_for(recorded)
        client.subscribe(channels.values())
        time.sleep(0.3)  # the subscriptions reach the server
        stream.server.clock = clock()
        session(stream)
        live = {}
        while len(live) < len(recorded):
            m = client.receive()
            live[m.channel.topic] = (m.channel.schema_name, m.channel.encoding, m.data)
        live_schemas = {t: (c.schema_encoding, c.schema_bytes()) for t, c in channels.items()}

    assert set(recorded) == {tracker_topic(CONSOLE_TRACKER, k) for k in ("cloud", "rope", "estimate")} | {
        DECISION,
        waypoints_topic("left"),
        GRID,
        GRASP,
        CELL_TF,
        CELL_ARMS,
        CAMERA_IMAGE,
    }
    assert live == recorded  # topics, schema names, encodings and every payload's bytes
    assert live_schemas == recorded_schemas  # and the schemas themselves


# --------------------------------------------------------------------------------------------
# Loopback only


def _listening(pid: str, port: int) -> set[str]:
    """The addresses process ``pid`` listens on at ``port``."""
    proc = psutil.Process(int(pid))
    return {
        c.laddr.ip for c in proc.net_connections(kind="inet") if c.status == "LISTEN" and c.laddr.port == port
    }


def _outside_address() -> str | None:
    """An address of this machine that is not loopback (None when it has none)."""
    for addrs in psutil.net_if_addrs().values():
        for a in addrs:
            if a.family == socket.AF_INET and not a.address.startswith("127."):
                return a.address
    return None


def test_no_option_binds_the_live_server_beyond_loopback(tmp_path):
    # nothing to set: neither the stream nor its server takes an address
    for cls in (LiveServer, LiveStream):
        assert not {"host", "address", "bind", "interface"} & set(inspect.signature(cls).parameters)
    assert HOST == "127.0.0.1"
    from app.cli import build_parser

    for command in ("serve", "console"):
        sub = build_parser()._subparsers._group_actions[0].choices[command]  # type: ignore[union-attr]
        live_options = {o for a in sub._actions for o in a.option_strings if "foxglove" in o}
        assert live_options <= {"--foxglove", "--foxglove-frame", "--foxglove-clock"}, live_options

    # the service on every interface, with its token: the live server stays on 127.0.0.1
    with serving(tmp_path, "--host", "0.0.0.0", env={"ROPECPD_TOKEN": "s3cret"}) as (_, live, pid):
        assert _listening(pid, live) == {"127.0.0.1"}
        outside = _outside_address()
        if outside is not None:
            with pytest.raises(OSError), socket.create_connection((outside, live), timeout=2):
                pass
        with LiveClient(f"ws://127.0.0.1:{live}", timeout=5) as client:
            assert client.server_info["op"] == "serverInfo"


# --------------------------------------------------------------------------------------------
# A client that stops reading


def test_a_client_that_stops_reading_neither_stalls_the_stream_nor_grows_its_memory_without_bound():
    big = cloud(m=5000)
    nodes = rope()
    image = np.zeros((255, 340, 3), np.uint8)
    with LiveStream(0) as stream:
        stream.frame(CONSOLE_TRACKER, 0, big, nodes, FIT, TIMING)
        stream.image(image, "camera")
        stalled = LiveClient(stream.url)
        stalled.wait_for([tracker_topic(CONSOLE_TRACKER, "cloud"), CAMERA_IMAGE])
        stalled.subscribe_all()
        time.sleep(0.3)  # subscribed; from now on it reads nothing
        rss0 = psutil.Process().memory_info().rss
        slowest = 0.0
        t_end = time.monotonic() + 8.0
        frames = 0
        while time.monotonic() < t_end:
            t0 = time.perf_counter()
            stream.frame(CONSOLE_TRACKER, frames, big, nodes, FIT, TIMING)
            stream.image(image, "camera")
            slowest = max(slowest, time.perf_counter() - t0)
            frames += 1
        grown = (psutil.Process().memory_info().rss - rss0) / 1e6
        stalled.ws.close_socket()
    # about 90 MB (cloud 80 kB + image 260 kB a frame, >= 250 frames) went to a client that read none
    assert frames * 0.34 > 80
    assert grown < 50, f"{grown:.0f} MB"
    assert slowest < 1.0, f"a frame took {slowest * 1e3:.0f} ms to log"  # never waits for the client


# --------------------------------------------------------------------------------------------
# The layout


def test_the_shipped_layout_is_the_one_foxglove_layouts_builds():
    shipped = (ROOT / "docs" / "foxglove-layout.json").read_text()
    assert shipped == pretty(layout()), (
        "regenerate: python -m server.foxglove_layout > docs/foxglove-layout.json"
    )


def test_the_layout_shows_topics_the_stream_writes():
    data = json.loads(pretty(layout()))
    panels = {}

    def walk(node: dict) -> None:
        if node.get("type") == "panel":
            panels[node["panelType"]] = node["config"]
        for item in node.get("items", []):
            walk(item["content"])

    walk(data["content"])
    assert set(panels) == {"ThreeDee", "Image", "Plot", "RawMessages"}
    scene = set(panels["ThreeDee"]["topics"])
    expected = {
        tracker_topic(CONSOLE_TRACKER, "cloud"),
        tracker_topic(CONSOLE_TRACKER, "rope"),
        CELL_ARMS,
        GRID,
    }
    assert scene == expected | {waypoints_topic("left"), waypoints_topic("right")} == set(scene_topics())
    assert panels["ThreeDee"]["followTf"] == panels["ThreeDee"]["fixedFrame"] == "world"
    assert panels["Image"]["imageMode"]["imageTopic"] == CAMERA_IMAGE
    assert [p["value"] for p in panels["Plot"]["paths"]] == [
        f"{DECISION}.similarity",
        f"{DECISION}.threshold",
    ]
    assert panels["RawMessages"]["topicPath"] == DECISION
    fields = messages.DecisionRecord.model_fields
    assert {"similarity", "threshold"} <= set(fields)  # what the plot reads is in the decision
    other = json.loads(pretty(layout(frame="base_link", tracker="abc")))
    assert "/trackers/abc/cloud" in json.dumps(other) and '"followTf": "base_link"' in json.dumps(other)


# --------------------------------------------------------------------------------------------
# The arms


def test_the_streamed_link_frames_put_the_tool_where_the_simulator_has_it():
    from app.sim.cell import SimCell
    from app.urdf import configuration, link_frames, panda_model

    model = panda_model()
    with SimCell(seed=1) as cell:
        cell.teleport("left", [0.3, -0.4, 0.2, -2.0, 0.1, 1.8, 0.5])
        cell.teleport("right", [-0.2, 0.3, -0.1, -1.6, 0.0, 2.0, -0.4])
        for arm in ("left", "right"):
            base = cell.kinematics(arm).base
            q = configuration(cell.joints(arm))
            tool = link_frames(model, q, base)["panda_grasptarget"]
            pose = cell.pose(arm)
            np.testing.assert_allclose(tool[:3, 3], pose.position, atol=1e-7)
            np.testing.assert_allclose(tool[:3, :3], pose.rotation, atol=1e-7)
            tfs = model.transforms(q, base, world="world", prefix=arm)
            assert tfs[0].parent == "world" and tfs[0].child == f"{arm}/panda_link0"
            assert {t.child for t in tfs} == {f"{arm}/{link}" for link in model.links}
            meshes = model.link_meshes(prefix=arm)
            assert {m.frame for m in meshes} <= {t.child for t in tfs}  # every mesh hangs on a streamed frame
            assert sum(len(m.faces) for m in meshes) == sum(len(m.faces) for m in model.meshes)


def test_quaternions_agree_with_scipy_on_every_rotation():
    from scipy.spatial.transform import Rotation

    from server.topics import quaternions

    rs = [Rotation.random(500, random_state=0), Rotation.from_rotvec(np.eye(3) * np.pi)]
    rs.append(Rotation.from_rotvec(np.random.default_rng(1).normal(size=(30, 3)) * 0.3))
    for r in rs:
        ref = r.as_quat()
        ref *= np.where(ref[:, 3:] < 0, -1.0, 1.0)
        got = quaternions(r.as_matrix())
        assert np.all(got[:, 3] >= 0)
        np.testing.assert_allclose(np.abs(got @ ref.T).diagonal(), 1.0, atol=1e-12)  # the same rotation


def test_a_cell_stream_records_the_arms_meshes_once_the_frames_of_arms_that_moved_and_every_image(tmp_path):
    from app.cell import ARMS
    from app.sim.cell import SimCell
    from app.station import Station
    from app.stream import CellStream, image_step
    from server.recordings import Decoder

    with SimCell(seed=2) as cell:
        station = Station(cell)
        with SessionRecorder(tmp_path / "s.mcap") as recorder:
            stream = CellStream(recorder, cell)
            for k in range(3):
                if k == 1:  # only the left arm moves, once
                    cell.teleport("left", [0.3, -0.4, 0.2, -2.0, 0.1, 1.8, 0.5])
                obs = station.observe()
                stream.frame(obs, {arm: cell.joints(arm) for arm in ARMS}, cell.last_image())
        h, w = cell.config.camera.height, cell.config.camera.width
    reader = RecordingReader(tmp_path / "s.mcap", strict=True)
    decode = Decoder(reader)
    got: dict[str, list] = {}
    for m in reader.messages():
        got.setdefault(m.topic, []).append(decode(m))
    assert {len(v) for k, v in got.items() if k not in (CELL_ARMS, CELL_TF)} == {3} and len(
        got[CELL_ARMS]
    ) == 1
    assert len(got[CELL_TF]) == 2  # all frames, then the left arm's when it moved, then none
    assert {t.child_frame_id.split("/")[0] for t in got[CELL_TF][1].transforms} == {"left"}
    frames = {t.child_frame_id: t.parent_frame_id for t in got[CELL_TF][0].transforms}
    assert frames["left/panda_link0"] == frames["right/panda_link0"] == frames["camera"] == "world"
    assert frames["left/panda_hand"] == "left/panda_link8"
    meshes = got[CELL_ARMS][0].entities
    assert {e.frame_id for e in meshes} <= set(frames) and all(e.frame_locked for e in meshes)
    assert all(e.models[0].media_type == "model/stl" and len(e.models[0].data) > 84 for e in meshes)
    image = got[CAMERA_IMAGE][0]
    k = image_step(w)
    assert (image.height, image.width, image.encoding) == (-(-h // k), -(-w // k), "rgb8")
    assert len(image.data) == image.height * image.step and image.frame_id == "camera"


def test_each_new_viewer_of_the_arms_gets_their_meshes():
    from app.cell import ARMS
    from app.sim.cell import SimCell
    from app.station import Station
    from app.stream import CellStream

    with SimCell(seed=2) as cell, LiveStream(0) as live:
        station = Station(cell)
        stream = CellStream(live, cell)
        obs = station.observe()
        joints = {arm: cell.joints(arm) for arm in ARMS}
        stream.frame(obs, joints)  # advertises the topics
        for _ in range(2):  # one viewer, then another
            with LiveClient(live.url) as viewer:
                viewer.subscribe(viewer.wait_for([CELL_ARMS]).values())
                time.sleep(0.3)
                stream.frame(obs, joints)
                scene = viewer.decode(viewer.receive_topic(CELL_ARMS))
                assert len(scene.entities) == sum(len(stream.model.link_meshes(prefix=a)) for a in ARMS)


def test_the_console_streams_its_cell_on_loopback_only_even_when_it_serves_every_interface(
    tmp_path, monkeypatch
):
    from app.console import Console

    monkeypatch.setenv("ROPECPD_TOKEN", "s3cret")
    live = free_port()
    console = Console.start(
        host="0.0.0.0",
        port=free_port(),
        service_port=free_port(),
        recordings=tmp_path,
        foxglove=live,
        foxglove_frame="base",  # the user's own world frame
        foxglove_clock="cell",  # stamped with the simulated time
    )
    try:
        assert console.foxglove_url == f"ws://127.0.0.1:{live}"
        assert _listening(str(os.getpid()), live) == {"127.0.0.1"}
        topics = [tracker_topic(CONSOLE_TRACKER, k) for k in ("cloud", "rope", "estimate")]
        topics += [CELL_TF, CELL_ARMS, CAMERA_IMAGE]
        # a viewer that connects while the console is still creating its channels can be told of
        # one the SDK's server does not know yet ("subscribe to unknown channel", seen once in
        # CI): the viewer here joins a console already streaming everything, as an operator's does
        with LiveClient(console.foxglove_url) as first:
            first.wait_for(topics, timeout=30)
        with LiveClient(console.foxglove_url) as viewer:
            viewer.subscribe(viewer.wait_for(topics, timeout=30).values())
            got = {}
            deadline = time.monotonic() + 30
            stamps = []
            while len(got) < len(topics) and time.monotonic() < deadline:
                m = viewer.receive(30)
                got.setdefault(m.channel.topic, viewer.decode(m))
                stamps.append((m.log_time, console.station.cell.time))
        assert set(got) == set(topics)
        # the cell's clock, not the wall's (stamps are whole nanoseconds: rounded up by up to 1 ns)
        assert all(-1e-9 <= cell_t - t / 1e9 < 5.0 for t, cell_t in stamps), stamps
        parents = {t.child_frame_id: t.parent_frame_id for t in got[CELL_TF].transforms}
        frames = set(parents)
        assert {"left/panda_hand", "right/panda_hand", "camera"} <= frames
        assert parents["left/panda_link0"] == parents["camera"] == "base"
        assert got[tracker_topic(CONSOLE_TRACKER, "cloud")].frame_id == "base"
        assert {e.frame_id for e in got[CELL_ARMS].entities} <= frames
        image = got[CAMERA_IMAGE]
        assert (
            image.encoding == "rgb8" and image.width <= 340 and len(image.data) == image.height * image.step
        )
        assert len(got[tracker_topic(CONSOLE_TRACKER, "estimate")]["nodes"]) == 50
    finally:
        console.close()
