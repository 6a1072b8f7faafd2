"""Offline tracking of a recording's clouds (``ropecpd track``).

Reads ``foxglove.PointCloud`` (our recordings) or ``sensor_msgs/msg/PointCloud2`` (ROS 2 bags,
decoded with mcap-ros2-support) from one topic, runs ``ropecpd.Tracker`` over them in order and
writes an MCAP with, per cloud, the cloud itself (``/cloud``), the tracked rope as a
``foxglove.SceneUpdate`` line strip (``/rope``) and the estimate as ``ropecpd.TrackerEstimate``
(``/rope/estimate``), at the input's log times. A recording cut off by a crash is tracked up to
its last complete chunk.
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


def _cloud_topics(path: Path) -> tuple[dict[str, str], dict[str, int] | None]:
    """Cloud topics -> schema name, and the message count of the summary when there is one."""
    from mcap.reader import make_reader

    topics: dict[str, str] = {}
    try:
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
    except Exception:  # no usable summary (cut off): scan instead
        summary = None
    if summary is not None:
        for ch in summary.channels.values():
            schema = summary.schemas.get(ch.schema_id)
            if schema is not None and schema.name in CLOUD_SCHEMAS:
                topics[ch.topic] = schema.name
        counts = None
        if summary.statistics is not None:
            per_channel = summary.statistics.channel_message_counts
            counts = {ch.topic: per_channel.get(cid, 0) for cid, ch in summary.channels.items()}
        return topics, counts
    reader = RecordingReader(path)
    for _ in reader.messages(topics=()):
        pass
    for ch in reader.channels.values():
        schema = reader.schemas.get(ch.schema_id)
        if schema is not None and schema.name in CLOUD_SCHEMAS:
            topics[ch.topic] = schema.name
    return topics, None


def track_file(
    path: Path,
    *,
    topic: str | None = None,
    output: Path | None = None,
    n_nodes: int = 50,
    progress: bool = True,
    tracker_options: dict | None = None,
) -> TrackReport:
    """Track the clouds of ``path`` and write the result; see the module docstring."""
    from tqdm import tqdm

    if not path.is_file():
        raise TrackError(f"no such file: {path}")
    try:
        topics, counts = _cloud_topics(path)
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

    tracker = ropecpd.Tracker(n_nodes=n_nodes, **(tracker_options or {}))
    report = TrackReport(path, output, topic, topics[topic])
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
    if reader.truncated:
        report.truncated = reader.stop_reason
    if report.tracked == 0:
        raise TrackError(f"no cloud of {topic} could be tracked ({report.clouds} read)", no_data=True)
    return report
