"""The job functions in real `python -m worker` processes on the test Redis (database 7):
training, the fan-out of a large request, progress in the job's meta."""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from redis import Redis
from rq import Queue
from rq.job import Job, JobStatus

from deepcollide_core.pipeline import run_training
from deepcollide_core.registry import Registry
from tests.helpers import WORKER_REDIS_URL, run_worker, tiny_request
from worker.jobs import MetaProgress, train
from worker.settings import chunk_queue_name

pytestmark = pytest.mark.timeout(300)


@pytest.mark.slow
def test_burst_worker_trains_and_its_parent_stays_torch_free(
    worker_queue: Queue, tmp_path: Path
) -> None:
    request = tiny_request()
    train = worker_queue.enqueue(
        "worker.jobs.train", request.model_dump_json(), meta={"model_id": request.model_id}
    )
    probe = worker_queue.enqueue("tests.worker.jobs.torch_in_worker_parent")

    run_worker(tmp_path, worker_queue.name, redis=WORKER_REDIS_URL)

    train.refresh()
    assert train.get_status() == JobStatus.FINISHED, train.latest_result()
    assert train.return_value() == request.model_id
    assert train.meta["model_id"] == request.model_id  # the worker's own saves keep our meta
    assert (train.meta["stage"], train.meta["progress"]) == ("done", 1.0)
    manifest = Registry(tmp_path).get_manifest(request.model_id)
    assert manifest.job_id == train.id
    # The probe ran after a training job in the same worker: its horse (a fresh fork of the
    # parent) still had no torch, so the parent never imported it.
    assert probe.refresh() is None and probe.return_value() is False


@pytest.mark.slow
def test_large_request_fans_out_and_trains_the_same_model(
    worker_queue: Queue, worker_redis: Redis, tmp_path: Path
) -> None:
    queue_name = worker_queue.name
    # chunks: train 0–1000, 1000–1200; test 0–100; calibration 0–800
    request = tiny_request(train=1200, test=100, calibration=800)
    parent = worker_queue.enqueue(
        "worker.jobs.train",
        request.model_dump_json(),
        1000,
        job_timeout=321,
        meta={"model_id": request.model_id, "retries": 2},
    )

    # The first job, the parent, fans out.
    run_worker(tmp_path, queue_name, "--max-jobs", "1", redis=WORKER_REDIS_URL)
    parent.refresh()
    assert parent.get_status() == JobStatus.FINISHED
    chunk_ids = parent.meta["chunk_job_ids"]
    final_id = parent.meta["next_job_id"]
    assert len(chunk_ids) == 4 and parent.meta["stage"] == "labeling"
    assert Queue(chunk_queue_name(queue_name), connection=worker_redis).count == 4
    final = Job.fetch(final_id, connection=worker_redis)
    assert final.get_status() == JobStatus.DEFERRED
    for job in [*Job.fetch_many(chunk_ids, connection=worker_redis), final]:
        assert job is not None and job.timeout == 321 and job.retries_left == 2

    run_worker(tmp_path, queue_name, redis=WORKER_REDIS_URL)
    final.refresh()
    assert final.get_status() == JobStatus.FINISHED, final.latest_result()
    assert final.return_value() == request.model_id
    assert (final.meta["stage"], final.meta["progress"]) == ("done", 1.0)
    registry = Registry(tmp_path)
    tensors, manifest = registry.load_model(request.model_id)
    assert manifest.job_id == parent.id
    assert manifest.sizes.test == 100
    assert manifest.sizes.train + manifest.sizes.validation == 1200
    assert not any(registry.chunks_dir.iterdir())  # chunks removed once the model is out

    # Labels from four chunk jobs, merged, give the very model of an unchunked run.
    reference = Registry(tmp_path / "reference")
    run_training(request, reference)
    expected, _ = reference.load_model(request.model_id)
    assert tensors.keys() == expected.keys()
    for name in expected:
        assert torch.equal(tensors[name], expected[name]), name


def test_meta_progress_writes_stage_changes_and_throttles_the_rest(
    worker_queue: Queue, worker_redis: Redis
) -> None:
    job = worker_queue.enqueue("worker.jobs.train", "{}")
    report = MetaProgress(job, interval_s=60.0)

    def stored() -> tuple[str, float]:
        fresh = Job.fetch(job.id, connection=worker_redis)
        return fresh.meta["stage"], fresh.meta["progress"]

    report("labeling", 0.1)
    assert stored() == ("labeling", 0.1)
    report("labeling", 0.2)  # same stage within the interval: not written
    assert stored() == ("labeling", 0.1)
    report("training", 1.5)  # new stage: written, clamped to 1
    assert stored() == ("training", 1.0)

    eager = MetaProgress(job, interval_s=0.0)
    eager("training", 0.5)
    eager("training", 0.6)
    assert stored() == ("training", 0.6)


def test_job_functions_refuse_to_run_outside_a_worker() -> None:
    with pytest.raises(RuntimeError, match="inside an RQ worker"):
        train(tiny_request().model_dump_json())
