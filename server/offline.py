"""Offline tracking of a recording's clouds (``ropecpd track``).

Reads ``foxglove.PointCloud`` (our recordings) or ``sensor_msgs/msg/PointCloud2`` (ROS 2 bags,
decoded with mcap-ros2-support) from one topic, runs ``ropecpd.Tracker`` over them in order and
writes an MCAP with, per cloud, the cloud itself (``/cloud``), the tracked rope as a
``foxglove.SceneUpdate`` line strip (``/rope``) and the estimate as ``ropecpd.TrackerEstimate``
(``/rope/estimate``), at the input's log times. A recording cut off by a crash is tracked up to
its last complete chunk.

Where the camera stands matters: the cloud shows the side of the rope the camera saw, and a
tracker told the camera's centre removes that bias (and reads the rope's radius off the cloud).
It is taken, in order, from ``camera`` (``--camera X,Y,Z``, in the cloud's frame); from
``camera_frame`` (``--camera-frame NAME``: that frame's origin, through the recording's frame
transforms, ``tf2_msgs/msg/TFMessage`` or ``foxglove.FrameTransform(s)``, as they stand at the
first cloud); from the cloud's own frame when the transforms show it is a sensor's (a leaf of
their tree: camera drivers publish clouds in the camera's frame) or its name ends in
``_optical_frame`` (REP 103's camera frames); or from a frame named ``camera`` in the
transforms (our session recordings, ``app.stream.CAMERA_FRAME``). The report says which.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

import ropecpd

from . import messages
from .recordings import CLOUD_SCHEMAS, BadRecording, Decoder, McapFile, RecordingReader, cloud_points
from .trackers import fit_of

TF_SCHEMAS = ("tf2_msgs/msg/TFMessage", "foxglove.FrameTransform", "foxglove.FrameTransforms")
CAMERA_FRAME = "camera"
"""The camera's frame in our session recordings (``app.stream.CAMERA_FRAME``)."""


class TrackError(Exception):
    def __init__(self, message: str, *, no_data: bool = False):
        super().__init__(message)
        self.no_data = no_data


@dataclass
class TrackReport:
    input: Path
    output: Path
    topic: str
    schema: str
    clouds: int = 0
    tracked: int = 0
    skipped: int = 0  # clouds before the rope was first found
    poor: int = 0  # frames whose fit was flagged
    lost: int = 0
    seconds: float = 0.0
    truncated: str | None = None
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        per = 1e3 * self.seconds / max(self.tracked, 1)
        lines = [
            f"tracked {self.tracked} of {self.clouds} clouds on {self.topic} ({self.schema})",
            f"  written to {self.output}",
            f"  {per:.2f} ms per cloud; {self.poor} poor fits, {self.lost} frames lost, "
            f"{self.skipped} clouds before the rope was found",
        ]
        if self.truncated:
            lines.append(f"  the input is cut off: read up to its last complete chunk ({self.truncated})")
        lines.extend(f"  {n}" for n in self.notes)
        return "\n".join(lines)


def _cloud_topics(path: Path) -> tuple[dict[str, str], dict[str, int] | None, bool]:
    """Cloud topics -> schema name, the message count of the summary when there is one, and
    whether the file has a channel of frame transforms (``TF_SCHEMAS``)."""
    from mcap.reader import make_reader

    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # no usable summary (cut off): scan instead
        summary = None
    counts = None
    if summary is not None:
        channels, schemas = summary.channels, summary.schemas
        if summary.statistics is not None:
            per_channel = summary.statistics.channel_message_counts
            counts = {ch.topic: per_channel.get(cid, 0) for cid, ch in channels.items()}
    else:
        reader = RecordingReader(path)
        for _ in reader.messages(topics=()):
            pass
        channels, schemas = reader.channels, reader.schemas
    names = {ch.topic: getattr(schemas.get(ch.schema_id), "name", "") for ch in channels.values()}
    topics = {t: n for t, n in names.items() if n in CLOUD_SCHEMAS}
    return topics, counts, any(n in TF_SCHEMAS for n in names.values())


@dataclass(frozen=True)
class CameraGuess:
    """Where the camera stands in the cloud's frame (None: not known), and how that was found."""

    position: tuple[float, float, float] | None
    source: str


def _matrix(translation: object, rotation: object) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    T = np.eye(4)
    T[:3, :3] = Rotation.from_quat([rotation.x, rotation.y, rotation.z, rotation.w]).as_matrix()
    T[:3, 3] = [translation.x, translation.y, translation.z]
    return T


