"""Request and response models of the service; they are its OpenAPI schema.

Conventions in every model: world frame, metres, z up; ``rotation`` is a 3x3 matrix (world from
tool, row-major), ``quaternion`` a scalar-last ``[x, y, z, w]``; times are seconds since the epoch.
"""

from __future__ import annotations

from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

from .security import NAME_PATTERN

Finite = Annotated[float, Field(allow_inf_nan=False)]
Vec3 = Annotated[list[Finite], Field(min_length=3, max_length=3, description="[x, y, z] metres")]
Mat3 = Annotated[
    list[Vec3], Field(min_length=3, max_length=3, description="3x3 rotation matrix, world from tool")
]
Quat = Annotated[
    list[Finite], Field(min_length=4, max_length=4, description="scalar-last quaternion [x, y, z, w]")
]
Points = Annotated[list[Vec3], Field(description="(K, 3) points, metres, world frame")]
Name = Annotated[str, Field(pattern=NAME_PATTERN, description="a plain name: letters, digits, '.', '_', '-'")]
Arm = Literal["left", "right"]
Gripper = Literal["open", "closed"]


class Strict(BaseModel):
    model_config = ConfigDict(extra="forbid")


class FieldError(BaseModel):
    loc: list[str]
    msg: str
    type: str


class ErrorOut(BaseModel):
    detail: str = Field(description="what was wrong with the request")
    errors: list[FieldError] | None = Field(None, description="for malformed requests: each field at fault")


class Health(BaseModel):
    status: Literal["ok"] = "ok"
    version: str
    trackers: int
    tasks: int
    sessions: int
    library_errors: list[str] = Field(
        description="task files found at start that could not be loaded, with why"
    )


# --------------------------------------------------------------------------------------------
# Trackers


PosFloat = Annotated[float, Field(gt=0, allow_inf_nan=False)]


class TrackerParams(Strict):
    """Tracker settings (``ropecpd.TrackerConfig``); unset ones keep the tracker's defaults.

    CPD parameters keep the paper's meaning (Section III); ``beta`` is a fraction of the rope length.
    """

    beta: Annotated[float, Field(gt=0, le=100, allow_inf_nan=False)] | None = Field(
        None, description="kernel width of eq. (8), as a fraction of the rope length"
    )
    lam: Annotated[float, Field(gt=0, le=1e6, allow_inf_nan=False)] | None = Field(
        None, description="smoothness weight lambda"
    )
    mu: Annotated[float, Field(ge=0, lt=1, allow_inf_nan=False)] | None = Field(
        None, description="outlier weight"
    )
    gamma: Annotated[float, Field(ge=0, le=1e6, allow_inf_nan=False)] | None = Field(
        None, description="local-structure (LLE) weight; 0 is plain CPD"
    )
    max_iter: Annotated[int, Field(ge=1, le=1000)] | None = Field(
        None, description="EM iterations per frame at most"
    )
    tol: Annotated[float, Field(ge=0, le=1, allow_inf_nan=False)] | None = Field(
        None, description="stopping tolerance"
    )
    predict: Annotated[float, Field(ge=0, le=2, allow_inf_nan=False)] | None = Field(
        None, description="constant-velocity prediction factor; 0 is off"
    )
    inextensible: bool | None = Field(None, description="keep the rest spacing between nodes")
    radius: Annotated[float, Field(gt=0, le=1, allow_inf_nan=False)] | None = Field(
        None, description="rope radius, m"
    )
    camera: Vec3 | None = Field(
        None,
        description="camera centre in the clouds' frame, m: the nodes are placed on the rope's axis, "
        "not on the side the camera sees (the radius is read off the clouds unless given); left out, "
        "the tracker finds it from how the first clouds lie on the rope (give it where it is known)",
    )
    find_camera: bool | None = Field(
        None,
        description="without a camera, find it from how the first clouds lie on the rope (default true)",
    )
    reinitialize: bool | None = Field(None, description="find the rope again when the track is lost")


class TrackerCreate(Strict):
    n_nodes: Annotated[int, Field(ge=3, le=1000)] = Field(50, description="nodes along the rope")
    params: TrackerParams = Field(default_factory=TrackerParams)
    nodes: Points | None = Field(
        None, description="known initial nodes (n_nodes, 3): the tracker starts from them"
    )
    cloud: Points | None = Field(None, description="a first cloud (M, 3): the rope is found in it")
    session: str | None = Field(
        None, description="id of a recording session: every frame and estimate is recorded"
    )


