"""Job functions, enqueued by import path (`"worker.jobs.train"`) with JSON string arguments.

A submission is one `train` job. When it has more rows than one chunk it fans out:

    train ──▶ label_chunk × N  (queue `<queue>-chunks`, any worker, results in the registry)
          └─▶ train_from_chunks (depends on all N; trains, evaluates, publishes)

and records the final job's id in its meta (`JobMeta.next_job_id`, the chunk jobs' ids in
`chunk_job_ids`), so whoever polls the submission can follow the work. Fan-out job ids are
derived from the parent's, so a retried parent enqueues nothing twice, and they inherit the
parent's timeout, TTLs and retry policy (`JobMeta.retries`, set by the enqueuer).

Core modules that import torch or pybullet (the pipeline, the registry, labeling) are imported
inside the functions: those run in the forked work horse, and RQ forks every horse from the
worker parent, which must not have initialised torch (fork + CUDA) and stays small.
"""

from __future__ import annotations

import contextlib
import json
import time
from typing import TYPE_CHECKING, Any

from rq import Queue, Retry, get_current_job
from rq.exceptions import DuplicateJobError
from rq.job import Job

from deepcollide_core.dataset import Dataset
from deepcollide_core.meshfiles import use_mesh_dir
from deepcollide_core.progress import STAGE_SPANS, JobMeta, Stage
from deepcollide_core.spec import TrainingRequest
from worker.settings import WorkerSettings, chunk_queue_name, is_gpu_queue

if TYPE_CHECKING:  # they import torch or pybullet, which stay out of the parent (see above)
    from deepcollide_core.labeling import ChunkSpec
    from deepcollide_core.registry import Registry


class MetaProgress:
    """A pipeline progress callback that writes `JobMeta.stage`/`progress` into the job's meta.

    Throttled to one Redis write per `interval_s`, except that a new stage is always written,
    so pollers see every stage (including "done") without training waiting on Redis per batch.
    """

    def __init__(self, job: Job, interval_s: float) -> None:
        self.job = job
        self.interval_s = interval_s
        self._stage: Stage | None = None
        self._written_at = float("-inf")

    def __call__(self, stage: Stage, fraction: float) -> None:
        now = time.monotonic()
        if stage == self._stage and now - self._written_at < self.interval_s:
            return
        self._stage, self._written_at = stage, now
        progress = round(min(max(fraction, 0.0), 1.0), 4)
        self.job.meta.update(JobMeta(stage=stage, progress=progress).to_meta())
        self.job.save_meta()


def _context() -> tuple[Job, WorkerSettings, Registry]:
    from deepcollide_core.registry import Registry

    job = get_current_job()
    if job is None:
        raise RuntimeError("worker.jobs functions run inside an RQ worker; call the pipeline")
    settings = WorkerSettings()
    registry = Registry(settings.registry)
    use_mesh_dir(registry.meshes_dir)  # the job's scene may name the registry's uploaded meshes
    return job, settings, registry


def train(request_json: str, chunk_size: int | None = None) -> str:
    """Train and publish the model of a request (JSON); returns its model id.

    `chunk_size` (configurations per labeling job) defaults to the worker's setting; a
    request with more rows (train + test) fans out and returns once the chunk jobs and the
    final training job are enqueued.
    """
    from deepcollide_core import labeling, pipeline

    job, settings, registry = _context()
    request = TrainingRequest.model_validate_json(request_json)
    size = chunk_size or settings.chunk_size
    plan = labeling.plan_chunks(request, size)  # chunks are whole blocks: maybe just one
    rows = request.dataset.train + request.dataset.test
    budgeted = request.dataset.budget is not None  # its rounds label in parallel themselves
    uploaded = request.dataset.source is not None  # labelled already: nothing to fan out
    fan_out = rows > size and len(plan) > 1 and not budgeted and not uploaded
    if fan_out and not registry.has_model(request.model_id):
        _fan_out(job, request, request_json, plan)
        return request.model_id
    return pipeline.run_training(
        request,
        registry,
        job_id=job.id,
        progress=MetaProgress(job, settings.progress_interval_s),
        device=settings.device,
    )


