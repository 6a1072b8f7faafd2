"""A session's topics (every frame, estimate and decision; the cell's arms and camera where a cell
is at hand), written to a recording or streamed live, and read back.

Topics (geometry in the world frame, ``world`` unless the writer names another):

===============================  ===========================  =========================================
``/trackers/<id>/cloud``         ``foxglove.PointCloud``      each frame's cloud
``/trackers/<id>/rope``          ``foxglove.SceneUpdate``     the estimate as a line strip
``/trackers/<id>/estimate``      ``ropecpd.TrackerEstimate``  nodes, fit quality, timing
``/planner/decision``            ``ropecpd.PlannerDecision``  each plan
``/planner/left``, ``/right``    ``foxglove.PosesInFrame``    the warped waypoints of the chosen step
``/planner/grid``                ``foxglove.SceneUpdate``     the warped grid, when asked for
``/events/grasp``                ``ropecpd.GraspEvent``       gripper events
``/events/failure``              ``ropecpd.Failure``          failures found by the planner
``/events/step``, ``/recovery``  ``ropecpd.TaughtStep``...    steps and recoveries taught meanwhile
``/cell/tf``                     ``foxglove.FrameTransforms`` every arm link's frame (and the camera's)
``/cell/arms``                   ``foxglove.SceneUpdate``     the arms' meshes, each locked to its link
``/cell/camera/image``           ``foxglove.RawImage``        the camera's colour image (``rgb8``)
===============================  ===========================  =========================================

:class:`SessionStream` writes them to any ``server.topics.Publisher``: :class:`SessionRecorder`
to an MCAP file, ``server.live.LiveStream`` to the live WebSocket server, through the same code.

Crash safety of a recording: decisions and events are flushed (their chunk ends and is written)
at once; frames at most every ``flush_interval`` seconds. Whatever was flushed survives a SIGKILL:
the file then has no footer and reads back, with :func:`read_session`, up to its last complete
chunk.
"""

from __future__ import annotations

import secrets
import threading
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from . import messages
from .recordings import Decoder, McapFile, RecordingReader, cloud_points
from .topics import WORLD, Clock, Mesh, Publisher, Transform, now_ns

DECISION = "/planner/decision"
GRID = "/planner/grid"
GRASP = "/events/grasp"
FAILURE = "/events/failure"
STEP = "/events/step"
RECOVERY = "/events/recovery"
EVENTS = (GRASP, FAILURE, STEP, RECOVERY)
CELL_TF = "/cell/tf"
CELL_ARMS = "/cell/arms"
CAMERA_IMAGE = "/cell/camera/image"


def tracker_topic(tracker: str, kind: str) -> str:
    """``/trackers/<tracker>/<kind>``, kind ``cloud``, ``rope`` or ``estimate``."""
    return f"/trackers/{tracker}/{kind}"


def waypoints_topic(arm: str) -> str:
    """``/planner/<arm>``: the warped waypoints of the chosen step for that arm."""
    return f"/planner/{arm}"


