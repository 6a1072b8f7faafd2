"""MCAP recordings: written with foxglove-sdk, read back, validated, cut off by crashes."""

from __future__ import annotations

import json
import struct
import zlib

import numpy as np
import pytest
import zstandard
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from server.recordings import (
    BadRecording,
    Decoder,
    McapFile,
    RecordingReader,
    cloud_points,
    inspect_recording,
    scene_lines,
    write_atomic,
)
from server.session import SessionRecorder, read_session

T0 = 1_700_000_000_000_000_000


def rope(n: int = 50, bend: float = 0.0) -> np.ndarray:
    t = np.linspace(0.0, 1.0, n)
    return np.stack([t, bend * np.sin(np.pi * t), np.full(n, 0.01)], axis=1)


def write_sample(path, frames: int = 20, chunk_size: int = 4096) -> None:
    with McapFile(path, chunk_size=chunk_size) as f:
        for i in range(frames):
            t = T0 + i * 33_000_000
            f.cloud("/cloud", rope(400) + 0.001 * i, t)
            f.rope("/rope", rope(50) + 0.001 * i, t)
            f.poses("/left", rope(3), np.tile([0.0, 0.0, 0.0, 1.0], (3, 1)), t)
            f.json("/note", "ropecpd.Note", {"type": "object"}, {"i": i}, t)


def test_files_use_foxglove_schemas_and_read_back_with_the_standard_readers(tmp_path):
    path = tmp_path / "a.mcap"
    write_sample(path, frames=5)
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        schemas = {ch.topic: summary.schemas[ch.schema_id].name for ch in summary.channels.values()}
        assert schemas == {
            "/cloud": "foxglove.PointCloud",
            "/rope": "foxglove.SceneUpdate",
            "/left": "foxglove.PosesInFrame",
            "/note": "ropecpd.Note",
        }
        decoded = [m for _, _, _, m in reader.iter_decoded_messages(topics=["/rope"])]
    assert len(decoded) == 5
    line = decoded[2].entities[0].lines[0]
    assert len(line.points) == 50
    assert line.points[10].x == pytest.approx(rope()[10, 0] + 0.002)


def test_clouds_and_ropes_round_trip_through_our_reader(tmp_path):
    path = tmp_path / "a.mcap"
    write_sample(path, frames=3)
    reader = RecordingReader(path)
    decode = Decoder(reader)
    clouds, ropes = [], []
    for msg in reader.messages():
        if msg.topic == "/cloud":
            clouds.append(cloud_points(msg, decode(msg)))
        elif msg.topic == "/rope":
            ropes.append(scene_lines(decode(msg))[0])
    assert reader.complete and not reader.truncated
    assert len(clouds) == 3 and clouds[1].shape == (400, 3)
    np.testing.assert_allclose(clouds[1], rope(400) + 0.001, atol=1e-6)  # float32 on disk
    np.testing.assert_allclose(ropes[2], rope(50) + 0.002)


def test_two_files_written_at_once_keep_their_channels_apart(tmp_path):
    a, b = McapFile(tmp_path / "a.mcap"), McapFile(tmp_path / "b.mcap")
    a.rope("/only_a", rope(), T0)
    b.cloud("/only_b", rope(10), T0)
    a.close()
    b.close()
    topics_a = {m.topic for m in RecordingReader(tmp_path / "a.mcap").messages()}
    topics_b = {m.topic for m in RecordingReader(tmp_path / "b.mcap").messages()}
    assert topics_a == {"/only_a"} and topics_b == {"/only_b"}


