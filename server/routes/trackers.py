"""Trackers: create, send frames (JSON, raw float32, WebSocket stream), read, delete."""

from __future__ import annotations

import json
import logging
import time
from typing import Annotated, Any

import anyio
import numpy as np
from fastapi import APIRouter, Header, Path, Request, Response, WebSocket, WebSocketDisconnect
from fastapi.exceptions import RequestValidationError
from pydantic import ValidationError

from ..convert import ApiError, points, raw_points
from ..models import Fit, FrameIn, FrameOut, TrackerCreate, TrackerOut, TrackerParams
from ..service import Service, ServiceDep, ws_service
from ..trackers import LiveTracker, NotStarted, TrackerLimit, UnknownTracker
from . import errors

log = logging.getLogger(__name__)
router = APIRouter(prefix="/trackers", tags=["trackers"])
TrackerId = Annotated[str, Path(description="tracker id", max_length=64)]
ERRORS = errors(
    {
        404: "no such tracker",
        413: "too many points or too large a body",
        422: "malformed input (the detail names the problem)",
    }
)
RAW_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        "description": "points as little-endian float32 x, y, z, 12 bytes per point, metres",
    }
}


def _live(service: Service, id: str) -> LiveTracker:
    try:
        return service.trackers.get(id)
    except UnknownTracker as exc:
        raise ApiError(404, str(exc)) from None


def _out(live: LiveTracker) -> TrackerOut:
    nodes, fit, frames = live.snapshot()
    radius, camera = live.seen()
    return TrackerOut(
        id=live.id,
        n_nodes=live.n_nodes,
        frames=frames,
        nodes=None if nodes is None else nodes.tolist(),
        fit=Fit(**fit) if fit else None,
        params=TrackerParams(**{k: (list(v) if k == "camera" else v) for k, v in live.params.items()}),
        session=live.session,
        radius=radius,
        camera=None if camera is None else camera.tolist(),
    )


def track(service: Service, live: LiveTracker, cloud: np.ndarray, t_start: float) -> dict[str, Any]:
    """Run one frame, record it in the tracker's session and stream it live (when the service
    streams); the answer as plain JSON values."""
    try:
        up = live.update(cloud)
    except NotStarted as exc:
        raise ApiError(409, str(exc)) from None
    except ValueError as exc:
        raise ApiError(422, f"the frame was refused by the tracker: {exc}") from None
    timing = {"update_ms": up.update_ms, "total_ms": (time.perf_counter() - t_start) * 1e3}
    try:
        streams = service.streams(live.session)
    except KeyError:
        live.session = None  # the session was stopped: tracking goes on unrecorded
        streams = service.streams(None)
    for out in streams:
        try:
            out.frame(live.id, up.frame, cloud, up.nodes, up.fit, timing)
        except RuntimeError:  # closed meanwhile
            if out is not service.live:
                live.session = None
    return {
        "tracker": live.id,
        "frame": up.frame,
        "nodes": up.nodes.tolist(),
        "fit": up.fit,
        "timing": timing,
    }


INLINE_POINTS = 5000
"""Frames up to this many points are tracked on the event loop: at 50 nodes that takes a few
milliseconds, less than handing the frame to a worker thread and back costs under load. Larger
frames (and frames for a tracker busy in a worker) go to the thread pool, so a big cloud never
holds up the other clients."""


async def track_async(
    service: Service, live: LiveTracker, cloud: np.ndarray, t_start: float
) -> dict[str, Any]:
    if len(cloud) <= INLINE_POINTS and not live.lock.locked():
        return track(service, live, cloud, t_start)
    return await anyio.to_thread.run_sync(track, service, live, cloud, t_start)


@router.post("", status_code=201, response_model=TrackerOut, responses=ERRORS)
def create_tracker(body: TrackerCreate, service: ServiceDep) -> TrackerOut:
    """Create a tracker. With ``nodes`` it starts from them, with ``cloud`` it finds the rope in
    it; with neither, the first frame finds the rope."""
    limit = service.settings.max_points
    nodes = None if body.nodes is None else points("nodes", body.nodes, max_points=limit, rows=body.n_nodes)
    cloud = None if body.cloud is None else points("cloud", body.cloud, max_points=limit)
    if body.session is not None:
        try:
            service.sessions.get(body.session)
        except KeyError as exc:
            raise ApiError(404, str(exc.args[0])) from None
    params = body.params.model_dump(exclude_none=True)
    if "camera" in params:
        params["camera"] = tuple(params["camera"])
    try:
        live = service.trackers.create(body.n_nodes, params, body.session)
    except TrackerLimit as exc:
        raise ApiError(429, str(exc)) from None
    except (ValueError, TypeError) as exc:
        raise ApiError(422, f"tracker parameters refused: {exc}") from None
    try:
        if nodes is not None:
            live.reset(nodes)
        elif cloud is not None:
            live.initialize(cloud)
    except ValueError as exc:
        service.trackers.delete(live.id)
        raise ApiError(422, f"could not start the tracker: {exc}") from None
    return _out(live)


@router.get("", response_model=list[TrackerOut])
def list_trackers(service: ServiceDep) -> list[TrackerOut]:
    return [_out(t) for t in service.trackers.all()]