def _transforms(msg: object, decoded: object) -> list[tuple[str, str, np.ndarray]]:
    """(parent, child, child-to-parent (4, 4)) of each transform in a decoded message."""
    if msg.schema_name == "tf2_msgs/msg/TFMessage":
        return [
            (t.header.frame_id, t.child_frame_id, _matrix(t.transform.translation, t.transform.rotation))
            for t in decoded.transforms
        ]
    items = decoded.transforms if msg.schema_name == "foxglove.FrameTransforms" else [decoded]
    return [(t.parent_frame_id, t.child_frame_id, _matrix(t.translation, t.rotation)) for t in items]


def _origin_in(frames: dict[str, tuple[str, np.ndarray]], frame: str, target: str) -> np.ndarray | None:
    """The origin of ``frame`` in ``target``'s coordinates through ``frames`` (child -> (parent,
    child-to-parent)), or None when the two are not connected."""

    def to_root(f: str) -> list[tuple[str, np.ndarray]]:
        path, seen = [], {f}
        while f in frames:
            parent, T = frames[f]
            path.append((f, T))
            if parent in seen:
                break
            seen.add(parent)
            f = parent
        path.append((f, np.eye(4)))
        return path

    a, b = to_root(frame), to_root(target)
    common = {f for f, _ in a} & {f for f, _ in b}
    if not common:
        return None
    up = np.eye(4)  # frame -> the first common frame
    for f, T in a:
        if f in common:
            root = f
            break
        up = T @ up
    down = np.eye(4)  # target -> the same frame
    for f, T in b:
        if f == root:
            break
        down = T @ down
    return (np.linalg.inv(down) @ up)[:3, 3]


def find_camera(
    path: Path, topic: str, camera_frame: str | None = None, transforms: bool = True
) -> CameraGuess:
    """The camera's centre in the frame of ``topic``'s clouds, from ``path``'s frame transforms
    (see the module docstring); ``CameraGuess(None, why not)`` when they do not say.
    ``transforms``: False where the file is known to hold none (then only the first cloud is read)."""
    reader = RecordingReader(path)
    decode = Decoder(reader)
    frames: dict[str, tuple[str, np.ndarray]] = {}
    cloud_frame = None
    for msg in reader.messages():
        if msg.schema_name in TF_SCHEMAS:
            try:
                for parent, child, T in _transforms(msg, decode(msg)):
                    frames.setdefault(child, (parent, T))
            except (BadRecording, ValueError, AttributeError):
                continue
        elif msg.topic == topic and cloud_frame is None:
            try:
                decoded = decode(msg)
            except BadRecording:
                continue
            header = getattr(decoded, "header", None)
            cloud_frame = str(header.frame_id if header is not None else getattr(decoded, "frame_id", ""))
            if frames or not transforms:
                break  # the transforms as they stand at the first cloud
    if cloud_frame is None:
        return CameraGuess(None, "no cloud to read a frame from")
    if camera_frame is not None:
        found = _origin_in(frames, camera_frame, cloud_frame) if camera_frame != cloud_frame else np.zeros(3)
        if found is None:
            raise TrackError(
                f"the recording's transforms do not connect frame {camera_frame!r} to the clouds' "
                f"frame {cloud_frame!r} (frames: {', '.join(sorted(frames)) or 'none'})"
            )
        return CameraGuess(tuple(float(v) for v in found), f"origin of frame {camera_frame!r}")
    parents = {parent for parent, _ in frames.values()}
    if (cloud_frame in frames and cloud_frame not in parents) or cloud_frame.endswith("_optical_frame"):
        return CameraGuess((0.0, 0.0, 0.0), f"the clouds' own frame {cloud_frame!r}, a camera's")
    if CAMERA_FRAME in frames and cloud_frame != CAMERA_FRAME:
        found = _origin_in(frames, CAMERA_FRAME, cloud_frame)
        if found is not None:
            return CameraGuess(tuple(float(v) for v in found), f"origin of frame {CAMERA_FRAME!r}")
    return CameraGuess(None, f"nothing says where the camera of frame {cloud_frame!r} stands")


