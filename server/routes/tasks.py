"""The task library: list tasks, teach steps, plan from a state, failures and recoveries."""

from __future__ import annotations

from typing import Annotated, Any

import numpy as np
from fastapi import APIRouter, Path, Query, Response
from pydantic import Field
from starlette.concurrency import run_in_threadpool

import ropecpd

from ..convert import ApiError, model_of, points, syncs, syncs_out, trajectories, waypoints_out
from ..library import Failure, Task
from ..models import (
    FailureOut,
    GoalIn,
    Name,
    PlanIn,
    PlanOut,
    RecoveryIn,
    StepIn,
    StepOut,
    StepSummary,
    Strict,
    TaskOut,
)
from ..security import NAME_PATTERN
from ..service import Service, ServiceDep
from ..session import FAILURE
from . import errors
from .recordings import existing_recording

router = APIRouter(prefix="/tasks", tags=["tasks"])
TaskName = Annotated[str, Path(description="task name", pattern=NAME_PATTERN)]
ERRORS = errors(
    {
        404: "no such task, step or failure",
        409: "conflicts with the library (name taken, no steps yet...)",
        413: "too many points or waypoints",
        422: "malformed input (the detail names the problem)",
    }
)


def _summary(step: ropecpd.Scenario) -> StepSummary:
    counts = step.waypoint_counts()
    waypoints = {arm: counts.get(arm, 0) for arm in ("left", "right")}
    return model_of(StepSummary, step, index=step.index or 0, waypoints=waypoints)


def _task_out(service: Service, task: Task) -> TaskOut:
    with task.lock:
        return TaskOut(
            name=task.name,
            threshold=task.threshold,
            steps=[_summary(s) for s in task.steps],
            recoveries=[_summary(s) for s in task.recoveries],
            failures=len(task.failures),
            open_failures=sum(not f.recoveries for f in task.failures.values()),
            goal=None if task.goal is None else task.goal.tolist(),
            recording=task.path.relative_to(service.root).as_posix(),
        )


def _step_out(step: ropecpd.Scenario) -> StepOut:
    return model_of(
        StepOut,
        step,
        index=step.index or 0,
        state=step.state.tolist(),
        waypoints=waypoints_out(step.trajectories),
        syncs=syncs_out(step.syncs),
        time=step.time or 0.0,
    )


def _taught(service: Service, body: StepIn | RecoveryIn) -> tuple[dict, tuple[ropecpd.Sync, ...]]:
    """The request's trajectories per arm and its syncs, checked."""
    trajs = trajectories(body.waypoints, max_waypoints=service.settings.max_waypoints)
    return trajs, syncs(body.syncs, trajs)


def _failure_out(task: str, f: Failure) -> FailureOut:
    return FailureOut(**f.fields(task), recovery=f.recovery, recoveries=list(f.recoveries))


def _state(service: Service, name: str, value: Any) -> np.ndarray:
    return points(name, value, max_points=service.settings.max_nodes, min_points=3)


@router.get("", response_model=list[TaskOut])
def list_tasks(service: ServiceDep) -> list[TaskOut]:
    """Every task of the library, its steps, recoveries and failure counts."""
    return [_task_out(service, t) for t in list(service.library.tasks.values())]


@router.get("/{task}", response_model=TaskOut, responses=ERRORS)
def get_task(task: TaskName, service: ServiceDep) -> TaskOut:
    return _task_out(service, service.library.task(task))


@router.post("/{task}/steps", status_code=201, response_model=StepOut, responses=ERRORS)
def teach_step(task: TaskName, body: StepIn, service: ServiceDep) -> StepOut:
    """Teach a step: the rope state when teaching started and each arm's waypoints (a gripper
    change at a waypoint is a gripper event). Creates the task if new; saved before answering."""
    state = _state(service, "state", body.state)
    trajs, synced = _taught(service, body)
    return _step_out(service.library.teach_step(task, body.name, state, trajs, body.index, syncs=synced))


@router.get("/{task}/steps/{step}", response_model=StepOut, responses=ERRORS)
def get_step(task: TaskName, step: Annotated[str, Path(max_length=100)], service: ServiceDep) -> StepOut:
    """A taught step or a recovery, whole."""
    found = service.library.task(task).find(step)
    if found is None:
        raise ApiError(404, f"task {task!r} has no step or recovery {step!r}")
    return _step_out(found)


@router.post("/{task}/import", status_code=201, response_model=TaskOut, responses=ERRORS)
def import_task(
    task: TaskName,
    service: ServiceDep,
    recording: Annotated[
        str,
        Query(description="a task library file under recordings/, e.g. uploads/cable.mcap", max_length=200),
    ],
    overwrite: Annotated[bool, Query(description="replace a task of the same name")] = False,
) -> TaskOut:
    """Join an uploaded (or copied-in) task library file to the library as task ``task``: it is
    read strictly, saved as recordings/<task>.mcap and planned with at once."""
    path = existing_recording(service, recording)
    return _task_out(service, service.library.import_task(task, path, overwrite=overwrite))


