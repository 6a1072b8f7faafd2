"""The FastAPI application: ``create_app(settings)`` builds one service instance.

Run it with ``ropecpd serve`` (uvicorn), or mount it in the console process. OpenAPI at ``/docs``.
"""

from __future__ import annotations

import asyncio
from collections.abc import AsyncIterator
from contextlib import asynccontextmanager

import anyio
from fastapi import Depends, FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi_offline import FastAPIOffline

import ropecpd

from .convert import ApiError
from .library import LibraryError
from .models import Health
from .routes import recordings, sessions, tasks, trackers
from .security import BodyLimitMiddleware, ImagesHereMiddleware, NameError_, TokenMiddleware
from .service import Service, get_service
from .settings import Settings

DOC_PAGES = ("/docs", "/redoc")
"""The service's documentation pages (Swagger UI, ReDoc), served with their assets."""

FLUSH_EVERY = 0.5  # seconds: the most a recorded frame waits for the disk once frames stop

DESCRIPTION = """\
Rope tracking, task planning and recordings on nonrigid coherent point drift (Tang, Wang &
Tomizuka, RA-L 2018). World frame, metres, z up; rotations as 3x3 matrices (world from tool) and
scalar-last quaternions; times in seconds since the epoch.

Tracker frames also stream over a WebSocket, `WS /trackers/{id}/stream` (not listed below, as
OpenAPI has no WebSockets): send each cloud as a binary message of little-endian float32 x, y, z
(12 bytes per point) or as JSON text `{"points": [[x, y, z], ...]}`; each is answered with a
FrameOut as JSON text, or `{"error": ..., "frame": null}` when refused (the stream goes on).

When the service listens beyond 127.0.0.1 every route and WebSocket needs the token
(`Authorization: Bearer <ROPECPD_TOKEN>`, or `X-RopeCPD-Token`; WebSockets may pass `?token=`).
"""


def create_app(settings: Settings | None = None, service: Service | None = None) -> FastAPI:
    """A service application; ``service`` lets a host process (the console) share its state."""
    settings = settings or Settings.from_env()
    service = service or Service.start(settings)

    @asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        async def flush_sessions() -> None:  # frames that stopped coming still reach the disk
            while True:
                await asyncio.sleep(FLUSH_EVERY)
                for rec in service.sessions.all():
                    await anyio.to_thread.run_sync(rec.flush_stale, FLUSH_EVERY)

        flusher = asyncio.create_task(flush_sessions())
        try:
            yield
        finally:
            flusher.cancel()
            service.close()

    # /docs and /redoc with their Swagger UI and ReDoc assets served from the fastapi-offline
    # package, not from a CDN: they work on a cell's network with no way out
    app = FastAPIOffline(
        docs_url=DOC_PAGES[0],
        redoc_url=DOC_PAGES[1],
        title="RopeCPD",
        version=ropecpd.__version__,
        description=DESCRIPTION,
        lifespan=lifespan,
    )
    app.state.service = service
    app.state.settings = settings

    @app.exception_handler(ApiError)
    @app.exception_handler(LibraryError)
    async def api_error(request: Request, exc: ApiError | LibraryError) -> JSONResponse:
        return JSONResponse({"detail": exc.detail}, status_code=exc.status)

    @app.exception_handler(RequestValidationError)
    async def invalid_request(request: Request, exc: RequestValidationError) -> JSONResponse:
        # never echo the input back: it may hold NaN, which JSON cannot carry
        errors = [
            {
                "loc": [str(p) for p in e.get("loc", ())],
                "msg": str(e.get("msg", "")),
                "type": str(e.get("type", "")),
            }
            for e in exc.errors()[:20]
        ]
        summary = "; ".join(f"{'.'.join(e['loc'])}: {e['msg']}" for e in errors)
        return JSONResponse({"detail": summary, "errors": errors}, status_code=422)

    @app.exception_handler(NameError_)
    async def bad_name(request: Request, exc: NameError_) -> JSONResponse:
        return JSONResponse({"detail": str(exc)}, status_code=422)

    @app.get("/health", response_model=Health, tags=["service"])
    def health(service: Service = Depends(get_service)) -> Health:  # noqa: B008
        """Liveness, and what the service holds."""
        return Health(
            version=ropecpd.__version__,
            trackers=len(service.trackers),
            tasks=len(service.library.tasks),
            sessions=len(service.sessions),
            library_errors=service.library.errors,
        )

    for module in (trackers, tasks, recordings, sessions):
        app.include_router(module.router)

    app.add_middleware(BodyLimitMiddleware, limit=settings.max_body_bytes)
    app.add_middleware(ImagesHereMiddleware, paths=DOC_PAGES)
    if settings.token:
        app.add_middleware(TokenMiddleware, token=settings.token)  # outermost: before anything else
    return app
