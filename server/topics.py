"""Typed messages on topics of one ``foxglove.Context``, wherever the context's sinks send them.

A :class:`Publisher` turns arrays into Foxglove's well-known messages and logs them on channels of
its context, made on first use of a topic; it knows nothing of sinks. Whoever owns it attaches
them to ``publisher.context``: an MCAP file (``server.recordings.McapFile``), the live WebSocket
server (``server.live.LiveServer``). So a recording and a live stream of the same calls carry the
same topics, schemas and encodings, byte for byte.

Schemas: ``foxglove.PointCloud`` (clouds), ``foxglove.SceneUpdate`` (line strips: the rope, the
warped grid; embedded STL models: the arms), ``foxglove.PosesInFrame`` (waypoints),
``foxglove.FrameTransforms`` (link frames), ``foxglove.RawImage`` (camera images), and our own
JSON schemas (``server.messages``) for app messages.

Units: metres; quaternions scalar-last; times in nanoseconds on the publisher's ``clock`` (the
wall clock, ``time.time_ns``, unless told otherwise). Geometry is given in the publisher's
``frame`` (``"world"`` unless told otherwise) unless a message names its own frames.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import foxglove
import numpy as np
import numpy.typing as npt
from foxglove.channels import (
    FrameTransformsChannel,
    PointCloudChannel,
    PosesInFrameChannel,
    RawImageChannel,
    SceneUpdateChannel,
)
from foxglove.messages import (
    Color,
    FrameTransform,
    FrameTransforms,
    LinePrimitive,
    LinePrimitiveLineType,
    ModelPrimitive,
    PackedElementField,
    PackedElementFieldNumericType,
    Point3,
    PointCloud,
    Pose,
    PosesInFrame,
    Quaternion,
    RawImage,
    SceneEntity,
    SceneUpdate,
    Timestamp,
    Vector3,
)
from scipy.spatial.transform import Rotation

WORLD = "world"
"""The default name of the world frame (metres, z up)."""

Clock = Callable[[], int]
"""A clock: nanoseconds now (on whatever epoch the stream's users agree on)."""

RGBA = tuple[float, float, float, float]
ROPE_COLOR: RGBA = (0.9, 0.2, 0.1, 1.0)
GRID_COLOR: RGBA = (0.2, 0.5, 0.9, 0.8)


def now_ns() -> int:
    """The wall clock, nanoseconds since the epoch (the default :data:`Clock`)."""
    return time.time_ns()


def stamp(t_ns: int) -> Timestamp:
    return Timestamp(t_ns // 1_000_000_000, t_ns % 1_000_000_000)


def _color(rgba: RGBA) -> Color:
    return Color(r=rgba[0], g=rgba[1], b=rgba[2], a=rgba[3])


_IDENTITY = Pose(position=Vector3(x=0.0, y=0.0, z=0.0), orientation=Quaternion(x=0.0, y=0.0, z=0.0, w=1.0))
_XYZ = [
    PackedElementField(name=n, offset=4 * k, type=PackedElementFieldNumericType.Float32)
    for k, n in enumerate(("x", "y", "z"))
]
_XYZRGBA = _XYZ + [
    PackedElementField(name=n, offset=12 + k, type=PackedElementFieldNumericType.Uint8)
    for k, n in enumerate(("red", "green", "blue", "alpha"))
]


def quaternions(R: npt.ArrayLike) -> npt.NDArray[np.float64]:
    """(K, 3, 3) rotation matrices as (K, 4) scalar-last unit quaternions with w >= 0, as
    ``scipy.spatial.transform.Rotation.from_matrix(R).as_quat()`` up to sign. When every rotation
    turns by less than about 160 degrees (4 w^2 = 1 + trace > 0.2), w comes from the trace and
    x, y, z from the skew part, in a tenth of scipy's time for the few dozen frames of a message;
    otherwise scipy does it all."""
    m = np.asarray(R, float).reshape(-1, 3, 3)
    four_w2 = 1.0 + m[:, 0, 0] + m[:, 1, 1] + m[:, 2, 2]
    if not np.all(four_w2 > 0.2):
        q = Rotation.from_matrix(m).as_quat()
        return q * np.where(q[:, 3:] < 0, -1.0, 1.0)
    w4 = 2.0 * np.sqrt(four_w2)  # 4 w
    q = np.stack(
        [
            (m[:, 2, 1] - m[:, 1, 2]) / w4,
            (m[:, 0, 2] - m[:, 2, 0]) / w4,
            (m[:, 1, 0] - m[:, 0, 1]) / w4,
            w4 / 4.0,
        ],
        axis=1,
    )
    return q / np.linalg.norm(q, axis=1, keepdims=True)


STL = "model/stl"
"""The media type of :func:`stl`'s models."""


def stl(vertices: npt.ArrayLike, faces: npt.ArrayLike) -> bytes:
    """A triangle mesh, vertices (V, 3) metres and faces (F, 3) indices, as binary STL: an
    80-byte header, the triangle count (u32), then per triangle its unit normal and three corners
    (float32) and two spare bytes, little-endian."""
    v = np.asarray(vertices, float).reshape(-1, 3)
    tri = v[np.asarray(faces, np.int64).reshape(-1, 3)]  # (F, 3, 3)
    normal = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    length = np.linalg.norm(normal, axis=1, keepdims=True)
    normal = np.divide(normal, length, out=np.zeros_like(normal), where=length > 0)
    rec = np.zeros(len(tri), dtype=[("n", "<f4", 3), ("v", "<f4", (3, 3)), ("attr", "<u2")])
    rec["n"], rec["v"] = normal, tri
    return b"RopeCPD mesh".ljust(80, b" ") + np.uint32(len(tri)).astype("<u4").tobytes() + rec.tobytes()


def _points(xyz: npt.ArrayLike) -> list[Point3]:
    return [Point3(x=float(x), y=float(y), z=float(z)) for x, y, z in np.asarray(xyz, float).reshape(-1, 3)]


@dataclass(frozen=True)
class Transform:
    """Frame ``child`` in frame ``parent``: ``matrix`` (4, 4) maps child coordinates to the
    parent's (rotation and translation, metres)."""

    parent: str
    child: str
    matrix: npt.NDArray[np.float64]


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh drawn in frame ``frame`` (it moves with it): ``vertices`` (V, 3) metres in
    that frame, ``faces`` (F, 3) vertex indices, one ``color``; ``id`` names the entity."""

    id: str
    frame: str
    vertices: npt.NDArray[np.float64]
    faces: npt.NDArray[np.int64]
    color: RGBA = (0.8, 0.8, 0.82, 1.0)


class Publisher:
    """Logs typed messages on the topics of ``context`` (a new ``foxglove.Context`` by default:
    two publishers never see each other's channels). Safe to call from several threads.

    frame: the world frame's name, the frame of every geometry given here. clock: the stream's
    :data:`Clock`; the methods take explicit times (``t_ns``), which callers read from it.
    """

    def __init__(
        self, context: foxglove.Context | None = None, *, frame: str = WORLD, clock: Clock = now_ns
    ) -> None:
        self.context = context or foxglove.Context()
        self.frame = frame
        self.clock = clock
        self._channels: dict[str, Any] = {}
        self._lock = threading.Lock()

    def _channel(self, topic: str, make: Callable[[], Any]) -> Any:
        ch = self._channels.get(topic)
        if ch is None:
            with self._lock:
                ch = self._channels.get(topic)
                if ch is None:
                    ch = self._channels[topic] = make()
        return ch

    def _typed(self, topic: str, kind: type) -> Any:
        return self._channel(topic, lambda: kind(topic, context=self.context))

    def subscriptions(self, topic: str) -> int:
        """How many times a sink began listening to ``topic``: 1 here, for sinks that take every
        channel from its start (an MCAP file); a live server counts its clients' subscriptions
        (``server.live.LiveServer``)."""
        return 1

    def subscribed(self, topic: str) -> bool:
        """Whether anything listens on ``topic`` now: a sink that takes every channel (an MCAP
        file), or a live client subscribed to it. A topic not logged yet counts as listened to."""
        ch = self._channels.get(topic)
        return ch is None or ch.has_sinks()

    def cloud(self, topic: str, points: np.ndarray, t_ns: int, colors: np.ndarray | None = None) -> None:
        """Log (M, 3) metres points, optional (M, 3) uint8 colours, as ``foxglove.PointCloud``."""
        pts = np.asarray(points, dtype="<f4").reshape(-1, 3)
        if colors is None:
            data, stride, fields = pts.tobytes(), 12, _XYZ
        else:
            rec = np.empty(len(pts), dtype=[("xyz", "<f4", 3), ("rgba", "u1", 4)])
            rec["xyz"] = pts
            rec["rgba"][:, :3] = np.asarray(colors, dtype=np.uint8).reshape(-1, 3)
            rec["rgba"][:, 3] = 255
            data, stride, fields = rec.tobytes(), 16, _XYZRGBA
        msg = PointCloud(
            timestamp=stamp(t_ns),
            frame_id=self.frame,
            pose=_IDENTITY,
            point_stride=stride,
            fields=fields,
            data=data,
        )
        self._typed(topic, PointCloudChannel).log(msg, log_time=t_ns)

    def lines(
        self,
        topic: str,
        polylines: Sequence[np.ndarray],
        t_ns: int,
        *,
        entity: str,
        color: RGBA = ROPE_COLOR,
        thickness: float = 0.01,
    ) -> None:
        """Log polylines, each (K, 3) metres, as one ``foxglove.SceneUpdate`` entity of line strips."""
        prims = [
            LinePrimitive(
                type=LinePrimitiveLineType.LineStrip,
                pose=_IDENTITY,
                thickness=thickness,
                points=_points(line),
                color=_color(color),
            )
            for line in polylines
        ]
        msg = SceneUpdate(
            entities=[SceneEntity(timestamp=stamp(t_ns), frame_id=self.frame, id=entity, lines=prims)]
        )
        self._typed(topic, SceneUpdateChannel).log(msg, log_time=t_ns)

    def rope(
        self, topic: str, nodes: np.ndarray, t_ns: int, *, entity: str = "rope", color: RGBA = ROPE_COLOR
    ) -> None:
        """Log (N, 3) metres rope nodes as a line strip through them."""
        self.lines(topic, [nodes], t_ns, entity=entity, color=color)

    def poses(self, topic: str, positions: np.ndarray, quaternions: np.ndarray, t_ns: int) -> None:
        """Log (K, 3) metres positions with (K, 4) scalar-last quaternions as ``foxglove.PosesInFrame``."""
        poses = [
            Pose(
                position=Vector3(x=float(p[0]), y=float(p[1]), z=float(p[2])),
                orientation=Quaternion(x=float(q[0]), y=float(q[1]), z=float(q[2]), w=float(q[3])),
            )
            for p, q in zip(np.asarray(positions, float), np.asarray(quaternions, float), strict=True)
        ]
        msg = PosesInFrame(timestamp=stamp(t_ns), frame_id=self.frame, poses=poses)
        self._typed(topic, PosesInFrameChannel).log(msg, log_time=t_ns)

    def transforms(self, topic: str, transforms: Sequence[Transform], t_ns: int) -> None:
        """Log frames, each in its parent, as one ``foxglove.FrameTransforms``."""
        if not transforms:
            return
        mats = np.asarray([tf.matrix for tf in transforms], dtype=float).reshape(-1, 4, 4)
        xyz = mats[:, :3, 3].tolist()
        quats = quaternions(mats[:, :3, :3]).tolist()
        ts = stamp(t_ns)
        msg = FrameTransforms(
            transforms=[
                FrameTransform(
                    timestamp=ts,
                    parent_frame_id=tf.parent,
                    child_frame_id=tf.child,
                    translation=Vector3(x=p[0], y=p[1], z=p[2]),
                    rotation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]),
                )
                for tf, p, q in zip(transforms, xyz, quats, strict=True)
            ]
        )
        self._typed(topic, FrameTransformsChannel).log(msg, log_time=t_ns)

    def meshes(self, topic: str, meshes: Sequence[Mesh], t_ns: int) -> None:
        """Log triangle meshes as one ``foxglove.SceneUpdate``: an entity per mesh, locked to its
        frame (it follows the frame's transforms) and kept until replaced, holding the mesh as an
        embedded binary STL model (:func:`stl`)."""
        entities = [
            SceneEntity(
                timestamp=stamp(t_ns),
                frame_id=m.frame,
                id=m.id,
                frame_locked=True,
                models=[
                    ModelPrimitive(
                        pose=_IDENTITY,
                        scale=Vector3(x=1.0, y=1.0, z=1.0),
                        color=_color(m.color),
                        override_color=True,
                        media_type=STL,
                        data=stl(m.vertices, m.faces),
                    )
                ],
            )
            for m in meshes
        ]
        self._typed(topic, SceneUpdateChannel).log(SceneUpdate(entities=entities), log_time=t_ns)

    def image(self, topic: str, rgb: npt.NDArray[np.uint8], t_ns: int, *, frame: str) -> None:
        """Log an (H, W, 3) uint8 RGB image taken in camera frame ``frame`` as ``foxglove.RawImage``
        (encoding ``rgb8``)."""
        img = np.ascontiguousarray(rgb, dtype=np.uint8)
        if img.ndim != 3 or img.shape[2] != 3:
            raise ValueError(f"an RGB image must be (H, W, 3), got {img.shape}")
        h, w, _ = img.shape
        msg = RawImage(
            timestamp=stamp(t_ns),
            frame_id=frame,
            width=w,
            height=h,
            encoding="rgb8",
            step=3 * w,
            data=img.tobytes(),
        )
        self._typed(topic, RawImageChannel).log(msg, log_time=t_ns)

    def json(
        self, topic: str, schema_name: str, schema: dict[str, Any], message: dict[str, Any] | bytes, t_ns: int
    ) -> None:
        """Log an app message as JSON under our own named JSON schema (``message``: a dict, or
        its JSON text already encoded)."""

        def make() -> foxglove.Channel:
            fs = foxglove.Schema(name=schema_name, encoding="jsonschema", data=json.dumps(schema).encode())
            return foxglove.Channel(topic, schema=fs, message_encoding="json", context=self.context)

        data = message if isinstance(message, bytes) else json.dumps(message, separators=(",", ":")).encode()
        self._channel(topic, make).log(data, log_time=t_ns)

    def close_channels(self) -> None:
        """Close every channel (a live client sees them unadvertised)."""
        with self._lock:
            channels, self._channels = list(self._channels.values()), {}
        for ch in channels:
            ch.close()
            # foxglove-sdk 0.30 keeps every JSON Channel it ever made in a module-level dict
            # (about 0.7 kB each); drop ours so a long-running service does not accumulate them
            registry = getattr(foxglove.channel, "_channels_by_id", None)
            if isinstance(ch, foxglove.Channel) and isinstance(registry, dict):
                registry.pop(ch.id(), None)
