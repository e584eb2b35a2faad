"""create_app: the FastAPI application around one loop process and its telemetry hub."""

from __future__ import annotations

import asyncio
import contextlib
from pathlib import Path

import math

from fastapi import FastAPI, Request
from fastapi.encoders import jsonable_encoder
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from fastapi.staticfiles import StaticFiles

from backend import __version__
from backend.api.auth import TokenTable
from backend.api.deps import Runtime
from backend.api.routes import commands, stream, system
from backend.api.stream import TelemetryHub
from backend.config import Settings
from backend.runtime.loop import LoopProcess

def _json_safe(value):
    """Replace NaN/Inf (which JSON cannot carry) by their text, recursively."""
    if isinstance(value, float) and not math.isfinite(value):
        return str(value)
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_json_safe(v) for v in value]
    return value


async def _validation_error(_: Request, exc: RequestValidationError) -> JSONResponse:
    # 422 with the reason, even when the rejected input was NaN or Inf.
    return JSONResponse({"detail": _json_safe(jsonable_encoder(exc.errors()))}, status_code=422)


DEFAULT_STATIC = Path(__file__).resolve().parents[2] / "static"


def create_app(settings: Settings) -> FastAPI:
    """The app starts the loop process in its lifespan and stops it (within ~2 s) at shutdown."""

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI):
        loop = LoopProcess(settings)
        await asyncio.get_running_loop().run_in_executor(None, loop.start)
        hub = TelemetryHub(loop.telemetry, frame_rate_hz=settings.api.frame_rate_hz,
                           bucket_samples=settings.api.bucket_samples)
        app.state.runtime = Runtime(
            settings=settings, loop=loop, hub=hub,
            tokens=TokenTable(operator_token=settings.api.operator_token,
                              supervisor_token=settings.api.supervisor_token),
        )
        pump = asyncio.create_task(hub.run(), name="telemetry-pump")
        try:
            yield
        finally:
            pump.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await pump
            app.state.runtime = None
            loop.stop()

    app = FastAPI(title="needle-console", version=__version__, lifespan=lifespan,
                  description="Coaxial needle insertion assistant: loop state, commands and telemetry stream.")
    app.state.runtime = None
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.include_router(system.router)
    app.include_router(commands.router)
    app.include_router(stream.router)
    static_dir = Path(settings.api.static_dir) if settings.api.static_dir else DEFAULT_STATIC
    if static_dir.is_dir():
        app.mount("/", StaticFiles(directory=static_dir, html=True), name="static")
    return app