@router.get("/{id}", response_model=TrackerOut, responses=ERRORS)
def get_tracker(id: TrackerId, service: ServiceDep) -> TrackerOut:
    """The tracker's current nodes and the fit quality of its last frame."""
    return _out(_live(service, id))


@router.delete("/{id}", status_code=204, responses=ERRORS)
def delete_tracker(id: TrackerId, service: ServiceDep) -> Response:
    try:
        service.trackers.delete(id)
    except UnknownTracker as exc:
        raise ApiError(404, str(exc)) from None
    return Response(status_code=204)


JSON_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/json": {"schema": FrameIn.model_json_schema()}},
        "description": 'the cloud as JSON: {"points": [[x, y, z], ...]}, metres',
    }
}


@router.post("/{id}/frames", response_model=FrameOut, responses=ERRORS, openapi_extra=JSON_BODY)
async def post_frame(id: TrackerId, request: Request, service: ServiceDep) -> dict[str, Any]:
    """Track one cloud sent as JSON; answers the new nodes, fit quality and timing.

    The body is validated as ``FrameIn`` straight from its bytes (pydantic's JSON parser), which
    is several times cheaper than parsing it to Python objects first."""
    t0 = time.perf_counter()
    try:
        body = FrameIn.model_validate_json(await request.body())
    except ValidationError as exc:
        raise RequestValidationError([{**e, "loc": ("body", *e["loc"])} for e in exc.errors()]) from None
    live = _live(service, id)
    cloud = points("points", body.points, max_points=service.settings.max_points)
    return await track_async(service, live, cloud, t0)


async def _raw(id: str, count: int | None, request: Request, service: Service) -> dict[str, Any]:
    t0 = time.perf_counter()
    live = _live(service, id)
    body = await request.body()
    cloud = raw_points(body, count, max_points=service.settings.max_points)
    return await track_async(service, live, cloud, t0)


@router.post("/{id}/frames/raw", response_model=FrameOut, responses=ERRORS, openapi_extra=RAW_BODY)
async def post_raw_frame(
    id: TrackerId,
    request: Request,
    service: ServiceDep,
    x_points: Annotated[int | None, Header(ge=0, description="number of points in the body")] = None,
) -> dict[str, Any]:
    """Track one cloud sent as raw little-endian float32 (12 bytes per point); the point count
    is the ``X-Points`` header, or the body length / 12 without it."""
    return await _raw(id, x_points, request, service)


@router.post("/{id}/frames/raw/{count}", response_model=FrameOut, responses=ERRORS, openapi_extra=RAW_BODY)
async def post_raw_frame_counted(
    id: TrackerId,
    count: Annotated[int, Path(ge=0, description="number of points in the body")],
    request: Request,
    service: ServiceDep,
) -> dict[str, Any]:
    """As ``/frames/raw``, with the point count in the path."""
    return await _raw(id, count, request, service)


def _stream_frame(service: Service, message: dict[str, Any]) -> np.ndarray:
    limit = service.settings.max_points
    if message.get("bytes") is not None:
        return raw_points(message["bytes"], None, max_points=limit)
    text = message.get("text")
    if text is None:
        raise ApiError(422, "empty message")
    if len(text) > service.settings.max_body_bytes:
        raise ApiError(413, f"message of {len(text)} characters exceeds the limit")
    try:
        data = json.loads(text)
    except ValueError as exc:
        raise ApiError(422, f"a text frame must be JSON {{'points': [[x, y, z], ...]}}: {exc}") from None
    if not isinstance(data, dict) or "points" not in data:
        raise ApiError(422, "a text frame must be a JSON object with 'points'")
    try:
        arr = np.asarray(data["points"], dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ApiError(422, f"points must be a list of [x, y, z] numbers: {exc}") from None
    return points("points", arr, max_points=limit)


@router.websocket("/{id}/stream")
async def stream(websocket: WebSocket, id: str) -> None:
    """A stream of frames: send each cloud as a binary message (little-endian float32, 12 bytes
    per point) or as JSON text ``{"points": [[x, y, z], ...]}``; each is answered with a JSON
    FrameOut, or ``{"error": ..., "frame": null}`` when refused (the stream goes on). Closes with
    4404 for an unknown tracker."""
    service = ws_service(websocket)
    await websocket.accept()
    try:
        live = service.trackers.get(id)
    except UnknownTracker as exc:
        await websocket.close(code=4404, reason=str(exc))
        return
    try:
        while True:
            message = await websocket.receive()
            if message["type"] == "websocket.disconnect":
                return
            t0 = time.perf_counter()
            try:
                cloud = _stream_frame(service, message)
                answer = await track_async(service, live, cloud, t0)
            except ApiError as exc:
                answer = {"error": exc.detail, "frame": None}
            except Exception as exc:  # a bug on one frame must not end the stream
                log.exception("tracker %s failed on a streamed frame", id)
                answer = {
                    "error": f"internal error on this frame ({type(exc).__name__}); see the service log",
                    "frame": None,
                }
            await websocket.send_text(json.dumps(answer))
    except WebSocketDisconnect:
        return
