"""MCAP files: written with foxglove-sdk, read back tolerantly, validated strictly.

Writing: :class:`McapFile` is a ``server.topics.Publisher`` (Foxglove's well-known schemas for
what Foxglove can draw, our own JSON schemas from ``server.messages`` for app messages) whose own
``foxglove.Context`` has one MCAP sink, so two files written at once never see each other's
channels. :func:`write_atomic` writes a file to a temporary name and renames it into place.

Reading: :class:`RecordingReader` walks the records in file order. A file cut off by a crash
reads back up to its last complete chunk (``truncated`` is then set); nothing past a damaged
record is trusted. Chunks are decompressed with a bound, so a hostile file cannot inflate itself.

Validation: :func:`inspect_recording` reads a whole file strictly and decodes every message; it
raises :class:`BadRecording` with the reason on the first problem.

Units: metres, world frame ``"world"`` (unless a writer names another), times in nanoseconds
since the epoch.
"""

from __future__ import annotations

import io
import json
import os
import struct
import tempfile
import zlib
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import foxglove
import numpy as np
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Footer, Header, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap_protobuf.decoder import DecoderFactory as ProtobufDecoderFactory
from mcap_ros2.decoder import DecoderFactory as Ros2DecoderFactory

from .topics import WORLD, Clock, Publisher, now_ns

MAGIC = b"\x89MCAP0\r\n"
POINT_CLOUD = "foxglove.PointCloud"
SCENE_UPDATE = "foxglove.SceneUpdate"
POSES_IN_FRAME = "foxglove.PosesInFrame"
ROS2_POINT_CLOUD = "sensor_msgs/msg/PointCloud2"
CLOUD_SCHEMAS = (POINT_CLOUD, ROS2_POINT_CLOUD)
KNOWN_SCHEMA_ENCODINGS = ("protobuf", "jsonschema", "ros2msg", "")
KNOWN_MESSAGE_ENCODINGS = ("protobuf", "json", "cdr")


# --------------------------------------------------------------------------------------------
# Writing


class McapFile(Publisher):
    """One MCAP file being written: a :class:`~server.topics.Publisher` (the logging methods:
    ``cloud``, ``lines``, ``rope``, ``poses``, ``transforms``, ``meshes``, ``image``, ``json``)
    whose own ``foxglove.Context`` has this file as its sink, so two files written at once never
    see each other's channels.

    ``flush()`` ends the current chunk and pushes it to the file: whatever was logged before a
    flush survives a crash.
    """

    def __init__(
        self,
        path: Path | str,
        *,
        allow_overwrite: bool = False,
        chunk_size: int = 256 * 1024,
        frame: str = WORLD,
        clock: Clock = now_ns,
    ):
        super().__init__(frame=frame, clock=clock)
        self.path = Path(path)
        options = foxglove.mcap.MCAPWriteOptions(chunk_size=chunk_size)
        self._writer = foxglove.open_mcap(
            self.path, allow_overwrite=allow_overwrite, context=self.context, writer_options=options
        )
        self._closed = False

    def __enter__(self) -> McapFile:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def metadata(self, name: str, values: dict[str, str]) -> None:
        self._writer.write_metadata(name, values)

    def flush(self) -> None:
        """End the current chunk and write it out."""
        self._writer.flush()

    def close(self) -> None:
        if not self._closed:
            self._closed = True
            self._writer.close()
            self.close_channels()


