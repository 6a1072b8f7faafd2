"""The task library: taught steps, failures and recoveries per task, one MCAP file per task.

A failure's recovery is one or more recovery scenarios, its moves, in the order they were taught
(``Failure.recoveries``). Each move is a scenario of its own (kind ``recovery``, linked to the
failure): its X_s is the rope as it lay just before that move (the failure's state for the
first), so that the planner, re-planning on the tracked rope after every move, picks the move that
fits the rope in front of it rather than replaying a whole demonstration warped from the failure.

A task lives in ``recordings/<task>.mcap`` (see ``recordings/README.md`` for its topics). The
library loads every such file at start and rewrites a task's file atomically (temporary file,
fsync, rename) on every change, before the change is acknowledged. Planning is
``ropecpd.Planner``'s; warping is ``ropecpd.warp_poses`` and ``ropecpd.warped_grid``; this module
only keeps the records and their files.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np

import ropecpd

from . import messages
from .convert import ARMS, model_of, quaternions, syncs_out, waypoints_out
from .recordings import (
    BadRecording,
    McapFile,
    RecordedMessage,
    RecordingReader,
    inspect_recording,
    write_atomic,
)
from .security import check_name
from .topics import GRID_COLOR

log = logging.getLogger(__name__)

Kind = Literal["step", "recovery"]
TRACKERS: dict[str, dict[str, object]] = {
    "default": {},
    "crossing": dict(ropecpd.tracker.CROSSING),
    "plain": dict(ropecpd.tracker.PLAIN),
}
"""Tracker settings a task may ask for, as ``ropecpd.Tracker`` keywords beside what the cell tells:
"default" (the tracker's own defaults, which follow the rope through its own crossings and keep
which strand is on top), "crossing" (the same, said outright: ``ropecpd.tracker.CROSSING``), or
"plain" (``ropecpd.tracker.PLAIN``: without the crossing handling, as the tracker was before it
became the default)."""
MAX_FAILURES = 1000


class LibraryError(Exception):
    """A request the library refuses: ``status`` is the HTTP status that fits."""

    def __init__(self, status: int, detail: str):
        super().__init__(detail)
        self.status = status
        self.detail = detail


def step_record(task: str, step: ropecpd.Scenario) -> messages.TaughtStepRecord:
    """The file's record of a taught step or recovery (``server.models.StepBase`` and its task)."""
    fields: dict[str, Any] = dict(
        task=task,
        name=step.name,
        index=step.index or 0,
        state=step.state.tolist(),
        waypoints=waypoints_out(step.trajectories),
        syncs=syncs_out(step.syncs),
        time=step.time or 0.0,
    )
    if step.kind == "recovery":
        return messages.RecoveryRecord(failure=step.failure, **fields)
    return messages.TaughtStepRecord(**fields)


def _scenario(rec: messages.TaughtStepRecord) -> ropecpd.Scenario:
    """The ``ropecpd.Scenario`` a file's record holds (``ValueError`` where it is not a valid one)."""
    trajectories = {}
    for arm in ARMS:
        wps = getattr(rec.waypoints, arm)
        if wps:
            trajectories[arm] = ropecpd.Trajectory(
                ropecpd.Waypoint(arm, w.position, w.rotation, w.gripper) for w in wps
            )
    recovery = isinstance(rec, messages.RecoveryRecord)
    return ropecpd.Scenario(
        name=rec.name,
        state=np.asarray(rec.state, dtype=np.float64).reshape(-1, 3),
        trajectories=trajectories,
        kind="recovery" if recovery else "step",
        index=rec.index,
        syncs=tuple(ropecpd.Sync(**y.model_dump()) for y in rec.syncs),
        failure=rec.failure if recovery else None,
        time=rec.time,
    )


@dataclass
class Failure:
    """A failure of a task and the names of its recovery moves, in the order they were taught."""

    id: str
    time: float
    state: np.ndarray  # (N, 3)
    cloud: np.ndarray | None  # (M, 3)
    similarities: dict[str, float]
    best_step: str
    best_similarity: float
    recoveries: list[str] = field(default_factory=list)  # its recovery moves' names, in order
    kind: str = "planning"  # or "execution": the chosen step did not run to its end
    detail: str = ""

    @property
    def recovery(self) -> str | None:
        """The first move of the failure's recovery (None: no recovery taught yet)."""
        return self.recoveries[0] if self.recoveries else None

    def fields(self, task: str) -> dict[str, Any]:
        """The fields of ``server.models.FailureBase`` (the file's record and the service's answer)."""
        return dict(
            id=self.id,
            task=task,
            time=self.time,
            state=self.state.tolist(),
            cloud=None if self.cloud is None else self.cloud.tolist(),
            similarities=self.similarities,
            best_step=self.best_step,
            best_similarity=self.best_similarity,
            kind=self.kind,
            detail=self.detail,
        )

    def record(self, task: str) -> messages.FailureRecord:
        return messages.FailureRecord(**self.fields(task))


