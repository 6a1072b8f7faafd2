"""Recording a session (every frame, estimate and decision) to MCAP, and reading it back.

Topics of a session file (frame ``world``):

==============================  =========================  ===========================================
``/trackers/<id>/cloud``        ``foxglove.PointCloud``     each frame's cloud
``/trackers/<id>/rope``         ``foxglove.SceneUpdate``    the estimate as a line strip
``/trackers/<id>/estimate``     ``ropecpd.TrackerEstimate`` nodes, fit quality, timing
``/planner/decision``           ``ropecpd.PlannerDecision`` each plan
``/planner/left``, ``/right``   ``foxglove.PosesInFrame``   the warped waypoints of the chosen step
``/planner/grid``               ``foxglove.SceneUpdate``    the warped grid, when asked for
``/events/grasp``               ``ropecpd.GraspEvent``      gripper events
``/events/failure``             ``ropecpd.Failure``         failures found by the planner
``/events/step``, ``/recovery`` ``ropecpd.TaughtStep``...  steps and recoveries taught meanwhile
==============================  =========================  ===========================================

Crash safety: decisions and events are flushed (their chunk ends and is written) at once; frames
at most every ``flush_interval`` seconds. Whatever was flushed survives a SIGKILL: the file then
has no footer and reads back, with :func:`read_session`, up to its last complete chunk.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from . import messages
from .recordings import Decoder, McapFile, RecordingReader, cloud_points, now_ns


class SessionRecorder:
    """Writes one session file; safe to call from several threads."""

    def __init__(self, path: Path, *, flush_interval: float = 0.25, id: str | None = None):
        self.id = id or secrets.token_hex(6)
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.flush_interval = flush_interval
        self.started = time.time()
        self._file = McapFile(self.path)
        self._file.metadata(messages.METADATA, {"kind": "session", "format": messages.FORMAT, "id": self.id})
        self._lock = threading.Lock()
        self._last_flush = time.monotonic()
        self.frames = 0
        self.events = 0
        self.saved_frames = 0
        self.saved_events = 0
        self.open = True

    def _flush_locked(self) -> None:
        self._file.flush()
        self._last_flush = time.monotonic()
        self.saved_frames = self.frames
        self.saved_events = self.events

    def _check_open(self) -> None:
        if not self.open:
            raise RuntimeError(f"session {self.id} is closed")

    def frame(
        self,
        tracker: str,
        frame: int,
        cloud: np.ndarray,
        nodes: np.ndarray,
        fit: dict[str, Any],
        timing: dict[str, float],
    ) -> None:
        """Record one tracked frame: the (M, 3) cloud and the (N, 3) estimate, metres."""
        t = now_ns()
        record = messages.EstimateRecord(
            tracker=tracker,
            frame=frame,
            nodes=nodes.tolist(),
            fit=fit,
            timing=timing,
            cloud_points=len(cloud),
            time=t / 1e9,
        )
        with self._lock:
            self._check_open()
            self._file.cloud(f"/trackers/{tracker}/cloud", cloud, t)
            self._file.rope(f"/trackers/{tracker}/rope", nodes, t)
            messages.log(self._file, f"/trackers/{tracker}/estimate", record, t)
            self.frames += 1
            if time.monotonic() - self._last_flush >= self.flush_interval:
                self._flush_locked()

    def decision(
        self,
        record: messages.DecisionRecord,
        waypoints: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
        grid: list[np.ndarray] | None = None,
    ) -> None:
        """Record a planner decision, its warped waypoints per arm ((K, 3) positions, (K, 4)
        scalar-last quaternions) and the warped grid lines; flushed at once."""
        t = now_ns()
        with self._lock:
            self._check_open()
            messages.log(self._file, "/planner/decision", record, t)
            for arm, (positions, quats) in (waypoints or {}).items():
                if len(positions):
                    self._file.poses(f"/planner/{arm}", positions, quats, t)
            if grid:
                self._file.lines("/planner/grid", grid, t, entity="grid", thickness=0.003)
            self.events += 1
            self._flush_locked()

    def event(self, topic: str, record: messages.AppMessage) -> None:
        """Record an app message (grasp event, failure, taught step...) and flush at once."""
        t = now_ns()
        with self._lock:
            self._check_open()
            messages.log(self._file, topic, record, t)
            self.events += 1
            self._flush_locked()

    def flush(self) -> None:
        with self._lock:
            if self.open:
                self._flush_locked()

    def flush_stale(self, max_age: float) -> bool:
        """Flush when something recorded is unflushed and the last flush is older than
        ``max_age`` seconds (frames that stopped coming are written out all the same)."""
        with self._lock:
            pending = self.frames > self.saved_frames or self.events > self.saved_events
            if self.open and pending and time.monotonic() - self._last_flush >= max_age:
                self._flush_locked()
                return True
            return False

    def close(self) -> None:
        with self._lock:
            if self.open:
                self.open = False
                self._flush_locked()
                self._file.close()


class SessionRegistry:
    """Open sessions by id, at most ``limit`` at once, files under ``root``."""

    def __init__(self, root: Path, limit: int):
        self.root = root
        self.limit = limit
        self._sessions: dict[str, SessionRecorder] = {}
        self._lock = threading.Lock()

    def __len__(self) -> int:
        return len(self._sessions)

    def start(self, path: Path) -> SessionRecorder:
        with self._lock:
            if len(self._sessions) >= self.limit:
                raise RuntimeError(f"{self.limit} sessions are recording already: stop one first")
            if path.exists():
                raise FileExistsError(f"recording {path.name!r} exists already")
            rec = SessionRecorder(path)
            self._sessions[rec.id] = rec
            return rec

    def get(self, id: str) -> SessionRecorder:
        try:
            return self._sessions[id]
        except KeyError:
            raise KeyError(f"no open session {id!r}") from None

    def stop(self, id: str) -> SessionRecorder:
        with self._lock:
            rec = self._sessions.pop(id, None)
        if rec is None:
            raise KeyError(f"no open session {id!r}")
        rec.close()
        return rec

    def all(self) -> list[SessionRecorder]:
        return list(self._sessions.values())

    def close_all(self) -> None:
        with self._lock:
            recs, self._sessions = list(self._sessions.values()), {}
        for rec in recs:
            rec.close()


# --------------------------------------------------------------------------------------------
# Reading back


@dataclass(frozen=True)
class SessionFrame:
    time: float
    tracker: str
    frame: int
    nodes: np.ndarray  # (N, 3)
    fit: dict[str, Any]
    timing: dict[str, float]
    cloud: np.ndarray | None  # (M, 3), when read with clouds


@dataclass(frozen=True)
class SessionEvent:
    time: float
    topic: str
    kind: str  # the schema name without "ropecpd."
    data: dict[str, Any]


@dataclass
class SessionLog:
    frames: list[SessionFrame] = field(default_factory=list)
    events: list[SessionEvent] = field(default_factory=list)
    truncated: bool = False
    stop_reason: str | None = None


class SessionReader:
    """Reads a session file back: ``items()`` yields its frames and events in recorded order. A
    file cut off by a crash yields everything up to its last complete chunk; ``truncated`` and
    ``stop_reason`` then say so (once ``items()`` is exhausted)."""

    def __init__(self, path: Path | str):
        self.reader = RecordingReader(path)

    @property
    def truncated(self) -> bool:
        return self.reader.truncated

    @property
    def stop_reason(self) -> str | None:
        return self.reader.stop_reason

    def items(self, *, clouds: bool = False) -> Iterator[SessionFrame | SessionEvent]:
        decode = Decoder(self.reader)
        pending: dict[str, np.ndarray] = {}  # tracker -> cloud of the frame whose estimate comes next
        for msg in self.reader.messages():
            if msg.topic.startswith("/trackers/") and msg.topic.endswith("/cloud"):
                if clouds:
                    pending[msg.topic.split("/")[2]] = cloud_points(msg, decode(msg))
                continue
            if msg.message_encoding != "json" or not msg.schema_name.startswith("ropecpd."):
                continue
            record = messages.parse(msg.schema_name, decode(msg))
            if isinstance(record, messages.EstimateRecord):
                yield SessionFrame(
                    record.time,
                    record.tracker,
                    record.frame,
                    np.asarray(record.nodes, dtype=np.float64),
                    record.fit.model_dump(),
                    record.timing.model_dump(),
                    pending.pop(record.tracker, None),
                )
            elif record is not None:
                yield SessionEvent(
                    float(getattr(record, "time", msg.log_time / 1e9)),
                    msg.topic,
                    msg.schema_name.removeprefix("ropecpd."),
                    record.model_dump(mode="json"),
                )


def read_session(path: Path | str, *, clouds: bool = False) -> SessionLog:
    """A whole session file (see :class:`SessionReader`)."""
    reader = SessionReader(path)
    log = SessionLog()
    for item in reader.items(clouds=clouds):
        (log.frames if isinstance(item, SessionFrame) else log.events).append(item)
    log.truncated = reader.truncated
    log.stop_reason = reader.stop_reason
    return log


def replay_tracking(
    path: Path | str, tracker: Any, tracker_id: str | None = None
) -> Iterator[tuple[SessionFrame, np.ndarray]]:
    """Re-run ``tracker`` (a ``ropecpd.Tracker``) on the recorded clouds of one tracker of the
    session, starting from its first recorded estimate; yields (recorded frame, new estimate)."""
    started = False
    for item in SessionReader(path).items(clouds=True):
        if not isinstance(item, SessionFrame) or item.cloud is None:
            continue
        if tracker_id is None:
            tracker_id = item.tracker
        if item.tracker != tracker_id:
            continue
        if not started:
            tracker.reset(item.nodes)
            started = True
            yield item, item.nodes.copy()
            continue
        yield item, tracker.update(item.cloud)
