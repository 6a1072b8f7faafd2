"""Recording sessions: start, add grasp events, flush, stop."""

from __future__ import annotations

import time
from typing import Annotated

from fastapi import APIRouter, Path

from .. import messages
from ..convert import ApiError, model_of
from ..models import GraspIn, SessionIn, SessionOut
from ..security import NameError_, resolve_inside
from ..service import SESSIONS_DIR, Service, ServiceDep
from ..session import GRASP, SessionRecorder
from . import errors

router = APIRouter(prefix="/sessions", tags=["sessions"])
SessionId = Annotated[str, Path(description="session id", max_length=64)]
ERRORS = errors(
    {
        404: "no such open session",
        409: "a recording of that name exists",
        422: "malformed input",
        429: "too many sessions recording",
    }
)


def _out(service: Service, rec: SessionRecorder) -> SessionOut:
    recording = rec.path.resolve().relative_to(service.root.resolve()).as_posix()
    return model_of(SessionOut, rec, recording=recording)


def _get(service: Service, id: str) -> SessionRecorder:
    try:
        return service.sessions.get(id)
    except KeyError as exc:
        raise ApiError(404, str(exc.args[0])) from None


@router.post("", status_code=201, response_model=SessionOut, responses=ERRORS)
def start_session(body: SessionIn, service: ServiceDep) -> SessionOut:
    """Start recording into recordings/sessions/<name>.mcap. Trackers created with this session
    record every frame and estimate; plans with it record their decisions."""
    name = body.name or time.strftime("session-%Y%m%d-%H%M%S")
    if not name.endswith(".mcap"):
        name += ".mcap"
    try:
        path = resolve_inside(service.root, f"{SESSIONS_DIR}/{name}", "session name")
    except NameError_ as exc:
        raise ApiError(422, str(exc)) from None
    try:
        rec = service.sessions.start(path)
    except FileExistsError as exc:
        raise ApiError(409, str(exc)) from None
    except RuntimeError as exc:
        raise ApiError(429, str(exc)) from None
    return _out(service, rec)


@router.get("", response_model=list[SessionOut])
def list_sessions(service: ServiceDep) -> list[SessionOut]:
    return [_out(service, s) for s in service.sessions.all()]


@router.get("/{id}", response_model=SessionOut, responses=ERRORS)
def get_session(id: SessionId, service: ServiceDep) -> SessionOut:
    return _out(service, _get(service, id))


@router.post("/{id}/grasp", response_model=SessionOut, responses=ERRORS)
def grasp_event(id: SessionId, body: GraspIn, service: ServiceDep) -> SessionOut:
    """Record a gripper event (and stream it live, when the service streams); flushed to disk
    before answering."""
    rec = _get(service, id)
    record = messages.GraspRecord(
        arm=body.arm,
        waypoint=body.waypoint,
        gripper=body.gripper,
        grasped=body.grasped,
        time=time.time() if body.time is None else body.time,
    )
    try:
        rec.event(GRASP, record)
    except RuntimeError as exc:
        raise ApiError(404, str(exc)) from None
    if service.live is not None:
        service.live.event(GRASP, record)
    return _out(service, rec)


@router.post("/{id}/flush", response_model=SessionOut, responses=ERRORS)
def flush_session(id: SessionId, service: ServiceDep) -> SessionOut:
    """Write out everything recorded so far (it then survives a crash)."""
    rec = _get(service, id)
    rec.flush()
    return _out(service, rec)


@router.delete("/{id}", response_model=SessionOut, responses=ERRORS)
def stop_session(id: SessionId, service: ServiceDep) -> SessionOut:
    """Stop recording and finish the file (summary and footer)."""
    try:
        rec = service.sessions.stop(id)
    except KeyError as exc:
        raise ApiError(404, str(exc.args[0])) from None
    return _out(service, rec)