@dataclass
class Plan:
    """A planner decision, the chosen scenario, and its trajectories warped onto the current state.

    trajectories: {arm: ropecpd.Trajectory} warped (eqs. 13-14), each grasp on the rope where the
    taught one held it (``ropecpd.Decision.trajectories``); syncs: the scenario's, which
    the warp keeps (it moves poses, not their order). grid: the warped grid's lines, if asked.
    """

    task: str
    step: str
    kind: Kind
    similarities: dict[str, float]
    similarity: float
    threshold: float
    needs_recovery: bool
    scenario: ropecpd.Scenario
    trajectories: dict[str, ropecpd.Trajectory]
    grid: list[np.ndarray] | None
    failure: str | None
    seconds: float
    reason: str = ""  # why a recovery is needed ("" when the step can run)
    crossed: bool = False  # a recovery is needed because the most similar step crosses otherwise
    expected: np.ndarray | None = field(default=None, repr=False)
    """(N, 3) where a taught step should leave the rope: the next step's start (the goal after
    the last step) carried through the registration that warped its trajectories
    (``ropecpd.Decision.expected``); None for a recovery, or a decision that needs one."""

    @property
    def syncs(self) -> tuple[ropecpd.Sync, ...]:
        return self.scenario.syncs

    def poses(self) -> dict[str, tuple[np.ndarray, np.ndarray]]:
        """{arm: ((K, 3) positions, (K, 4) scalar-last quaternions)} of the warped trajectories,
        as a session records them."""
        return {arm: (tr.positions, quaternions(tr.rotations)) for arm, tr in self.trajectories.items()}

    def record(self) -> messages.DecisionRecord:
        return model_of(messages.DecisionRecord, self, time=time.time())


@dataclass
class Task:
    """A task: its taught steps in order, its recoveries in the order they were taught (each a
    ``ropecpd.Scenario``), its failures by id, its goal shape and the tracker setting its rope is
    tracked with (``tracker``, a name of :data:`TRACKERS`: every state the planner matches, the
    goal included, is tracked so)."""

    name: str
    path: Path
    threshold: float
    steps: list[ropecpd.Scenario] = field(default_factory=list)
    recoveries: list[ropecpd.Scenario] = field(default_factory=list)
    failures: dict[str, Failure] = field(default_factory=dict)
    goal: np.ndarray | None = None
    tracker: str = "default"
    lock: threading.RLock = field(default_factory=threading.RLock, repr=False)
    _planner: ropecpd.Planner | None = field(default=None, repr=False)

    def scenarios(self) -> list[ropecpd.Scenario]:
        return self.steps + self.recoveries

    def find(self, name: str) -> ropecpd.Scenario | None:
        return next((s for s in self.scenarios() if s.name == name), None)

    def planner(self) -> ropecpd.Planner:
        """The task's planner over its scenarios (built on first use after a change)."""
        if self._planner is None:
            self._planner = ropecpd.Planner(self.scenarios(), threshold=self.threshold)
        return self._planner


def _reindexed(scenarios: list[ropecpd.Scenario]) -> list[ropecpd.Scenario]:
    """The scenarios with ``index`` their place in the list."""
    return [s if s.index == k else replace(s, index=k) for k, s in enumerate(scenarios)]


# --------------------------------------------------------------------------------------------
# Files