def track_file(
    path: Path,
    *,
    topic: str | None = None,
    output: Path | None = None,
    n_nodes: int = 50,
    progress: bool = True,
    tracker_options: dict | None = None,
    camera: tuple[float, float, float] | None = None,
    camera_frame: str | None = None,
) -> TrackReport:
    """Track the clouds of ``path`` and write the result; see the module docstring."""
    from tqdm import tqdm

    if not path.is_file():
        raise TrackError(f"no such file: {path}")
    try:
        topics, counts, transforms = _cloud_topics(path)
    except BadRecording as exc:
        raise TrackError(f"{path} is not a readable MCAP file: {exc}") from None
    if topic is None:
        if not topics:
            raise TrackError(
                f"{path} has no point cloud topic (foxglove.PointCloud or {CLOUD_SCHEMAS[1]})", no_data=True
            )
        if len(topics) > 1:
            listed = ", ".join(f"{t} ({s})" for t, s in sorted(topics.items()))
            raise TrackError(f"{path} has several cloud topics, choose one with --topic: {listed}")
        topic = next(iter(topics))
    elif topic not in topics:
        listed = ", ".join(sorted(topics)) or "none"
        raise TrackError(f"{path} has no cloud topic {topic!r} (cloud topics: {listed})")
    output = output or path.with_name(path.stem + ".tracked.mcap")
    if output.resolve() == path.resolve():
        raise TrackError("the output must not be the input")
    total = None if not counts else counts.get(topic)

    options = dict(tracker_options or {})
    if camera is not None:
        guess = CameraGuess(tuple(float(c) for c in camera), "given")
    elif "camera" in options:
        guess = CameraGuess(options["camera"], "given")
    else:
        guess = find_camera(path, topic, camera_frame, transforms)
    if guess.position is not None:
        options["camera"] = guess.position
    try:
        tracker = ropecpd.Tracker(n_nodes=n_nodes, **options)
    except (TypeError, ValueError) as exc:
        raise TrackError(f"bad tracker settings: {exc}") from None
    report = TrackReport(path, output, topic, topics[topic])
    if guess.position is None:
        report.notes.append(
            f"camera not known ({guess.source}): found from the clouds unless they do not say; "
            "pass --camera X,Y,Z or --camera-frame NAME where it is known"
        )
    else:
        x, y, z = guess.position
        report.notes.append(f"camera at ({x:.3f}, {y:.3f}, {z:.3f}) m in the clouds' frame: {guess.source}")
    reader = RecordingReader(path)
    decode = Decoder(reader)
    started = False
    bar = tqdm(total=total, unit="cloud", file=sys.stderr, disable=not progress, desc=path.name)
    with McapFile(output, allow_overwrite=True) as out:
        out.metadata(messages.METADATA, {"kind": "tracked", "format": messages.FORMAT, "source": path.name})
        for msg in reader.messages(topics=[topic]):
            report.clouds += 1
            bar.update(1)
            try:
                cloud = cloud_points(msg, decode(msg))
            except (BadRecording, ValueError) as exc:
                report.notes.append(f"cloud {report.clouds - 1} skipped: {exc}")
                continue
            t0 = time.perf_counter()
            try:
                if not started:
                    tracker.initialize(cloud)
                    started = True
                nodes = tracker.update(cloud)
            except ValueError:
                if not started:
                    report.skipped += 1
                    continue
                raise
            dt = time.perf_counter() - t0
            report.seconds += dt
            report.tracked += 1
            fit = fit_of(tracker.quality)
            report.poor += not fit.get("ok", True)
            report.lost += bool(fit.get("lost", False))
            t = msg.log_time
            out.cloud("/cloud", cloud, t)
            out.rope("/rope", nodes, t)
            estimate = messages.EstimateRecord(
                tracker="offline",
                frame=report.tracked - 1,
                nodes=np.asarray(nodes).tolist(),
                fit=fit,
                timing={"update_ms": dt * 1e3, "total_ms": dt * 1e3},
                cloud_points=len(cloud),
                time=t / 1e9,
            )
            messages.log(out, "/rope/estimate", estimate, t)
    bar.close()
    if guess.position is None:
        found = tracker.camera
        report.notes.append(
            "camera found from how the clouds lie on the rope: "
            + ("({:.3f}, {:.3f}, {:.3f}) m".format(*found) if found is not None else "they did not say")
        )
    if reader.truncated:
        report.truncated = reader.stop_reason
    if report.tracked == 0:
        raise TrackError(f"no cloud of {topic} could be tracked ({report.clouds} read)", no_data=True)
    return report
