"""Recordings under recordings/: list, download, upload (validated), replay."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path as FsPath
from typing import Annotated, Literal

from fastapi import APIRouter, Path, Query, Request
from fastapi.responses import FileResponse
from starlette.concurrency import run_in_threadpool

from ..convert import ApiError
from ..library import read_task
from ..models import ChannelOut, Fit, RecordingOut, ReplayEvent, ReplayFrame, ReplayOut, UploadOut
from ..recordings import BadRecording, Limits, inspect_recording
from ..security import NameError_, check_name, resolve_inside
from ..service import SESSIONS_DIR, UPLOADS_DIR, Service, ServiceDep
from ..session import SessionFrame, SessionReader
from . import errors

router = APIRouter(prefix="/recordings", tags=["recordings"])
RecordingName = Annotated[
    str, Path(description="path under recordings/, e.g. 'sessions/run1.mcap'", max_length=210)
]
ERRORS = errors(
    {
        400: "a name that is not allowed",
        404: "no such recording",
        409: "a recording of that name exists",
        413: "the file is too large",
        422: "the file is refused: the detail says why",
    }
)
MCAP_BODY = {
    "requestBody": {
        "required": True,
        "content": {"application/octet-stream": {"schema": {"type": "string", "format": "binary"}}},
        "description": "an MCAP file",
    }
}


def _kind(service: Service, path: FsPath) -> Literal["task", "session", "upload", "other"]:
    rel = path.relative_to(service.root).parts
    if len(rel) == 2 and rel[0] == SESSIONS_DIR:
        return "session"
    if len(rel) == 2 and rel[0] == UPLOADS_DIR:
        return "upload"
    if len(rel) == 1 and any(t.path == path for t in service.library.tasks.values()):
        return "task"
    return "other"


def _resolve(service: Service, name: str) -> FsPath:
    try:
        path = resolve_inside(service.root, name, "recording name")
    except NameError_ as exc:
        raise ApiError(400, str(exc)) from None
    if path.suffix != ".mcap":
        raise ApiError(400, f"recording name {name!r} must end in .mcap")
    return path


def existing_recording(service: Service, name: str) -> FsPath:
    """The file of recording ``name`` under recordings/: 400 for a bad name or suffix, 404 when absent."""
    path = _resolve(service, name)
    if not path.is_file():
        raise ApiError(404, f"no recording {name!r}")
    return path


@router.get("", response_model=list[RecordingOut])
def list_recordings(service: ServiceDep) -> list[RecordingOut]:
    """Every .mcap under recordings/ (task files, sessions/, uploads/), newest first."""
    root = service.root.resolve()
    found = [*root.glob("*.mcap"), *root.glob(f"{SESSIONS_DIR}/*.mcap"), *root.glob(f"{UPLOADS_DIR}/*.mcap")]
    out = []
    for path in found:
        if path.name.startswith(".") or not path.is_file():
            continue
        st = path.stat()
        out.append(
            RecordingOut(
                name=path.relative_to(root).as_posix(),
                size=st.st_size,
                modified=st.st_mtime,
                kind=_kind(service, path),
            )
        )
    return sorted(out, key=lambda r: -r.modified)


@router.get("/{name:path}/replay", response_model=ReplayOut, responses=ERRORS)
def replay(
    name: RecordingName,
    service: ServiceDep,
    offset: Annotated[int, Query(ge=0, description="frames to skip")] = 0,
    limit: Annotated[int, Query(ge=1, le=10_000, description="frames to return at most")] = 1000,
    clouds: Annotated[bool, Query(description="include each frame's cloud")] = False,
) -> ReplayOut:
    """A session's frames (estimate, fit, optionally the cloud) and events (decisions, grasp
    events, failures) in recorded order. A recording cut off by a crash replays to its last chunk."""
    path = existing_recording(service, name)
    reader = SessionReader(path)
    frames: list[ReplayFrame] = []
    events: list[ReplayEvent] = []
    total = 0
    try:
        for item in reader.items(clouds=clouds):
            if isinstance(item, SessionFrame):
                if offset <= total < offset + limit:
                    frames.append(
                        ReplayFrame(
                            time=item.time,
                            tracker=item.tracker,
                            frame=item.frame,
                            nodes=item.nodes.tolist(),
                            fit=Fit(**item.fit),
                            cloud_points=int(item.fit.get("points") or 0)
                            if item.cloud is None
                            else len(item.cloud),
                            cloud=None if item.cloud is None else item.cloud.tolist(),
                        )
                    )
                total += 1
            else:
                events.append(ReplayEvent(time=item.time, topic=item.topic, kind=item.kind, data=item.data))
    except (BadRecording, ValueError) as exc:
        raise ApiError(422, f"{name!r} is not a readable session: {exc}") from None
    return ReplayOut(
        recording=name,
        truncated=reader.truncated,
        frames=frames,
        events=events[: 10 * limit],
        total_frames=total,
    )


@router.get(
    "/{name:path}",
    response_class=FileResponse,
    responses={200: {"content": {"application/octet-stream": {}}, "description": "the MCAP file"}, **ERRORS},
)
def download(name: RecordingName, service: ServiceDep) -> FileResponse:
    """The file itself (opens in Foxglove)."""
    path = existing_recording(service, name)
    return FileResponse(path, media_type="application/octet-stream", filename=path.name)


def _validate_and_store(service: Service, data: bytes, target: FsPath, overwrite: bool) -> UploadOut:
    limits = Limits(max_chunk_bytes=min(max(16 * len(data), 1 << 24), Limits.max_chunk_bytes))
    try:
        info = inspect_recording(data, limits=limits)
        kind = info.metadata.get("ropecpd", {}).get("kind")
        if kind == "task":
            read_task(data)  # a task file must load as a task
    except BadRecording as exc:
        raise ApiError(422, f"the file is refused: {exc}") from None
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        if not overwrite:
            try:
                os.link(tmp, target)  # atomic "create if absent"
            except FileExistsError:
                raise ApiError(
                    409, f"a recording named {target.name!r} exists: pass overwrite=true"
                ) from None
            os.unlink(tmp)
        else:
            os.replace(tmp, target)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return UploadOut(
        name=target.relative_to(service.root.resolve()).as_posix(),
        size=len(data),
        messages=info.messages,
        channels=[
            ChannelOut(
                topic=c.topic, schema_name=c.schema, message_encoding=c.message_encoding, messages=c.messages
            )
            for c in info.channels
        ],
        kind="upload",
    )


@router.post("/{name}", status_code=201, response_model=UploadOut, responses=ERRORS, openapi_extra=MCAP_BODY)
async def upload(
    name: Annotated[
        str, Path(description="file name, stored as uploads/<name>; must end in .mcap", max_length=100)
    ],
    request: Request,
    service: ServiceDep,
    overwrite: Annotated[bool, Query(description="replace an upload of the same name")] = False,
) -> UploadOut:
    """Upload an MCAP file into recordings/uploads/. It is read whole and every message decoded
    first: a broken, truncated or hostile file is refused with the reason."""
    try:
        check_name(name, "recording name")
    except NameError_ as exc:
        raise ApiError(400, str(exc)) from None
    if not name.endswith(".mcap"):
        raise ApiError(400, f"recording name {name!r} must end in .mcap")
    target = _resolve(service, f"{UPLOADS_DIR}/{name}")
    data = await request.body()
    if not data:
        raise ApiError(422, "the body is empty: send the MCAP file's bytes")
    return await run_in_threadpool(_validate_and_store, service, data, target, overwrite)