def _write_task(task: Task) -> None:
    """Write the task's file atomically: JSON app messages (what the library loads) plus the
    Foxglove views of the same data (rope states, waypoints, failure clouds)."""

    def fill(f: McapFile) -> None:
        f.metadata(messages.METADATA, {"kind": "task", "task": task.name, "format": messages.FORMAT})
        t0 = time.time_ns()
        header = messages.TaskRecord(
            name=task.name,
            threshold=task.threshold,
            steps=[s.name for s in task.steps],
            goal=None if task.goal is None else task.goal.tolist(),
            tracker=task.tracker,
        )
        messages.log(f, "/task", header, t0)
        if task.goal is not None:
            f.rope("/task/goal", task.goal, t0, entity="goal", color=(0.1, 0.8, 0.2, 1.0))
        for k, step in enumerate(task.scenarios()):
            t = t0 + (k + 1) * 1_000_000
            base = "/task/steps" if step.kind == "step" else "/task/recoveries"
            messages.log(f, base, step_record(task.name, step), t)
            f.rope(f"{base}/rope", step.state, t, entity=step.name)
            for arm, tr in step.trajectories.items():
                f.poses(f"{base}/{arm}", tr.positions, quaternions(tr.rotations), t)
        for k, failure in enumerate(task.failures.values()):
            t = t0 + (k + 1) * 1_000_000
            messages.log(f, "/task/failures", failure.record(task.name), t)
            f.rope("/task/failures/rope", failure.state, t, entity=failure.id, color=GRID_COLOR)
            if failure.cloud is not None:
                f.cloud("/task/failures/cloud", failure.cloud, t)

    write_atomic(task.path, fill)


def _task_from_records(path: Path, records: list[tuple[RecordedMessage, messages.AppMessage]]) -> Task:
    header = next((r for _, r in records if isinstance(r, messages.TaskRecord)), None)
    if header is None:
        raise BadRecording("no ropecpd.Task message on /task: not a task library file")
    task = Task(
        name=header.name,
        path=path,
        threshold=header.threshold,
        goal=None if header.goal is None else np.asarray(header.goal, dtype=np.float64),
        tracker=header.tracker,
    )
    names: set[str] = set()
    for _, rec in records:
        if isinstance(rec, messages.TaughtStepRecord):
            if rec.name in names:
                raise BadRecording(f"step {rec.name!r} appears twice")
            names.add(rec.name)
            try:
                step = _scenario(rec)
            except ValueError as exc:
                raise BadRecording(f"step {rec.name!r} is not a valid scenario: {exc}") from None
            (task.recoveries if step.kind == "recovery" else task.steps).append(step)
        elif isinstance(rec, messages.FailureRecord):
            task.failures[rec.id] = Failure(
                id=rec.id,
                time=rec.time,
                state=np.asarray(rec.state, dtype=np.float64).reshape(-1, 3),
                cloud=None if rec.cloud is None else np.asarray(rec.cloud, dtype=np.float64).reshape(-1, 3),
                similarities=rec.similarities,
                best_step=rec.best_step,
                best_similarity=rec.best_similarity,
                kind=rec.kind,
                detail=rec.detail,
            )
    missing = [n for n in header.steps if n not in names]
    if missing:
        raise BadRecording(f"the task lists steps with no record: {missing}")
    task.steps.sort(key=lambda s: s.index or 0)
    for r in task.recoveries:  # the file keeps the moves in the order they were taught
        if r.failure in task.failures:
            task.failures[r.failure].recoveries.append(r.name)
    n_nodes = {len(s.state) for s in task.scenarios()}
    if len(n_nodes) > 1:
        raise BadRecording(f"the task's steps have different node counts: {sorted(n_nodes)}")
    return task


def read_task(source: Path | bytes, path: Path | None = None) -> Task:
    """Load a task library file strictly; ``BadRecording`` says what is wrong with it."""
    records: list[tuple[RecordedMessage, messages.AppMessage]] = []

    def check(msg: RecordedMessage, decoded: Any) -> None:
        if msg.message_encoding == "json" and msg.schema_name.startswith("ropecpd."):
            try:
                rec = messages.parse(msg.schema_name, decoded)
            except ValueError as exc:
                raise BadRecording(
                    f"{msg.schema_name} on {msg.topic!r} does not match its schema: {exc}"
                ) from None
            if rec is not None:
                records.append((msg, rec))

    info = inspect_recording(source, check=check)
    meta = info.metadata.get(messages.METADATA, {})
    if meta.get("kind") != "task":
        raise BadRecording("the file's 'ropecpd' metadata does not say kind=task")
    fmt = meta.get("format", "1")
    if fmt not in messages.FORMATS:
        raise BadRecording(
            f"the file is of format {fmt!r}; this version reads formats {', '.join(messages.FORMATS)}"
        )
    return _task_from_records(path or Path(str(meta.get("task", "task")) + ".mcap"), records)