@router.put("/{task}/goal", response_model=TaskOut, responses=ERRORS)
def set_goal(task: TaskName, body: GoalIn, service: ServiceDep) -> TaskOut:
    """Set the rope shape the task should end in; saved before answering."""
    goal = _state(service, "state", body.state)
    return _task_out(service, service.library.set_goal(task, goal))


@router.post("/{task}/plan", response_model=PlanOut, responses=ERRORS)
async def plan(task: TaskName, body: PlanIn, service: ServiceDep) -> PlanOut:
    """Plan from the current rope state: the most similar scenario, every similarity,
    ``needs_recovery`` below the threshold (a failure is then recorded), the chosen scenario's
    waypoints warped onto the state and, when asked, the warped grid."""
    state = _state(service, "state", body.state)
    cloud = (
        None if body.cloud is None else points("cloud", body.cloud, max_points=service.settings.max_points)
    )
    grid = None
    if body.grid is not None:
        grid = (np.asarray(body.grid.lower), np.asarray(body.grid.upper), body.grid.spacing)
    if body.session is not None:
        try:
            service.sessions.get(body.session)
        except KeyError as exc:
            raise ApiError(404, str(exc.args[0])) from None
    result = await run_in_threadpool(
        service.library.plan, task, state, cloud=cloud, grid=grid, record_failure=body.record_failure
    )
    try:
        streams = service.streams(body.session)
    except KeyError:
        streams = service.streams(None)  # the session was stopped meanwhile; the plan stands
    failure = None if result.failure is None else service.library.failure(task, result.failure).record(task)
    for out in streams:
        try:
            out.decision(result.record(), result.poses(), result.grid)
            if failure is not None:
                out.event(FAILURE, failure)
        except RuntimeError:
            pass  # closed meanwhile; the plan stands
    return PlanOut(
        **result.record().model_dump(exclude={"time"}),
        waypoints=waypoints_out(result.trajectories),
        syncs=syncs_out(result.syncs),
        grid=None if result.grid is None else [line.tolist() for line in result.grid],
        timing_ms=result.seconds * 1e3,
    )


@router.get("/{task}/failures", response_model=list[FailureOut], responses=ERRORS)
def list_failures(task: TaskName, service: ServiceDep) -> list[FailureOut]:
    """States the planner could not match, oldest first, with the recovery taught for each."""
    return [_failure_out(task, f) for f in service.library.failures(task)]


@router.get("/{task}/failures/{failure}", response_model=FailureOut, responses=ERRORS)
def get_failure(
    task: TaskName, failure: Annotated[str, Path(max_length=100)], service: ServiceDep
) -> FailureOut:
    return _failure_out(task, service.library.failure(task, failure))


@router.delete("/{task}/failures/{failure}", status_code=204, responses=ERRORS)
def delete_failure(
    task: TaskName,
    failure: Annotated[str, Path(max_length=100)],
    service: ServiceDep,
    recoveries: Annotated[bool, Query(description="delete its recovery moves too")] = False,
) -> Response:
    """Remove a failure (a failure with recovery moves only with ``recoveries=true``, which
    removes them from planning too). Saved before answering."""
    service.library.delete_failure(task, failure, recoveries=recoveries)
    return Response(status_code=204)


@router.post("/{task}/failures/{failure}/recovery", status_code=201, response_model=StepOut, responses=ERRORS)
def teach_recovery(
    task: TaskName, failure: Annotated[str, Path(max_length=100)], body: RecoveryIn, service: ServiceDep
) -> StepOut:
    """Teach a recovery move for a failure (the first by default from the failure's state; a
    further one from the ``state`` the previous moves left the rope in, which it then needs): it
    joins planning at once, as a scenario of its own, and is saved before answering."""
    state = None if body.state is None else _state(service, "state", body.state)
    trajs, synced = _taught(service, body)
    step = service.library.teach_recovery(task, failure, trajs, name=body.name, state=state, syncs=synced)
    return _step_out(step)


class RecoveryRename(Strict):
    name: Name = Field(description="the recovery's new name")


RecoveryName = Annotated[str, Path(description="recovery name", max_length=100)]


@router.get("/{task}/recoveries/{recovery}", response_model=StepOut, responses=ERRORS)
def get_recovery(task: TaskName, recovery: RecoveryName, service: ServiceDep) -> StepOut:
    """A recovery, whole (its state, waypoints and the failure it answers)."""
    return _step_out(service.library.recovery(task, recovery))


@router.patch("/{task}/recoveries/{recovery}", response_model=StepOut, responses=ERRORS)
def rename_recovery(
    task: TaskName, recovery: RecoveryName, body: RecoveryRename, service: ServiceDep
) -> StepOut:
    """Rename a recovery; its failure and the planner use the new name. Saved before answering."""
    return _step_out(service.library.rename_recovery(task, recovery, body.name))


@router.delete("/{task}/recoveries/{recovery}", status_code=204, responses=ERRORS)
def delete_recovery(task: TaskName, recovery: RecoveryName, service: ServiceDep) -> Response:
    """Remove a recovery from planning and from the task; its failure stays, open again (a new
    recovery can be taught for it). Saved before answering."""
    service.library.delete_recovery(task, recovery)
    return Response(status_code=204)
