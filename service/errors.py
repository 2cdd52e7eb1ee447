"""Every error the service answers, mapped in one place; bodies are always `{"detail": ...}`.

`detail` is a string, or for 422 a list of `{"type", "loc", "msg"}` — the offending input is
never echoed (FastAPI's default handler echoes it, and a `NaN` input then fails to encode
and turns a client error into a 500).

| exception                                | status |
| ---------------------------------------- | ------ |
| RequestValidationError, InvalidInput     | 422    |
| NotFound                                 | 404    |
| ArtifactCorrupt, IncompatibleModel       | 409 (stored but not servable) |
| QueueUnavailable, BatcherFull/Closed     | 503 + Retry-After |
| TooManyJobs                              | 429 + Retry-After |
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse

from deepcollide_core.errors import ArtifactCorrupt, IncompatibleModel, InvalidInput, NotFound
from service.batcher import BatcherClosed, BatcherFull
from service.jobs import QueueUnavailable


class TooManyJobs(Exception):
    """The training queue holds its maximum of waiting jobs."""


def input_error(loc: Sequence[str | int], msg: str, kind: str = "invalid_input") -> Exception:
    """A 422 naming the field (`loc`) and the reason, shaped like pydantic's errors."""
    return RequestValidationError([{"type": kind, "loc": tuple(loc), "msg": msg}])


def _clean(error: dict[str, Any]) -> dict[str, Any]:
    return {
        "type": error.get("type"),
        "loc": list(error.get("loc", ())),
        "msg": error.get("msg"),
    }


def install_error_handlers(app: FastAPI, retry_after_s: int) -> None:
    """Register the mapping above on `app`."""
    retry = {"Retry-After": str(retry_after_s)}

    def reply(status: int, detail: Any, headers: dict[str, str] | None = None) -> JSONResponse:
        return JSONResponse({"detail": detail}, status_code=status, headers=headers)

    async def validation(_: Request, exc: Exception) -> JSONResponse:
        assert isinstance(exc, RequestValidationError)
        return reply(422, [_clean(error) for error in exc.errors()])

    async def invalid(_: Request, exc: Exception) -> JSONResponse:
        return reply(422, str(exc))

    async def not_found(_: Request, exc: Exception) -> JSONResponse:
        return reply(404, str(exc))

    async def unservable(_: Request, exc: Exception) -> JSONResponse:
        return reply(409, f"stored artifact cannot be served: {exc}")

    async def unavailable(_: Request, exc: Exception) -> JSONResponse:
        return reply(503, f"temporarily unavailable: {exc}", retry)

    async def too_many(_: Request, exc: Exception) -> JSONResponse:
        return reply(429, str(exc), retry)

    app.add_exception_handler(RequestValidationError, validation)
    app.add_exception_handler(InvalidInput, invalid)
    app.add_exception_handler(NotFound, not_found)
    app.add_exception_handler(ArtifactCorrupt, unservable)
    app.add_exception_handler(IncompatibleModel, unservable)
    for unavailable_error in (QueueUnavailable, BatcherFull, BatcherClosed):
        app.add_exception_handler(unavailable_error, unavailable)
    app.add_exception_handler(TooManyJobs, too_many)