def _fsync_path(path: Path, directory: bool = False) -> None:
    fd = os.open(path, os.O_RDONLY | (os.O_DIRECTORY if directory else 0))
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def write_atomic(path: Path, fill: Callable[[McapFile], None]) -> None:
    """Write ``path`` by ``fill``-ing a temporary file beside it, syncing it and renaming it over
    ``path``: a reader (or a crash) sees the old file or the new one, never a mix."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    tmp = Path(tmp_name)
    try:
        with McapFile(tmp, allow_overwrite=True) as f:
            fill(f)
        _fsync_path(tmp)
        os.replace(tmp, path)
        _fsync_path(path.parent, directory=True)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


# --------------------------------------------------------------------------------------------
# Reading


class BadRecording(ValueError):
    """A file that is not a readable MCAP recording; the message says why."""


@dataclass(frozen=True)
class RecordedMessage:
    topic: str
    schema_name: str
    schema_encoding: str
    message_encoding: str
    log_time: int  # ns
    data: bytes
    schema_id: int
    channel_id: int


@dataclass(frozen=True)
class Limits:
    """Bounds a reader holds any file to."""

    max_record_bytes: int = 256 * 1024 * 1024
    max_chunk_bytes: int = 256 * 1024 * 1024  # uncompressed
    max_messages: int = 10_000_000


def _decompress(chunk: Chunk, limits: Limits) -> bytes:
    size = chunk.uncompressed_size
    if size > limits.max_chunk_bytes:
        raise BadRecording(
            f"a chunk claims {size} uncompressed bytes, above the limit of {limits.max_chunk_bytes}"
        )
    if chunk.compression == "":
        data = chunk.data
    elif chunk.compression == "zstd":
        import zstandard

        try:
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=size)
        except zstandard.ZstdError as exc:
            raise BadRecording(f"a zstd chunk does not decompress: {exc}") from None
    elif chunk.compression == "lz4":
        import lz4.frame

        try:
            dec = lz4.frame.LZ4FrameDecompressor()
            data = dec.decompress(chunk.data, max_length=size)
            if not dec.eof and not dec.needs_input:
                raise BadRecording("an lz4 chunk inflates beyond its declared size")
        except RuntimeError as exc:
            raise BadRecording(f"an lz4 chunk does not decompress: {exc}") from None
    else:
        raise BadRecording(f"unknown chunk compression {chunk.compression!r}")
    if len(data) != size:
        raise BadRecording(f"a chunk inflates to {len(data)} bytes, not the {size} it declares")
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise BadRecording("a chunk fails its CRC check")
    return data


_CHUNK_RECORDS = {Opcode.CHANNEL: Channel, Opcode.SCHEMA: Schema}


def _chunk_records(data: bytes) -> Iterator[Channel | Schema | Message]:
    view = memoryview(data)
    pos, end = 0, len(data)
    while pos < end:
        if end - pos < 9:
            raise BadRecording("a chunk ends inside a record header")
        opcode = view[pos]
        (length,) = struct.unpack_from("<Q", view, pos + 1)
        body_start = pos + 9
        if length > end - body_start:
            raise BadRecording("a record inside a chunk runs past the chunk's end")
        body = bytes(view[body_start : body_start + length])
        pos = body_start + length
        stream = _data_stream(body)
        if opcode == Opcode.MESSAGE:
            yield Message.read(stream, length)
        elif opcode in _CHUNK_RECORDS:
            yield _CHUNK_RECORDS[opcode].read(stream)


def _data_stream(body: bytes) -> Any:
    from mcap.data_stream import ReadDataStream

    return ReadDataStream(io.BytesIO(body))


class RecordingReader:
    """Reads the messages of one MCAP file in file order.

    ``strict=False`` (the default) stops quietly at the first truncated or damaged record and sets
    ``truncated`` and ``stop_reason``: a recording cut off by a crash reads back to its last
    complete chunk. ``strict=True`` raises :class:`BadRecording` instead, and also when the
    footer is missing.
    """

    def __init__(self, source: Path | str | bytes, *, strict: bool = False, limits: Limits | None = None):
        self.source = source
        self.strict = strict
        self.limits = limits or Limits()
        self.schemas: dict[int, Schema] = {}
        self.channels: dict[int, Channel] = {}
        self.metadata: dict[str, dict[str, str]] = {}
        self.header: Header | None = None
        self.truncated = False
        self.complete = False
        self.stop_reason: str | None = None
        self.message_count = 0

    def _open(self) -> io.BufferedIOBase:
        if isinstance(self.source, bytes | bytearray | memoryview):
            return io.BytesIO(bytes(self.source))
        return open(self.source, "rb")  # noqa: SIM115 - closed by messages()

    def _fail(self, reason: str) -> None:
        if self.strict:
            raise BadRecording(reason)
        self.truncated = True
        self.stop_reason = reason

    def _records(self, stream: io.BufferedIOBase) -> Iterator[Any]:
        reader = StreamReader(
            stream,
            skip_magic=False,
            emit_chunks=True,
            validate_crcs=self.strict,
            record_size_limit=self.limits.max_record_bytes,
        )
        for record in reader.records:
            if isinstance(record, Chunk):
                yield from _chunk_records(_decompress(record, self.limits))
            else:
                yield record

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[RecordedMessage]:
        """Messages in file order (optionally only on ``topics``)."""
        wanted = None if topics is None else set(topics)
        stream = self._open()
        try:
            head = stream.read(len(MAGIC))
            if head != MAGIC:
                if MAGIC.startswith(head):
                    self._fail("the file ends inside its magic bytes (cut off)")
                    return
                raise BadRecording("not an MCAP file (bad magic bytes at the start)")
            stream.seek(0)
            try:
                for record in self._records(stream):
                    if isinstance(record, Header):
                        self.header = record
                    elif isinstance(record, Schema):
                        if record.encoding not in KNOWN_SCHEMA_ENCODINGS:
                            raise BadRecording(
                                f"schema {record.name!r} has unknown encoding {record.encoding!r}"
                            )
                        self.schemas[record.id] = record
                    elif isinstance(record, Channel):
                        if record.schema_id and record.schema_id not in self.schemas:
                            raise BadRecording(
                                f"channel {record.topic!r} refers to unknown schema {record.schema_id}"
                            )
                        self.channels[record.id] = record
                    elif isinstance(record, Metadata):
                        self.metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Message):
                        ch = self.channels.get(record.channel_id)
                        if ch is None:
                            raise BadRecording(f"a message refers to unknown channel {record.channel_id}")
                        self.message_count += 1
                        if self.message_count > self.limits.max_messages:
                            raise BadRecording(f"more than {self.limits.max_messages} messages")
                        if wanted is not None and ch.topic not in wanted:
                            continue
                        sc = self.schemas.get(ch.schema_id)
                        yield RecordedMessage(
                            ch.topic,
                            sc.name if sc else "",
                            sc.encoding if sc else "",
                            ch.message_encoding,
                            record.log_time,
                            record.data,
                            ch.schema_id,
                            ch.id,
                        )
                    elif isinstance(record, DataEnd | Footer):
                        if isinstance(record, Footer):
                            self.complete = True
                if not self.complete:
                    self._fail("the file has no footer")
            except BadRecording as exc:
                if self.strict:
                    raise
                self._fail(str(exc))
            except EndOfFile:
                self._fail("the file ends in the middle of a record (cut off)")
            except struct.error:
                self._fail("the file ends in the middle of a record (cut off)")
            except (McapError, EOFError, ValueError, UnicodeDecodeError, IndexError, KeyError) as exc:
                self._fail(f"a damaged record ({type(exc).__name__}: {exc})")
        finally:
            stream.close()


class Decoder:
    """Decodes messages: JSON to dicts, protobuf (Foxglove schemas) and ROS 2 CDR to objects."""

    def __init__(self, reader: RecordingReader):
        self.reader = reader
        self._protobuf = ProtobufDecoderFactory()
        self._ros2 = Ros2DecoderFactory()
        self._cache: dict[int, Callable[[bytes], Any]] = {}

    def __call__(self, msg: RecordedMessage) -> Any:
        fn = self._cache.get(msg.channel_id)
        if fn is None:
            fn = self._cache[msg.channel_id] = self._make(msg)
        return fn(msg.data)

    def _make(self, msg: RecordedMessage) -> Callable[[bytes], Any]:
        if msg.message_encoding == "json":
            return json.loads
        schema = self.reader.schemas.get(msg.schema_id)
        for factory in (self._protobuf, self._ros2):
            fn = factory.decoder_for(msg.message_encoding, schema)
            if fn is not None:
                return fn
        raise BadRecording(
            f"no decoder for topic {msg.topic!r} "
            f"(message encoding {msg.message_encoding!r}, schema {msg.schema_name!r})"
        )


# --------------------------------------------------------------------------------------------
# Clouds and lines out of decoded messages

_ROS2_DTYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_FOX_DTYPES = {1: "u1", 2: "i1", 3: "u2", 4: "i2", 5: "u4", 6: "i4", 7: "f4", 8: "f8"}


def _xyz_from_packed(
    data: bytes, stride: int, offsets: dict[str, tuple[int, str]], count: int | None
) -> np.ndarray:
    for axis in "xyz":
        if axis not in offsets:
            raise BadRecording(f"the cloud has no {axis!r} field")
    if stride <= 0:
        raise BadRecording("the cloud's point stride is not positive")
    n = len(data) // stride if count is None else count
    if n * stride > len(data):
        raise BadRecording(f"the cloud declares {n} points of {stride} bytes but holds {len(data)} bytes")
    buf = np.frombuffer(data, dtype=np.uint8, count=n * stride).reshape(n, stride)
    out = np.empty((n, 3))
    for k, axis in enumerate("xyz"):
        off, dt = offsets[axis]
        size = np.dtype(dt).itemsize
        if off < 0 or off + size > stride:
            raise BadRecording(f"the cloud's {axis!r} field lies outside its point stride")
        out[:, k] = np.ascontiguousarray(buf[:, off : off + size]).view(dt).ravel()
    return out[np.isfinite(out).all(axis=1)]


def cloud_points(msg: RecordedMessage, decoded: Any) -> np.ndarray:
    """(M, 3) float64 metres from a decoded ``foxglove.PointCloud`` or ROS 2 ``PointCloud2``;
    non-finite points (the holes of an organized cloud) are dropped. The cloud's own pose (Foxglove)
    is not applied: our recordings write clouds in the world frame with an identity pose."""
    if msg.schema_name == POINT_CLOUD:
        offsets = {f.name: (f.offset, "<" + _FOX_DTYPES.get(f.type, "f4")) for f in decoded.fields}
        return _xyz_from_packed(bytes(decoded.data), int(decoded.point_stride), offsets, None)
    if msg.schema_name == ROS2_POINT_CLOUD:
        order = ">" if decoded.is_bigendian else "<"
        offsets = {
            f.name: (int(f.offset), order + _ROS2_DTYPES.get(int(f.datatype), "f4")) for f in decoded.fields
        }
        count = int(decoded.width) * int(decoded.height)
        return _xyz_from_packed(bytes(decoded.data), int(decoded.point_step), offsets, count)
    raise BadRecording(f"topic {msg.topic!r} holds {msg.schema_name!r}, not a point cloud")


def scene_lines(decoded: Any) -> list[np.ndarray]:
    """The line strips of a decoded ``foxglove.SceneUpdate``, each (K, 3) metres."""
    return [
        np.array([[p.x, p.y, p.z] for p in line.points], dtype=np.float64).reshape(-1, 3)
        for entity in decoded.entities
        for line in entity.lines
    ]


# --------------------------------------------------------------------------------------------
# Validation


@dataclass
class ChannelInfo:
    topic: str
    schema: str
    message_encoding: str
    messages: int = 0


@dataclass
class RecordingInfo:
    """What a strict read found in a complete, valid file."""

    messages: int
    channels: list[ChannelInfo]
    start_ns: int | None
    end_ns: int | None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)


def inspect_recording(
    source: Path | bytes,
    *,
    limits: Limits | None = None,
    check: Callable[[RecordedMessage, Any], None] | None = None,
) -> RecordingInfo:
    """Read ``source`` strictly and decode every message; ``check(msg, decoded)`` may refuse more
    by raising ``ValueError``. Raises :class:`BadRecording` naming the first problem."""
    reader = RecordingReader(source, strict=True, limits=limits)
    decode = Decoder(reader)
    per_channel: dict[int, ChannelInfo] = {}
    start = end = None
    try:
        for msg in reader.messages():
            try:
                decoded = decode(msg)
                if msg.schema_name in CLOUD_SCHEMAS:
                    cloud_points(msg, decoded)
                if check is not None:
                    check(msg, decoded)
            except BadRecording:
                raise
            except Exception as exc:  # a hostile payload may break any decoder in any way
                raise BadRecording(
                    f"a message on {msg.topic!r} does not decode: {type(exc).__name__}: {exc}"
                ) from None
            info = per_channel.get(msg.channel_id)
            if info is None:
                info = per_channel[msg.channel_id] = ChannelInfo(
                    msg.topic, msg.schema_name, msg.message_encoding
                )
            info.messages += 1
            start = msg.log_time if start is None else min(start, msg.log_time)
            end = msg.log_time if end is None else max(end, msg.log_time)
    except BadRecording:
        raise
    except RecursionError:
        raise BadRecording("the file nests too deeply to read") from None
    for ch in reader.channels.values():
        if ch.id not in per_channel:
            schema = reader.schemas.get(ch.schema_id)
            per_channel[ch.id] = ChannelInfo(ch.topic, schema.name if schema else "", ch.message_encoding)
    return RecordingInfo(reader.message_count, list(per_channel.values()), start, end, reader.metadata)
