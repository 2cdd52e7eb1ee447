"""`POST /sweeps` (queue a grid of trainings and their collect job), `GET /sweeps/{id}`.

The sweep's definition and job ids go to the registry, so any API replica can answer for it;
the table is read live from the published manifests (cells appear as they finish), and the
collect job stores the final table (JSON and CSV) beside the definition.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

import anyio.to_thread
from fastapi import APIRouter, Path
from pydantic import BaseModel

from deepcollide_core.errors import NotFound
from deepcollide_core.registry import SWEEP_ID
from deepcollide_core.sweep import SweepRequest, best_by_validation, collect, expand
from service.deps import ApiKeyDep, ReadKeyDep, ServiceState, StateDep
from service.errors import TooManyJobs, error_responses, input_error
from service.jobs import JobInfo, Status

router = APIRouter(tags=["sweeps"], dependencies=[ReadKeyDep], responses=error_responses(401))

SweepId = Annotated[str, Path(pattern=SWEEP_ID.pattern)]


class SweepCreated(BaseModel):
    sweep_id: str
    cells: int
    job_ids: list[str]
    """One per cell, in cell order, then the collect job's."""


class SweepOut(BaseModel):
    sweep_id: str
    status: Literal["queued", "started", "finished", "failed"]
    """finished: every cell published and the final table stored; failed: a job failed
    (or was lost) and will not be retried."""
    cells_total: int
    cells_done: int
    table: list[dict[str, Any]]
    """One row per published cell: its parameters, sizes and validation/test metrics."""
    best: list[dict[str, Any]]
    """Per scene × dataset group, the configuration with the best validation accuracy
    (mean over seeds) and its test metrics."""
    job_ids: list[str]
    error: str | None = None


@router.post(
    "/sweeps",
    status_code=202,
    response_model=SweepCreated,
    dependencies=[ApiKeyDep],
    responses=error_responses(401, 422, 429, 503),
)
async def create_sweep(sweep: SweepRequest, state: StateDep) -> SweepCreated:
    """Queue every cell (a cell already published finishes at once) and the collect job; a
    cell whose labelling could exceed `max_labelled_rows` makes the sweep a 422."""
    cells = await anyio.to_thread.run_sync(expand, sweep)
    cap = state.settings.max_labelled_rows
    rows = max((cell.dataset.labelled_rows_upper_bound() for cell in cells), key=lambda r: r.total)
    if rows.total > cap:
        raise input_error(
            ["body", "dataset"],
            f"PyBullet would label up to {rows.breakdown()} configurations for the largest "
            f"cell; this service labels at most {cap} per cell (DEEPCOLLIDE_MAX_LABELLED_ROWS)",
            "too_large",
        )
    async with state.admission:
        queued = await anyio.to_thread.run_sync(state.jobs.queued_count)
        if queued >= state.settings.max_queued_jobs:
            raise TooManyJobs(f"{queued} training jobs are already queued; retry later")
        job_ids = await anyio.to_thread.run_sync(state.jobs.submit_sweep, sweep)
    record = {
        "sweep_id": sweep.sweep_id,
        "request": sweep.model_dump(mode="json"),
        "job_ids": job_ids,
    }
    await anyio.to_thread.run_sync(state.registry.put_sweep, sweep.sweep_id, record)
    return SweepCreated(sweep_id=sweep.sweep_id, cells=len(cells), job_ids=job_ids)


def _job_infos(state: ServiceState, job_ids: list[str]) -> list[JobInfo | None]:
    infos: list[JobInfo | None] = []
    for job_id in job_ids:
        try:
            infos.append(state.jobs.get(job_id))
        except NotFound:  # expired, or issued by another process's in-memory backend
            infos.append(None)
    return infos


def _status(infos: list[JobInfo | None], complete: bool) -> tuple[Status, str | None]:
    if complete:
        return "finished", None
    failed = [info for info in infos if info is not None and info.status == "failed"]
    if failed:
        return "failed", f"job {failed[0].job_id}: {failed[0].error}"
    known = [info for info in infos if info is not None]
    if not known:
        return "failed", "the sweep's jobs are no longer known to the job backend"
    if any(info.status != "queued" for info in known):
        return "started", None
    return "queued", None


def _read(state: ServiceState, sweep_id: str) -> SweepOut:
    record = state.registry.get_sweep(sweep_id)
    sweep = SweepRequest.model_validate(record["request"])
    table = collect(sweep, state.registry)
    total = len(expand(sweep))
    results = record.get("results")
    complete = len(table) == total and results is not None and results["cells_done"] == total
    job_ids: list[str] = record.get("job_ids", [])
    status, error = _status(_job_infos(state, job_ids), complete)
    return SweepOut(
        sweep_id=sweep_id,
        status=status,
        cells_total=total,
        cells_done=len(table),
        table=table,
        best=best_by_validation(table),
        job_ids=job_ids,
        error=error,
    )


@router.get("/sweeps/{sweep_id}", response_model=SweepOut, responses=error_responses(404, 422))
async def read_sweep(sweep_id: SweepId, state: StateDep) -> SweepOut:
    """Progress, the table of finished cells and the validation-selected best per group."""
    return await anyio.to_thread.run_sync(_read, state, sweep_id)
