"""`GET /jobs/{id}`: a training job's status, stage and progress."""

from __future__ import annotations

from typing import Annotated

import anyio.to_thread
from fastapi import APIRouter, Path

from service.deps import StateDep
from service.jobs import JobInfo

router = APIRouter(tags=["jobs"])


@router.get("/jobs/{job_id}", response_model=JobInfo)
async def read_job(
    job_id: Annotated[str, Path(min_length=1, max_length=128)], state: StateDep
) -> JobInfo:
    """Status (queued|started|finished|failed), stage, progress 0..1, model id, error."""
    return await anyio.to_thread.run_sync(state.jobs.get, job_id)