class Fit(BaseModel):
    """How well the last estimate explains its cloud (``ropecpd.FitQuality``)."""

    sigma2: float | None = Field(None, description="final sigma^2, m^2 (None for a held frame)")
    explained: float | None = Field(
        None, description="share of the cloud's points explained by the rope (0-1)"
    )
    visible: float | None = Field(None, description="share of nodes that saw points (0-1)")
    iterations: int | None = Field(None, description="EM iterations run for this frame")
    points: int | None = Field(None, description="cloud points used")
    dropped: int | None = Field(None, description="non-finite rows dropped")
    stretch: float | None = Field(None, description="length of the EM result over the rest length")
    ok: bool = Field(True, description="the fit passed every check")
    lost: bool = Field(
        False, description="the tracker has lost the rope: the nodes are the last good estimate"
    )
    reason: str = Field("", description="why the fit is not ok")


class Timing(BaseModel):
    update_ms: float = Field(description="time spent in the tracker")
    total_ms: float = Field(description="time spent in the service for this request")


class TrackerOut(BaseModel):
    id: str
    n_nodes: int
    frames: int = Field(description="frames tracked so far")
    nodes: Points | None = Field(None, description="the current estimate, None before the first cloud")
    fit: Fit | None = None
    params: TrackerParams
    session: str | None = None
    radius: float | None = Field(
        None, description="the rope's radius, m: as told, or as read off the clouds (None: not yet)"
    )
    camera: Vec3 | None = Field(
        None,
        description="the camera centre in the clouds' frame, m: as told, or as found from the clouds "
        "(params.find_camera; None: not yet, or the clouds did not say)",
    )


class FrameIn(Strict):
    points: Points = Field(description="the cloud (M, 3)")


class FrameOut(BaseModel):
    tracker: str
    frame: int = Field(description="index of this frame, from 0")
    nodes: Points = Field(description="the new estimate (n_nodes, 3)")
    fit: Fit
    timing: Timing


class StreamError(BaseModel):
    """Sent on the WebSocket in place of a FrameOut when a frame is refused; the stream goes on."""

    error: str
    frame: int | None = None


# --------------------------------------------------------------------------------------------
# Task library


class WaypointIn(Strict):
    position: Vec3
    rotation: Mat3
    gripper: Gripper = Field(
        "open", description="gripper state once at this waypoint; a change is a gripper event"
    )


class WaypointOut(BaseModel):
    position: Vec3
    rotation: Mat3
    quaternion: Quat
    gripper: Gripper


class ArmWaypoints(Strict):
    left: list[WaypointIn] = Field(default_factory=list)
    right: list[WaypointIn] = Field(default_factory=list)


class ArmWaypointsOut(BaseModel):
    left: list[WaypointOut] = Field(default_factory=list)
    right: list[WaypointOut] = Field(default_factory=list)


class SyncModel(Strict):
    """Two arms in time: ``arm`` starts towards its waypoint ``waypoint`` only once ``after_arm``
    has reached its waypoint ``after_waypoint`` (and acted its gripper there). Indices count
    each arm's own waypoints from 0."""

    arm: Arm
    waypoint: Annotated[int, Field(ge=0)]
    after_arm: Arm
    after_waypoint: Annotated[int, Field(ge=0)]


class StepIn(Strict):
    name: Name = Field(description="unique in its task")
    index: Annotated[int, Field(ge=0, le=10_000)] | None = Field(
        None, description="position in the task; default: last"
    )
    state: Points = Field(description="the rope state X_s (N, 3) when teaching started")
    waypoints: ArmWaypoints
    syncs: list[SyncModel] = Field(default_factory=list, description="where one arm waits for the other")


class StepBase(BaseModel):
    """A taught step or recovery as it leaves the library (a ``ropecpd.Scenario``): the service's
    answer and, with its task, the record in the task's file."""

    name: Name
    index: int = Field(ge=0, description="place among the task's steps (or its recoveries)")
    state: Points = Field(description="the rope state X_s (N, 3) when teaching started")
    waypoints: ArmWaypointsOut
    syncs: list[SyncModel] = Field(default_factory=list, description="where one arm waits for the other")
    time: float = Field(description="when it was taught")


class StepOut(StepBase):
    kind: Literal["step", "recovery"]
    failure: str | None = Field(None, description="for a recovery: the failure it was taught for")


class StepSummary(BaseModel):
    name: str
    index: int
    kind: Literal["step", "recovery"]
    failure: str | None = None
    n_nodes: int
    waypoints: dict[str, int] = Field(description="waypoints per arm")


class TaskOut(BaseModel):
    name: str
    threshold: float
    steps: list[StepSummary]
    recoveries: list[StepSummary]
    failures: int
    open_failures: int = Field(description="failures without a recovery yet")
    goal: Points | None = None
    recording: str = Field(description="the library file, under recordings/")


class GoalIn(Strict):
    state: Points = Field(description="the rope shape the task should end in (N, 3)")


