"""Operations: `GET /metrics` (Prometheus), `GET /healthz` (alive), `GET /readyz` (can serve)."""

from __future__ import annotations

import os

import anyio.to_thread
from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST

from service.deps import StateDep
from service.schemas import Health, Readiness

router = APIRouter(tags=["ops"])


@router.get("/metrics", response_class=Response)
async def prometheus_metrics(state: StateDep) -> Response:
    """Prometheus text: request latency, queue wait, model compute, batch sizes, HTTP codes."""
    return Response(state.metrics.exposition(), media_type=CONTENT_TYPE_LATEST)


@router.get("/healthz", response_model=Health)
async def healthz() -> Health:
    """The process answers; says nothing about its dependencies."""
    return Health()


def _registry_readable(models_dir: str) -> bool:
    try:
        with os.scandir(models_dir) as entries:
            next(entries, None)
    except OSError:
        return False
    return True


@router.get("/readyz", response_model=Readiness, responses={503: {"model": Readiness}})
async def readyz(state: StateDep) -> Response:
    """Ready when the registry is readable, Redis answers (if configured) and the start-up
    warm-up of the newest models is done; 503 naming what fails otherwise."""
    checks = {
        "registry": await anyio.to_thread.run_sync(
            _registry_readable, str(state.registry.models_dir)
        ),
        "queue": await anyio.to_thread.run_sync(state.jobs.ping),
        "warm": state.warm.is_set(),
    }
    failing = [name for name, ok in checks.items() if not ok]
    if failing:
        body = Readiness(status="not ready", checks=checks, detail=f"failing: {', '.join(failing)}")
        return JSONResponse(body.model_dump(), status_code=503)
    return JSONResponse(Readiness(status="ready", checks=checks).model_dump(exclude_none=True))
