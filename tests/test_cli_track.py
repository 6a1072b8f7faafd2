"""``ropecpd track``: offline tracking of our recordings and of ROS 2 bags (PointCloud2)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest
from mcap_ros2.writer import Writer as Ros2Writer

from app.cli import main
from server.recordings import Decoder, McapFile, RecordingReader, scene_lines

HEADER = """\
================================================================================
MSG: std_msgs/Header
builtin_interfaces/Time stamp
string frame_id
================================================================================
MSG: builtin_interfaces/Time
int32 sec
uint32 nanosec
"""
"""The message definitions of std_msgs/Header, which both messages below hold."""

POINTCLOUD2 = (
    """\
std_msgs/Header header
uint32 height
uint32 width
sensor_msgs/PointField[] fields
bool is_bigendian
uint32 point_step
uint32 row_step
uint8[] data
bool is_dense
"""
    + HEADER
    + """================================================================================
MSG: sensor_msgs/PointField
uint8 INT8    = 1
uint8 UINT8   = 2
uint8 INT16   = 3
uint8 UINT16  = 4
uint8 INT32   = 5
uint8 UINT32  = 6
uint8 FLOAT32 = 7
uint8 FLOAT64 = 8
string name
uint32 offset
uint8  datatype
uint32 count
"""
)

FRAMES = 12
T0 = 1_700_000_000_000_000_000


def rope_at(i: int, n: int = 50) -> np.ndarray:
    """The rope of frame i: 1 m along x, sliding 5 mm per frame along y, metres."""
    t = np.linspace(0.0, 1.0, n)
    return np.stack([t, np.full(n, 0.005 * i), np.full(n, 0.01)], axis=1)


def cloud_at(i: int, m: int = 500) -> np.ndarray:
    rng = np.random.default_rng(i)
    u = rng.uniform(0.0, 1.0, m)
    return np.stack([u, np.full(m, 0.005 * i), np.full(m, 0.01)], axis=1) + rng.normal(0.0, 0.002, (m, 3))


TFMESSAGE = (
    """\
geometry_msgs/TransformStamped[] transforms
================================================================================
MSG: geometry_msgs/TransformStamped
std_msgs/Header header
string child_frame_id
geometry_msgs/Transform transform
"""
    + HEADER
    + """================================================================================