class GridIn(Strict):
    lower: Vec3 = Field(description="lower corner of the grid's box")
    upper: Vec3 = Field(description="upper corner of the grid's box")
    spacing: Annotated[float, Field(gt=0, le=10, allow_inf_nan=False)] = Field(
        description="line spacing, metres"
    )


class PlanIn(Strict):
    state: Points = Field(description="the current rope state X_t (N, 3)")
    cloud: Points | None = Field(None, description="the cloud it was estimated from, kept with a failure")
    grid: GridIn | None = Field(None, description="ask for the warped grid of this box")
    record_failure: bool = Field(True, description="record a failure when the planner asks for recovery")
    session: str | None = Field(None, description="record the decision in this session")


class PlanOut(BaseModel):
    task: str
    step: str = Field(description="the most similar scenario (a taught step or a recovery)")
    kind: Literal["step", "recovery"]
    similarities: dict[str, float] = Field(description="eta of every scenario, in [0, 1]")
    similarity: float = Field(description="eta of the chosen scenario")
    threshold: float
    needs_recovery: bool = Field(
        description="the best eta is below the threshold, or no scenario crosses the rope the way it "
        "does: do not act, teach a recovery"
    )
    reason: str = Field("", description="why a recovery is needed ('' when a scenario was chosen)")
    waypoints: ArmWaypointsOut = Field(
        description="the chosen scenario's waypoints warped onto the current state"
    )
    syncs: list[SyncModel] = Field(default_factory=list, description="the chosen scenario's syncs")
    grid: list[Points] | None = Field(None, description="the grid's lines pushed through the warp")
    failure: str | None = Field(None, description="id of the failure recorded for this plan")
    timing_ms: float


class FailureBase(BaseModel):
    """A failure of a task: a state the planner could not match (``planning``: its best
    similarity was below the threshold), or a step whose execution failed (``execution``: the cell
    refused it or an arm did not get there); the service's answer and the record in the task's
    file."""

    id: Name
    task: Name
    time: float
    state: Points = Field(description="the tracked rope (N, 3)")
    cloud: Points | None = Field(None, description="the cloud it was tracked in")
    similarities: dict[str, float]
    best_step: str
    best_similarity: float
    kind: Literal["planning", "execution"] = "planning"
    detail: str = Field("", description="what failed, for the operator")


class FailureOut(FailureBase):
    recovery: str | None = Field(None, description="name of the first move of the recovery taught for it")
    recoveries: list[str] = Field(
        default_factory=list, description="every move of its recovery, each a recovery scenario, in order"
    )


class RecoveryIn(Strict):
    name: Name | None = Field(None, description="default: recovery-<failure id>, -<k> added for move k >= 2")
    waypoints: ArmWaypoints
    syncs: list[SyncModel] = Field(default_factory=list, description="where one arm waits for the other")
    state: Points | None = Field(
        None,
        description="the rope when the move starts, its X_s; default: the failure's state. Needed for a "
        "further move of a failure that has a recovery already (the rope as the previous moves left it)",
    )


# --------------------------------------------------------------------------------------------
# Recordings and sessions


class RecordingOut(BaseModel):
    name: str = Field(description="path under recordings/, e.g. 'loop.mcap' or 'sessions/run1.mcap'")
    size: int
    modified: float
    kind: Literal["task", "session", "upload", "other"]


class ChannelOut(BaseModel):
    topic: str
    schema_name: str
    message_encoding: str
    messages: int


class UploadOut(BaseModel):
    name: str
    size: int
    messages: int
    channels: list[ChannelOut]
    kind: Literal["task", "session", "upload", "other"]


class SessionIn(Strict):
    name: Name | None = Field(None, description="file name under recordings/sessions/ (default: the time)")


class SessionOut(BaseModel):
    id: str
    recording: str
    started: float
    frames: int
    events: int
    saved_frames: int = Field(description="frames already flushed to disk: these survive a crash")
    saved_events: int
    open: bool


class GraspIn(Strict):
    arm: Arm
    waypoint: Annotated[int, Field(ge=0)]
    gripper: Gripper
    grasped: bool = Field(description="the gripper holds the rope after the event")
    time: Finite | None = None


class ReplayFrame(BaseModel):
    time: float
    tracker: str
    frame: int
    nodes: Points
    fit: Fit
    cloud_points: int
    cloud: Points | None = None


class ReplayEvent(BaseModel):
    time: float
    topic: str
    kind: str
    data: dict


class ReplayOut(BaseModel):
    recording: str
    truncated: bool = Field(
        description="the file was cut off (a crash); it is read to its last complete chunk"
    )
    frames: list[ReplayFrame]
    events: list[ReplayEvent]
    total_frames: int