def file_kind(path: Path) -> str | None:
    """The ``kind`` our files carry in their 'ropecpd' metadata, read tolerantly; None if absent."""
    reader = RecordingReader(path)
    try:
        for _ in reader.messages(topics=()):
            pass
    except BadRecording:
        return None
    return reader.metadata.get(messages.METADATA, {}).get("kind")


# --------------------------------------------------------------------------------------------
# The library


class Library:
    """Tasks by name, loaded from ``root/*.mcap`` at start and saved there on every change."""

    def __init__(self, root: Path, *, threshold: float = 0.8, max_points: int = 100_000):
        self.root = Path(root)
        self.threshold = threshold
        self.max_points = max_points
        self.tasks: dict[str, Task] = {}
        self.errors: list[str] = []
        self._lock = threading.Lock()

    def load(self) -> Library:
        """Load every task file under ``root``; a file that does not load is listed in ``errors``."""
        self.root.mkdir(parents=True, exist_ok=True)
        for path in sorted(self.root.glob("*.mcap")):
            if file_kind(path) != "task":
                continue
            try:
                task = read_task(path, path)
                check_name(task.name, "task name")
            except (BadRecording, ValueError) as exc:
                self.errors.append(f"{path.name}: {exc}")
                log.warning("task file %s not loaded: %s", path, exc)
                continue
            if path.stem != task.name:
                self.errors.append(
                    f"{path.name}: holds task {task.name!r}; the file must be named {task.name}.mcap"
                )
                continue
            self.tasks[task.name] = task
        return self

    # ---- lookup

    def task(self, name: str) -> Task:
        task = self.tasks.get(name)
        if task is None:
            raise LibraryError(404, f"no task {name!r}")
        return task

    def _task_or_new(self, name: str) -> Task:
        check_name(name, "task name")
        with self._lock:
            task = self.tasks.get(name)
            if task is None:
                task = Task(name=name, path=self.root / f"{name}.mcap", threshold=self.threshold)
                self.tasks[name] = task
            return task

    @staticmethod
    def _check_nodes(task: Task, state: np.ndarray, what: str) -> None:
        existing = task.scenarios()
        if existing and len(existing[0].state) != len(state):
            raise LibraryError(
                422, f"{what} has {len(state)} nodes but the task's steps have {len(existing[0].state)}"
            )

    def _save(self, task: Task, undo: Callable[[], None]) -> None:
        try:
            _write_task(task)
        except BaseException:
            undo()
            raise

    # ---- changes (each saved before it returns)

    def import_task(self, name: str, source: Path, *, overwrite: bool = False) -> Task:
        """Join the task library file ``source`` (an upload, a file from another cell) to the
        library as task ``name``: read strictly, saved as ``root/<name>.mcap``, planning at once.
        An existing task of that name is replaced only with ``overwrite`` (409 otherwise)."""
        check_name(name, "task name")
        try:
            task = read_task(source, source)
        except BadRecording as exc:
            raise LibraryError(422, f"{source.name} is not a task library: {exc}") from None
        task.name = name
        task.path = self.root / f"{name}.mcap"
        task.threshold = self.threshold
        with self._lock:
            old = self.tasks.get(name)
            if old is not None and not overwrite:
                raise LibraryError(409, f"a task named {name!r} exists: pass overwrite=true to replace it")
            _write_task(task)  # atomic: the old file stays whole until the new one is complete
            self.tasks[name] = task
        return task

    def teach_step(
        self,
        task_name: str,
        name: str,
        state: np.ndarray,
        trajectories: Mapping[str, ropecpd.Trajectory],
        index: int | None = None,
        *,
        syncs: tuple[ropecpd.Sync, ...] = (),
    ) -> ropecpd.Scenario:
        """Add a taught step (index: its place, default last); saved before returning."""
        task = self._task_or_new(task_name)
        with task.lock:
            if task.find(name) is not None:
                raise LibraryError(409, f"task {task_name!r} has a step or recovery named {name!r} already")
            self._check_nodes(task, state, "state")
            step = self._new_scenario(name, state, trajectories, syncs, "step", None)
            before = list(task.steps)
            pos = len(task.steps) if index is None else min(index, len(task.steps))
            task.steps[:] = _reindexed([*before[:pos], step, *before[pos:]])
            old_planner, task._planner = task._planner, None

            def undo() -> None:
                task.steps[:] = before
                task._planner = old_planner
                if not task.scenarios() and not task.path.exists():  # a new task that never got saved
                    with self._lock:
                        self.tasks.pop(task.name, None)

            self._save(task, undo)
            return task.steps[pos]

    @staticmethod
    def _new_scenario(
        name: str,
        state: np.ndarray,
        trajectories: Mapping[str, ropecpd.Trajectory],
        syncs: tuple[ropecpd.Sync, ...],
        kind: Kind,
        failure: str | None,
    ) -> ropecpd.Scenario:
        try:
            return ropecpd.Scenario(
                name=name,
                state=state,
                trajectories=trajectories,
                kind=kind,
                index=0,
                syncs=syncs,
                failure=failure,
                time=time.time(),
            )
        except ValueError as exc:
            raise LibraryError(422, f"not a valid {kind}: {exc}") from None

    def set_tracker(self, task_name: str, tracker: str) -> Task:
        """Track the task's rope with the setting ``tracker`` (a name of :data:`TRACKERS`); a new
        task name makes the task (before its first step is taught, so that every state is
        tracked so)."""
        if tracker not in TRACKERS:
            raise LibraryError(422, f"unknown tracker setting {tracker!r}; known: {', '.join(TRACKERS)}")
        task = self._task_or_new(task_name)
        with task.lock:
            old, task.tracker = task.tracker, tracker
            self._save(task, lambda: setattr(task, "tracker", old))
            return task

    def set_goal(self, task_name: str, goal: np.ndarray) -> Task:
        task = self.task(task_name)
        with task.lock:
            self._check_nodes(task, goal, "goal")
            old, task.goal = task.goal, goal
            self._save(task, lambda: setattr(task, "goal", old))
            return task

    def plan(
        self,
        task_name: str,
        state: np.ndarray,
        *,
        cloud: np.ndarray | None = None,
        grid: tuple[np.ndarray, np.ndarray, float] | None = None,
        record_failure: bool = True,
        among: list[str] | None = None,
    ) -> Plan:
        """Choose a scenario for ``state`` (N, 3), warp its trajectories (and the grid's lines, for
        ``grid`` = (lower, upper, spacing)); a decision below the threshold is kept as a failure.
        among: choose only from these scenarios (``ropecpd.Planner.plan``; None: from all)."""
        task = self.task(task_name)
        with task.lock:
            if not task.scenarios():
                raise LibraryError(409, f"task {task_name!r} has no steps yet: teach one first")
            self._check_nodes(task, state, "state")
            if grid is not None:
                check_grid(*grid)
            t0 = time.perf_counter()
            try:
                planner = task.planner()
            except ValueError as exc:
                raise LibraryError(409, f"task {task_name!r} cannot be planned: {exc}") from None
            try:
                decision = planner.plan(state, among)
            except ValueError as exc:
                raise LibraryError(422, f"the planner refused the state: {exc}") from None
            chosen = decision.scenario
            warped = decision.trajectories()
            lines = None
            if grid is not None:
                lower, upper, spacing = grid
                lines = _grid_lines(decision.registration, lower, upper, spacing)
            similarities = {str(k): float(v) for k, v in decision.similarities.items()}
            best = similarities.get(chosen.name, max(similarities.values()))
            failure_id = None
            if decision.needs_recovery and record_failure:
                failure_id = self._add_failure(
                    task,
                    Failure(
                        id="",
                        time=time.time(),
                        state=state,
                        cloud=cloud,
                        similarities=similarities,
                        best_step=chosen.name,
                        best_similarity=best,
                        detail=decision.reason,
                    ),
                )
            expected = None
            if chosen.kind == "step" and not decision.needs_recovery:
                end = _end_of(task, chosen)
                expected = None if end is None else decision.expected(end)
            return Plan(
                task=task.name,
                step=chosen.name,
                kind=chosen.kind,  # type: ignore[arg-type]
                similarities=similarities,
                similarity=best,
                threshold=task.threshold,
                needs_recovery=bool(decision.needs_recovery),
                scenario=chosen,
                trajectories=warped,
                grid=lines,
                failure=failure_id,
                seconds=time.perf_counter() - t0,
                reason=decision.reason,
                crossed=bool(decision.needs_recovery and chosen.name in decision.crossed_otherwise),
                expected=expected,
            )

    def record_failure(self, task_name: str, failure: Failure) -> str:
        """Keep a failure found outside ``plan`` (a step whose execution failed; a state the
        operator chose to teach a recovery for from a preview). Its id is made here (``id`` is
        ignored); saved before returning; returns the id."""
        task = self.task(task_name)
        with task.lock:
            self._check_nodes(task, failure.state, "state")
            return self._add_failure(task, failure)

    def _add_failure(self, task: Task, failure: Failure) -> str:
        fid = f"f{time.strftime('%Y%m%d-%H%M%S')}-{secrets.token_hex(3)}"
        failure = replace(failure, id=fid, recoveries=[])
        dropped: list[tuple[str, Failure]] = []
        task.failures[fid] = failure
        while len(task.failures) > MAX_FAILURES:  # drop the oldest failures that have no recovery
            old = next((k for k, f in task.failures.items() if not f.recoveries and k != fid), None)
            if old is None:
                break
            dropped.append((old, task.failures.pop(old)))

        def undo() -> None:
            task.failures.pop(fid, None)
            for k, f in dropped:
                task.failures[k] = f

        self._save(task, undo)
        return fid

    def failures(self, task_name: str) -> list[Failure]:
        task = self.task(task_name)
        with task.lock:
            return list(task.failures.values())

    def failure(self, task_name: str, failure_id: str) -> Failure:
        task = self.task(task_name)
        failure = task.failures.get(failure_id)
        if failure is None:
            raise LibraryError(404, f"task {task_name!r} has no failure {failure_id!r}")
        return failure

    def delete_failure(self, task_name: str, failure_id: str, *, recoveries: bool = False) -> Failure:
        """Remove a failure from the task and its file. A failure with recovery moves is refused
        (409, naming them) unless ``recoveries``: then its moves go too (they leave planning).
        Saved before returning; returns the failure."""
        task = self.task(task_name)
        with task.lock:
            failure = self.failure(task_name, failure_id)
            if failure.recoveries and not recoveries:
                raise LibraryError(
                    409,
                    f"failure {failure_id!r} has recovery moves {failure.recoveries}: delete them first, "
                    "or delete the failure with its recoveries",
                )
            before_failures, before_recoveries = dict(task.failures), list(task.recoveries)
            old_planner = task._planner
            del task.failures[failure_id]
            gone = set(failure.recoveries)
            if gone:
                task.recoveries[:] = _reindexed([r for r in before_recoveries if r.name not in gone])
                task._planner = None

            def undo() -> None:
                task.failures.clear()
                task.failures.update(before_failures)
                task.recoveries[:] = before_recoveries
                task._planner = old_planner

            self._save(task, undo)
            return failure

    def teach_recovery(
        self,
        task_name: str,
        failure_id: str,
        trajectories: Mapping[str, ropecpd.Trajectory],
        *,
        name: str | None = None,
        state: np.ndarray | None = None,
        syncs: tuple[ropecpd.Sync, ...] = (),
    ) -> ropecpd.Scenario:
        """Add a recovery move for a failure: it joins the planner at once and is saved before
        returning. The first move starts from ``state`` (default: the failure's state); a further
        move (the failure has a recovery already) needs the ``state`` it starts from, the rope as
        the previous moves left it: from the failure's own state it would only repeat the first
        move's X_s (409). name: default ``recovery-<failure id>``, ``-<k>`` added for move k >= 2."""
        task = self.task(task_name)
        with task.lock:
            failure = self.failure(task_name, failure_id)
            if failure.recoveries and state is None:
                raise LibraryError(
                    409,
                    f"failure {failure_id!r} has a recovery already: {failure.recovery!r}; a further "
                    "move of it needs the state it starts from",
                )
            move = len(failure.recoveries) + 1
            name = name or (f"recovery-{failure_id}" + (f"-{move}" if move > 1 else ""))
            check_name(name, "recovery name")
            if task.find(name) is not None:
                raise LibraryError(409, f"task {task_name!r} has a step or recovery named {name!r} already")
            state = failure.state if state is None else state
            self._check_nodes(task, state, "state")
            step = self._new_scenario(name, state, trajectories, syncs, "recovery", failure_id)
            step = replace(step, index=len(task.recoveries))
            planner = task.planner()
            task.recoveries.append(step)
            failure.recoveries.append(name)

            def undo() -> None:
                task.recoveries.remove(step)
                failure.recoveries.remove(name)
                task._planner = None  # rebuilt without it on the next plan

            self._save(task, undo)
            planner.add(step)  # joins planning at once
            return step

    def recovery_moves(self, task_name: str, failure_id: str) -> list[ropecpd.Scenario]:
        """The moves of a failure's recovery, in the order they were taught (empty: none yet)."""
        task = self.task(task_name)
        with task.lock:
            failure = self.failure(task_name, failure_id)
            return [self.recovery(task_name, n) for n in failure.recoveries]

    def recovery(self, task_name: str, name: str) -> ropecpd.Scenario:
        """The recovery ``name`` of a task (404 if the task has none of that name)."""
        task = self.task(task_name)
        with task.lock:
            step = next((r for r in task.recoveries if r.name == name), None)
            if step is None:
                raise LibraryError(404, f"task {task_name!r} has no recovery {name!r}")
            return step

    def delete_recovery(self, task_name: str, name: str) -> ropecpd.Scenario:
        """Remove a recovery move from planning and from the task's file; its failure stays, with
        its other moves (without a recovery when it was the only one: one can be taught for it
        again). Saved before returning; returns the recovery."""
        task = self.task(task_name)
        with task.lock:
            step = self.recovery(task_name, name)
            before = list(task.recoveries)
            failure = task.failures.get(step.failure or "")
            moves = None if failure is None else list(failure.recoveries)
            old_planner = task._planner
            task.recoveries[:] = _reindexed([r for r in before if r is not step])
            if failure is not None:
                failure.recoveries.remove(step.name)
            task._planner = None  # rebuilt without it on the next plan

            def undo() -> None:
                task.recoveries[:] = before
                if failure is not None and moves is not None:
                    failure.recoveries[:] = moves
                task._planner = old_planner

            self._save(task, undo)
            return step

    def rename_recovery(self, task_name: str, name: str, new_name: str) -> ropecpd.Scenario:
        """Give a recovery move a new name (its failure points to it by the new name, and planning
        names it so). Saved before returning; returns the renamed recovery."""
        check_name(new_name, "recovery name")
        task = self.task(task_name)
        with task.lock:
            step = self.recovery(task_name, name)
            if new_name == name:
                return step
            if task.find(new_name) is not None:
                raise LibraryError(
                    409, f"task {task_name!r} has a step or recovery named {new_name!r} already"
                )
            failure = task.failures.get(step.failure or "")
            old_planner = task._planner
            at = task.recoveries.index(step)
            renamed = replace(step, name=new_name)

            def put(s: ropecpd.Scenario, old: str, to: str) -> None:
                task.recoveries[at] = s
                if failure is not None:
                    failure.recoveries[failure.recoveries.index(old)] = to

            put(renamed, name, new_name)
            task._planner = None  # the planner's scenario carries the name: rebuilt on the next plan

            def undo() -> None:
                put(step, new_name, name)
                task._planner = old_planner

            self._save(task, undo)
            return renamed