def test_a_file_cut_anywhere_reads_back_to_its_last_complete_chunk(tmp_path):
    path = tmp_path / "a.mcap"
    write_sample(path, frames=40, chunk_size=4096)
    data = path.read_bytes()
    full = [m.data for m in RecordingReader(data).messages()]
    assert len(full) == 160
    previous = 0
    for cut in range(0, len(data), max(1, len(data) // 37)):
        reader = RecordingReader(data[:cut])
        got = [m.data for m in reader.messages()]
        assert got == full[: len(got)]  # a prefix, every message whole
        assert len(got) >= previous  # more bytes never read back fewer messages
        previous = len(got)
        assert reader.truncated and reader.stop_reason
    assert previous > 100  # most chunks came back


def test_strict_validation_refuses_broken_files_with_a_reason(tmp_path):
    path = tmp_path / "a.mcap"
    write_sample(path, frames=10)
    data = path.read_bytes()
    info = inspect_recording(data)
    assert info.messages == 40 and {c.topic for c in info.channels} == {"/cloud", "/rope", "/left", "/note"}

    with pytest.raises(BadRecording, match="not an MCAP file"):
        inspect_recording(b"GIF89a" + bytes(100))
    with pytest.raises(BadRecording, match="cut off"):
        inspect_recording(data[: len(data) // 2])
    flipped = bytearray(data)
    flipped[len(data) // 3] ^= 0xFF
    with pytest.raises(BadRecording):
        inspect_recording(bytes(flipped))


def _record(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _s(text: str) -> bytes:
    raw = text.encode()
    return struct.pack("<I", len(raw)) + raw


def _header() -> bytes:
    return b"\x89MCAP0\r\n" + _record(0x01, _s("") + _s("hand-made"))


def test_a_decompression_bomb_is_refused_before_it_inflates():
    payload = bytes(64 * 1024 * 1024)  # 64 MB of zeros: a few kB compressed
    compressed = zstandard.ZstdCompressor().compress(payload)
    chunk = (
        struct.pack("<QQQI", 0, 0, len(payload), zlib.crc32(payload))
        + _s("zstd")
        + struct.pack("<Q", len(compressed))
        + compressed
    )
    data = _header() + _record(0x06, chunk)
    from server.recordings import Limits

    with pytest.raises(BadRecording, match="uncompressed bytes, above the limit"):
        inspect_recording(data, limits=Limits(max_chunk_bytes=1 << 20))


def test_a_chunk_that_lies_about_its_size_is_refused():
    inner = b"x" * 1000
    compressed = zstandard.ZstdCompressor().compress(inner)
    chunk = struct.pack("<QQQI", 0, 0, 10, 0) + _s("zstd") + struct.pack("<Q", len(compressed)) + compressed
    with pytest.raises(BadRecording, match="chunk"):
        inspect_recording(_header() + _record(0x06, chunk))


def test_a_message_on_an_undeclared_channel_is_refused():
    message = struct.pack("<HIQQ", 7, 0, 1, 1) + b"hello"
    with pytest.raises(BadRecording, match="unknown channel 7"):
        inspect_recording(_header() + _record(0x05, message))


def test_a_record_claiming_gigabytes_is_refused_without_reading_them():
    data = _header() + struct.pack("<BQ", 0x05, 1 << 40) + b"tiny"
    with pytest.raises(BadRecording):
        inspect_recording(data)


def test_a_message_that_does_not_decode_is_refused(tmp_path):
    from foxglove import Channel, Schema

    with McapFile(tmp_path / "b.mcap") as f:
        ch = Channel(
            "/note",
            schema=Schema(name="ropecpd.Note", encoding="jsonschema", data=b"{}"),
            message_encoding="json",
            context=f.context,
        )
        ch.log(b"{not json", log_time=T0)
    with pytest.raises(BadRecording, match="does not decode"):
        inspect_recording((tmp_path / "b.mcap").read_bytes())


def test_write_atomic_keeps_the_old_file_when_writing_fails(tmp_path):
    path = tmp_path / "task.mcap"
    write_atomic(path, lambda f: f.rope("/rope", rope(), T0))
    before = path.read_bytes()

    def broken(f: McapFile) -> None:
        f.rope("/rope", rope(bend=0.2), T0)
        raise RuntimeError("disk on fire")

    with pytest.raises(RuntimeError):
        write_atomic(path, broken)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["task.mcap"]  # no temporary left behind


def test_a_session_reads_back_frames_and_events_in_order(tmp_path):
    from server import messages

    rec = SessionRecorder(tmp_path / "s.mcap")
    for i in range(5):
        fit = {"sigma2": 1e-5, "explained": 0.9, "ok": True, "lost": False, "reason": ""}
        rec.frame("t1", i, rope(400), rope() + i * 0.01, fit, {"update_ms": 1.0, "total_ms": 1.2})
    rec.event(
        "/events/grasp",
        messages.GraspRecord(arm="left", waypoint=2, gripper="closed", grasped=True, time=1.0),
    )
    rec.close()
    log = read_session(tmp_path / "s.mcap", clouds=True)
    assert not log.truncated
    assert [f.frame for f in log.frames] == [0, 1, 2, 3, 4]
    np.testing.assert_allclose(log.frames[3].nodes, rope() + 0.03)
    assert log.frames[3].cloud.shape == (400, 3)
    assert [e.kind for e in log.events] == ["GraspEvent"]
    assert log.events[0].data["arm"] == "left"
    assert json.loads(json.dumps(log.events[0].data)) == log.events[0].data


def test_a_recorded_session_replays_through_a_fresh_tracker(tmp_path):
    import ropecpd
    from server.session import replay_tracking
    from server.trackers import fit_of

    rng = np.random.default_rng(0)
    tracker = ropecpd.Tracker(n_nodes=50)
    tracker.reset(rope())
    rec = SessionRecorder(tmp_path / "s.mcap")
    recorded = []
    for i in range(8):
        u = rng.uniform(0.0, 1.0, 400)
        cloud = np.stack([u, np.full(400, 0.004 * i), np.full(400, 0.01)], 1) + rng.normal(0, 0.002, (400, 3))
        nodes = tracker.update(cloud)
        recorded.append(nodes)
        rec.frame("t1", i, cloud, nodes, fit_of(tracker.quality), {"update_ms": 1.0, "total_ms": 1.0})
    rec.close()
    replayed = list(replay_tracking(tmp_path / "s.mcap", ropecpd.Tracker(n_nodes=50)))
    assert [f.frame for f, _ in replayed] == list(range(8))
    np.testing.assert_allclose(replayed[0][1], recorded[0])  # starts from the first recorded estimate
    for (_, again), first in zip(replayed[1:], recorded[1:], strict=True):
        assert np.abs(again - first).max() < 0.005  # the same clouds (float32 on disk) track the same