MSG: geometry_msgs/Transform
geometry_msgs/Vector3 translation
geometry_msgs/Quaternion rotation
================================================================================
MSG: geometry_msgs/Vector3
float64 x
float64 y
float64 z
================================================================================
MSG: geometry_msgs/Quaternion
float64 x
float64 y
float64 z
float64 w
"""
)


def _tf(parent: str, child: str, xyz: tuple[float, float, float], quat=(0.0, 0.0, 0.0, 1.0)) -> dict:
    return {
        "header": {"stamp": {"sec": 1_700_000_000, "nanosec": 0}, "frame_id": parent},
        "child_frame_id": child,
        "transform": {
            "translation": dict(zip("xyz", xyz, strict=True)),
            "rotation": dict(zip("xyzw", quat, strict=True)),
        },
    }


def write_ros2_bag(
    path, topic: str = "/camera/depth/points", frame: str = "world", tf: list[dict] | None = None
) -> None:
    """A ROS 2 bag of organized PointCloud2 messages: x y z float32 plus rgb, with NaN holes, in
    ``frame``; ``tf``: transforms on /tf_static before the first cloud."""
    with open(path, "wb") as f:
        writer = Ros2Writer(f)
        if tf:
            tf_schema = writer.register_msgdef("tf2_msgs/msg/TFMessage", TFMESSAGE)
            writer.write_message("/tf_static", tf_schema, {"transforms": tf}, log_time=T0 - 1)
        schema = writer.register_msgdef("sensor_msgs/msg/PointCloud2", POINTCLOUD2)
        for i in range(FRAMES):
            pts = cloud_at(i)
            rec = np.zeros(len(pts) + 20, dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("rgb", "<u4")])
            rec["x"][:-20], rec["y"][:-20], rec["z"][:-20] = pts.T
            rec["x"][-20:] = np.nan  # holes, as depth cameras give
            rec["rgb"] = 0xFF0000
            fields = [
                {"name": n, "offset": 4 * k, "datatype": 7 if n != "rgb" else 6, "count": 1}
                for k, n in enumerate(("x", "y", "z", "rgb"))
            ]
            msg = {
                "header": {"stamp": {"sec": 1_700_000_000 + i, "nanosec": 0}, "frame_id": frame},
                "height": 1,
                "width": len(rec),
                "fields": fields,
                "is_bigendian": False,
                "point_step": 16,
                "row_step": 16 * len(rec),
                "data": rec.tobytes(),
                "is_dense": False,
            }
            writer.write_message(topic, schema, msg, log_time=T0 + i * 100_000_000)
        writer.finish()


def tracked_ropes(path) -> tuple[list[np.ndarray], set[str]]:
    reader = RecordingReader(path)
    decode = Decoder(reader)
    ropes, schemas = [], set()
    for msg in reader.messages():
        schemas.add(f"{msg.topic} {msg.schema_name}")
        if msg.topic == "/rope":
            ropes.append(scene_lines(decode(msg))[0])
    return ropes, schemas


def test_track_follows_the_rope_through_a_ros2_bag(tmp_path, capsys):
    bag = tmp_path / "bag.mcap"
    write_ros2_bag(bag)
    out = tmp_path / "out.mcap"
    assert main(["track", str(bag), "-o", str(out)]) == 0
    err = capsys.readouterr().err
    assert f"tracked {FRAMES} of {FRAMES} clouds" in err and "sensor_msgs/msg/PointCloud2" in err
    assert "cloud/s" in err  # the progress bar, on stderr
    ropes, schemas = tracked_ropes(out)
    assert {
        "/rope foxglove.SceneUpdate",
        "/cloud foxglove.PointCloud",
        "/rope/estimate ropecpd.TrackerEstimate",
    } <= schemas
    assert len(ropes) == FRAMES and ropes[0].shape == (50, 3)
    for i, nodes in enumerate(ropes):
        assert abs(nodes[:, 1].mean() - 0.005 * i) < 0.004, i  # followed the slide
        assert np.ptp(nodes[:, 0]) > 0.9


def test_track_finds_the_camera_from_the_bags_frames_or_is_told_it(tmp_path, capsys):
    bag = tmp_path / "optical.mcap"
    write_ros2_bag(bag, frame="camera_depth_optical_frame")  # REP 103: the camera's own frame
    assert main(["track", str(bag), "-q"]) == 0
    assert "camera at (0.000, 0.000, 0.000) m in the clouds' frame" in capsys.readouterr().err

    bag = tmp_path / "leaf.mcap"  # clouds in a frame the transforms show to be a sensor's (a leaf)
    write_ros2_bag(
        bag, frame="depth", tf=[_tf("world", "base", (0, 0, 0)), _tf("base", "depth", (0.1, 0, 1.0))]
    )
    assert main(["track", str(bag), "-q"]) == 0
    assert "camera at (0.000, 0.000, 0.000)" in capsys.readouterr().err

    bag = tmp_path / "world.mcap"  # clouds in the world frame, the camera a frame of its own
    turned = (0.0, 1.0, 0.0, 0.0)  # half a turn about y: the camera looks down
    tf = [_tf("world", "table", (0.2, 0.0, 0.0)), _tf("table", "cam", (0.1, -0.2, 1.2), turned)]
    write_ros2_bag(bag, tf=tf)
    assert main(["track", str(bag), "-q"]) == 0
    assert "camera not known" in capsys.readouterr().err
    assert main(["track", str(bag), "-q", "--camera-frame", "cam"]) == 0
    assert (
        "camera at (0.300, -0.200, 1.200) m in the clouds' frame: origin of frame 'cam'"
        in capsys.readouterr().err
    )
    assert main(["track", str(bag), "-q", "--camera-frame", "nowhere"]) == 2
    assert "do not connect frame 'nowhere'" in capsys.readouterr().err
    assert main(["track", str(bag), "-q", "--camera", "0.5,0,2"]) == 0
    assert "camera at (0.500, 0.000, 2.000) m in the clouds' frame: given" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["track", str(bag), "--camera", "1,2"])
    assert "is not X,Y,Z" in capsys.readouterr().err


def test_track_reads_our_own_recordings_and_writes_beside_them(tmp_path):
    src = tmp_path / "session.mcap"
    with McapFile(src) as f:
        for i in range(FRAMES):
            f.cloud("/trackers/a/cloud", cloud_at(i), T0 + i * 33_000_000)
            f.rope("/trackers/a/rope", rope_at(i), T0 + i * 33_000_000)
    # a real process, as a user runs it
    done = subprocess.run(
        [sys.executable, "-m", "app.cli", "track", str(src)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    out = tmp_path / "session.tracked.mcap"
    ropes, _ = tracked_ropes(out)
    assert len(ropes) == FRAMES
    np.testing.assert_allclose(ropes[-1][:, 1].mean(), 0.005 * (FRAMES - 1), atol=0.004)


def test_track_reads_a_recording_cut_off_by_a_crash_to_its_last_chunk(tmp_path, capsys):
    src = tmp_path / "cut.mcap"
    with McapFile(src, chunk_size=4096) as f:
        for i in range(FRAMES):
            f.cloud("/cloud", cloud_at(i), T0 + i)
    data = src.read_bytes()
    src.write_bytes(data[: int(len(data) * 0.6)])
    assert main(["track", str(src), "-o", str(tmp_path / "o.mcap"), "-q"]) == 0
    err = capsys.readouterr().err
    assert "cut off" in err
    ropes, _ = tracked_ropes(tmp_path / "o.mcap")
    assert 0 < len(ropes) < FRAMES


@pytest.mark.parametrize("case", ["missing", "not-mcap", "no-clouds", "two-topics", "wrong-topic"])
def test_track_says_what_is_wrong_with_its_input(tmp_path, capsys, case):
    path = tmp_path / "in.mcap"
    args = ["track", str(path), "-q"]
    if case == "not-mcap":
        path.write_bytes(b"hello")
    elif case == "no-clouds":
        with McapFile(path) as f:
            f.rope("/rope", rope_at(0), T0)
    elif case in ("two-topics", "wrong-topic"):
        with McapFile(path) as f:
            f.cloud("/a", cloud_at(0), T0)
            f.cloud("/b", cloud_at(1), T0)
        if case == "wrong-topic":
            args += ["--topic", "/c"]
    code = main(args)
    err = capsys.readouterr().err
    expected = {
        "missing": (2, "no such file"),
        "not-mcap": (2, "not a readable MCAP"),
        "no-clouds": (1, "no point cloud topic"),
        "two-topics": (2, "--topic: /a (foxglove.PointCloud), /b"),
        "wrong-topic": (2, "no cloud topic '/c'"),
    }[case]
    assert code == expected[0], err
    assert expected[1] in err


def test_starting_the_cli_imports_no_service_simulator_or_recording_library():
    code = (
        "import sys, ropecpd, app.cli; "
        "heavy = ('fastapi', 'foxglove', 'mcap', 'tqdm', 'server', 'uvicorn', 'pybullet', 'viser'); "
        "heavy = [m for m in heavy if m in sys.modules]; "
        "print(heavy)"
    )
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "[]"