MAX_GRID_POINTS = 50_000


def check_grid(lower: np.ndarray, upper: np.ndarray, spacing: float) -> None:
    """Refuse a grid box that is empty or would have more than ``MAX_GRID_POINTS`` nodes."""
    if not (np.asarray(upper) >= np.asarray(lower)).all():
        raise LibraryError(422, f"grid.upper {list(upper)} must be >= grid.lower {list(lower)} on every axis")
    counts = np.floor((np.asarray(upper) - np.asarray(lower)) / spacing) + 1
    if float(np.prod(counts)) > MAX_GRID_POINTS:
        raise LibraryError(
            422,
            f"a grid of spacing {spacing} over that box has {int(np.prod(counts))} nodes, "
            f"above the limit of {MAX_GRID_POINTS}",
        )


def _end_of(task: Task, step: ropecpd.Scenario) -> np.ndarray | None:
    """The state a taught step's demonstration left the rope in: the next step's start, or the
    goal after the last step (None: a last step with no goal yet)."""
    names = [s.name for s in task.steps]
    k = names.index(step.name) if step.name in names else -1
    if k < 0:
        return None
    return task.steps[k + 1].state if k + 1 < len(task.steps) else task.goal


def _grid_lines(registration: Any, lower: np.ndarray, upper: np.ndarray, spacing: float) -> list[np.ndarray]:
    lines = ropecpd.warped_grid(registration, (lower, upper), spacing)
    return [np.asarray(line, dtype=np.float64).reshape(-1, 3) for line in lines]
