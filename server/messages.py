"""App messages stored in MCAP files, each with a JSON schema of our own (``ropecpd.*``).

The pydantic models below are both the writer's JSON schema and the loader's validation, so a
file the service wrote loads back exactly, and a file that does not match is refused with the
field at fault. Units as in ``server.models``: metres, world frame, rotation matrices world from
tool plus scalar-last quaternions, times in seconds since the epoch.
"""

from __future__ import annotations

from functools import cache
from typing import Any, ClassVar, Literal

from pydantic import BaseModel, ConfigDict, Field

from .models import FailureBase, Fit, Gripper, Name, Points, StepBase, Timing
from .topics import Publisher

FORMAT = "2"
"""Version of our files' content: "2" adds the syncs of two-arm steps; files of format "1" (no
syncs) load as they are."""
FORMATS = ("1", "2")
"""The formats this version reads."""
METADATA = "ropecpd"


class AppMessage(BaseModel):
    model_config = ConfigDict(extra="forbid")
    schema_name: ClassVar[str]


class TaskRecord(AppMessage):
    """A task's header: its name, threshold, the order of its steps, its goal shape and how its
    rope is tracked (``tracker``: a name of ``server.library.TRACKERS``; "default" when absent)."""

    schema_name: ClassVar[str] = "ropecpd.Task"
    name: Name
    threshold: float = Field(ge=0, le=1)
    steps: list[str]
    goal: Points | None = None
    tracker: Literal["default", "crossing", "plain"] = "default"
    format: Literal["1", "2"] = FORMAT


class TaughtStepRecord(StepBase, AppMessage):
    """A taught step (``server.models.StepBase``: X_s, each arm's waypoints, syncs) of a task."""

    model_config = ConfigDict(extra="forbid")
    schema_name: ClassVar[str] = "ropecpd.TaughtStep"
    task: Name


class RecoveryRecord(TaughtStepRecord):
    """A recovery demonstration: a taught step linked to the failure it answers."""

    schema_name: ClassVar[str] = "ropecpd.Recovery"
    failure: Name


class FailureRecord(FailureBase, AppMessage):
    """A state the planner could not match (``server.models.FailureBase``)."""

    model_config = ConfigDict(extra="forbid")
    schema_name: ClassVar[str] = "ropecpd.Failure"


class DecisionRecord(AppMessage):
    """One planner decision."""

    schema_name: ClassVar[str] = "ropecpd.PlannerDecision"
    task: str
    step: str
    kind: Literal["step", "recovery"]
    similarities: dict[str, float]
    similarity: float
    threshold: float
    needs_recovery: bool
    reason: str = ""
    failure: str | None = None
    time: float


class GraspRecord(AppMessage):
    """A gripper event during execution."""

    schema_name: ClassVar[str] = "ropecpd.GraspEvent"
    arm: Literal["left", "right"]
    waypoint: int = Field(ge=0)
    gripper: Gripper
    grasped: bool
    time: float


class EstimateRecord(AppMessage):
    """One tracker estimate (the cloud it came from is on the tracker's cloud topic)."""

    schema_name: ClassVar[str] = "ropecpd.TrackerEstimate"
    tracker: str
    frame: int
    nodes: Points
    fit: Fit
    timing: Timing
    cloud_points: int
    time: float


RECORDS: dict[str, type[AppMessage]] = {
    m.schema_name: m
    for m in (
        TaskRecord,
        TaughtStepRecord,
        RecoveryRecord,
        FailureRecord,
        DecisionRecord,
        GraspRecord,
        EstimateRecord,
    )
}


@cache
def json_schema(model: type[AppMessage]) -> dict[str, Any]:
    schema = model.model_json_schema()
    schema["title"] = model.schema_name
    return schema


def log(out: Publisher, topic: str, record: AppMessage, t_ns: int) -> None:
    """Write ``record`` on ``topic`` under its own JSON schema (pydantic's compact JSON)."""
    model = type(record)
    out.json(topic, model.schema_name, json_schema(model), record.model_dump_json().encode(), t_ns)


def parse(schema_name: str, payload: Any) -> AppMessage | None:
    """The app message for ``schema_name`` validated from a decoded JSON payload; None when the
    schema is not one of ours. Raises ``pydantic.ValidationError`` when it does not match."""
    model = RECORDS.get(schema_name)
    return None if model is None else model.model_validate(payload)