class SessionStream:
    """Writes the session topics (module docstring) to ``out``; safe to call from several
    threads. Each call stamps its messages with ``out.clock()``.

    ``frames`` and ``events`` count what was written; :meth:`close` ends the stream (later calls
    raise ``RuntimeError``).
    """

    def __init__(self, out: Publisher, *, id: str | None = None):
        self.id = id or secrets.token_hex(6)
        self.out = out
        self.lock = threading.Lock()
        self.frames = 0
        self.events = 0
        self.open = True

    def _check_open(self) -> None:
        if not self.open:
            raise RuntimeError(f"session {self.id} is closed")

    def __enter__(self) -> SessionStream:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _written(self, t: int, *, urgent: bool) -> None:
        """Called under the lock after each write stamped ``t``; ``urgent`` for decisions and
        events."""

    def frame(
        self,
        tracker: str,
        frame: int,
        cloud: np.ndarray,
        nodes: np.ndarray,
        fit: dict[str, Any],
        timing: dict[str, float],
        colors: np.ndarray | None = None,
    ) -> None:
        """One tracked frame: the (M, 3) cloud (optional (M, 3) uint8 colours) and the (N, 3)
        estimate, metres (each topic only where it is listened to, :meth:`wants`)."""
        t = self.out.clock()
        topics = [tracker_topic(tracker, kind) for kind in ("cloud", "rope", "estimate")]
        with self.lock:
            self._check_open()
            wanted = [self.wants(topic) for topic in topics]
            if wanted[0]:
                self.out.cloud(topics[0], cloud, t, colors)
            if wanted[1]:
                self.out.rope(topics[1], nodes, t)
            if wanted[2]:
                record = messages.EstimateRecord(
                    tracker=tracker,
                    frame=frame,
                    nodes=np.asarray(nodes).tolist(),
                    fit=fit,
                    timing=timing,
                    cloud_points=len(cloud),
                    time=t / 1e9,
                )
                messages.log(self.out, topics[2], record, t)
            self.frames += 1
            self._written(t, urgent=False)

    def decision(
        self,
        record: messages.DecisionRecord,
        waypoints: dict[str, tuple[np.ndarray, np.ndarray]] | None = None,
        grid: list[np.ndarray] | None = None,
    ) -> None:
        """A planner decision, its warped waypoints per arm ((K, 3) positions, (K, 4) scalar-last
        quaternions) and the warped grid lines."""
        t = self.out.clock()
        with self.lock:
            self._check_open()
            messages.log(self.out, DECISION, record, t)
            for arm, (positions, quats) in (waypoints or {}).items():
                if len(positions):
                    self.out.poses(waypoints_topic(arm), positions, quats, t)
            if grid:
                self.out.lines(GRID, grid, t, entity="grid", thickness=0.003)
            self.events += 1
            self._written(t, urgent=True)

    def event(self, topic: str, record: messages.AppMessage) -> None:
        """An app message (grasp event, failure, taught step...) on one of :data:`EVENTS`."""
        t = self.out.clock()
        with self.lock:
            self._check_open()
            messages.log(self.out, topic, record, t)
            self.events += 1
            self._written(t, urgent=True)

    def cell(self, transforms: Sequence[Transform]) -> None:
        """The cell's frames now: each arm link in its parent, each arm's base and the camera in
        the world frame (``/cell/tf``)."""
        t = self.out.clock()
        with self.lock:
            self._check_open()
            self.out.transforms(CELL_TF, transforms, t)
            self._written(t, urgent=False)

    def arm_meshes(self, meshes: Sequence[Mesh]) -> None:
        """The arms' meshes, each in its link's frame (``/cell/arms``; once is enough for a
        recording, as they follow the frames of ``/cell/tf``)."""
        t = self.out.clock()
        with self.lock:
            self._check_open()
            self.out.meshes(CELL_ARMS, meshes, t)
            self._written(t, urgent=False)

    def image(self, rgb: npt.NDArray[np.uint8], camera_frame: str) -> None:
        """The camera's (H, W, 3) uint8 colour image, taken in frame ``camera_frame``."""
        t = self.out.clock()
        with self.lock:
            self._check_open()
            self.out.image(CAMERA_IMAGE, rgb, t, frame=camera_frame)
            self._written(t, urgent=False)

    def close(self) -> None:
        with self.lock:
            self.open = False

    def wants(self, topic: str) -> bool:
        """Whether writing ``topic`` reaches anyone now (a recording always listens; a live
        stream only to what a client subscribed to): costly messages ask first."""
        return self.out.subscribed(topic)


class SessionRecorder(SessionStream):
    """Writes one session file (the :class:`SessionStream` topics, to MCAP).

    frame: the world frame's name; clock: the recording's clock (``server.topics.Clock``, the
    wall clock by default)."""

    def __init__(
        self,
        path: Path,
        *,
        flush_interval: float = 0.25,
        id: str | None = None,
        frame: str = WORLD,
        clock: Clock = now_ns,
    ):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file = McapFile(self.path, frame=frame, clock=clock)
        super().__init__(self._file, id=id)
        self.flush_interval = flush_interval
        self.started = time.time()
        self._file.metadata(messages.METADATA, {"kind": "session", "format": messages.FORMAT, "id": self.id})
        self._last_flush = time.monotonic()
        self.saved_frames = 0
        self.saved_events = 0

    def _written(self, t: int, *, urgent: bool) -> None:
        if urgent or time.monotonic() - self._last_flush >= self.flush_interval:
            self._flush_locked()

    def _flush_locked(self) -> None:
        self._file.flush()
        self._last_flush = time.monotonic()
        self.saved_frames = self.frames
        self.saved_events = self.events

    def flush(self) -> None:
        with self.lock:
            if self.open:
                self._flush_locked()

    def flush_stale(self, max_age: float) -> bool:
        """Flush when something recorded is unflushed and the last flush is older than
        ``max_age`` seconds (frames that stopped coming are written out all the same)."""
        with self.lock:
            pending = self.frames > self.saved_frames or self.events > self.saved_events
            if self.open and pending and time.monotonic() - self._last_flush >= max_age:
                self._flush_locked()
                return True
            return False

    def close(self) -> None:
        with self.lock:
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