def _fan_out(job: Job, request: TrainingRequest, request_json: str, plan: list[ChunkSpec]) -> None:
    key = f"{request.model_id}-{job.id}"  # per submission: duplicates never share chunks
    chunk_ids = [f"{job.id}-chunk-{index}" for index in range(len(plan))]
    final_id = f"{job.id}-final"
    # Recorded before enqueueing: a poller that sees the ids always finds the jobs or their
    # parent still running.
    job.meta.update(
        JobMeta(
            stage="labeling",
            progress=0.0,
            chunk_job_ids=chunk_ids,
            next_job_id=final_id,
            labeling_span=STAGE_SPANS["labeling"],
        ).to_meta()
    )
    job.save_meta()
    queue = Queue(chunk_queue_name(job.origin), connection=job.connection)
    # The final job trains: back to the GPU queue when the submission came from there.
    final_queue = (
        Queue(job.origin, connection=job.connection) if is_gpu_queue(job.origin) else queue
    )
    options = _inherited_options(job)
    for index, (chunk, chunk_id) in enumerate(zip(plan, chunk_ids, strict=True)):
        with contextlib.suppress(DuplicateJobError):  # enqueued by an earlier attempt
            queue.enqueue(
                "worker.jobs.label_chunk",
                request_json,
                chunk.model_dump_json(),
                key,
                index,
                job_id=chunk_id,
                unique=True,
                meta=JobMeta(model_id=request.model_id).to_meta(),
                **options,
            )
    if not Job.exists(final_id, connection=job.connection):
        final_queue.enqueue(
            "worker.jobs.train_from_chunks",
            request_json,
            json.dumps([chunk.model_dump(mode="json") for chunk in plan]),
            key,
            job_id=final_id,
            depends_on=chunk_ids,
            meta=JobMeta(model_id=request.model_id, parent_job_id=job.id).to_meta(),
            **options,
        )


def _inherited_options(job: Job) -> dict[str, Any]:
    """The enqueue options of a fan-out job: the parent's timeout, TTLs and retry policy."""
    retries = JobMeta.of(job.meta).retries
    return {
        "job_timeout": job.timeout,
        "result_ttl": job.result_ttl,
        "failure_ttl": job.failure_ttl,
        "retry": Retry(max=retries, interval=job.retry_intervals or 0) if retries > 0 else None,
    }


def label_chunk(request_json: str, chunk_json: str, key: str, index: int) -> str:
    """Label one chunk of a request and store it as chunk `index` under `key`; returns
    `key/index`. Skips work already done (a stored chunk, or a model published meanwhile)."""
    from deepcollide_core import clearance, labeling

    _, _, registry = _context()
    request = TrainingRequest.model_validate_json(request_json)
    if not registry.has_chunk(key, index) and not registry.has_model(request.model_id):
        chunk = labeling.ChunkSpec.model_validate_json(chunk_json)
        labelled = labeling.label_chunk(request, chunk, clearance.world_factory(request))
        registry.put_chunk(key, index, labelled)
    return f"{key}/{index}"


def train_from_chunks(request_json: str, plan_json: str, key: str) -> str:
    """Merge the labelled chunks of `plan` (in plan order), train, publish, drop the chunks."""
    from deepcollide_core import labeling, pipeline

    job, settings, registry = _context()
    request = TrainingRequest.model_validate_json(request_json)
    if not registry.has_model(request.model_id):
        plan = [labeling.ChunkSpec.model_validate(chunk) for chunk in json.loads(plan_json)]
        splits: dict[str, None] = dict.fromkeys(chunk.split for chunk in plan)
        labelled = {
            split: Dataset.concatenate(
                [registry.get_chunk(key, i) for i, chunk in enumerate(plan) if chunk.split == split]
            )
            for split in splits
        }
        pipeline.run_training(
            request,
            registry,
            job_id=JobMeta.of(job.meta).parent_job_id or job.id,
            progress=MetaProgress(job, settings.progress_interval_s),
            labelled=labelled,
            device=settings.device,
        )
    registry.delete_chunks(key)
    return request.model_id
