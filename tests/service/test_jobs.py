"""Job backends: in-process (threads, the real pipeline) and RQ (real Redis db 7, real worker)."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import pytest
import torch
from redis import Redis
from rq import Queue
from rq.job import Job

from deepcollide_core.errors import NotFound
from deepcollide_core.registry import Registry
from deepcollide_core.spec import TrainingRequest
from service.jobs import (
    InProcessJobBackend,
    JobInfo,
    QueueUnavailable,
    RQJobBackend,
    wants_gpu,
)
from service.settings import JobPolicy
from tests.helpers import (
    WORKER_REDIS_URL,
    free_port,
    run_worker,
    tiny_request,
    unique_queue,
)

pytestmark = pytest.mark.timeout(300)

NO_RETRY = JobPolicy(retries=0)


def wait_until_done(backend: InProcessJobBackend, job_id: str, timeout_s: float) -> list[JobInfo]:
    seen = [backend.get(job_id)]
    deadline = time.monotonic() + timeout_s
    while seen[-1].status not in ("finished", "failed"):
        assert time.monotonic() < deadline, seen[-1]
        time.sleep(0.02)
        info = backend.get(job_id)
        if info != seen[-1]:
            seen.append(info)
    return seen


def test_in_process_backend_runs_the_pipeline(tmp_path: Path) -> None:
    backend = InProcessJobBackend(tmp_path, max_workers=1)
    request = tiny_request()
    try:
        job_id = backend.submit(request)
        history = wait_until_done(backend, job_id, timeout_s=120)
    finally:
        backend.close()
    final = history[-1]
    assert final == JobInfo(
        job_id=job_id, status="finished", stage="done", progress=1.0, model_id=request.model_id
    )
    assert history[0].model_id == request.model_id  # reserved at submission
    # A tiny job can pass a whole stage between two polls, so only check that what was seen
    # is the pipeline's stages, in order, with progress in between 0 and 1.
    stages = [info.stage for info in history if info.stage is not None]
    order = ["labeling", "training", "evaluating", "publishing", "done"]
    assert [order.index(stage) for stage in stages] == sorted(order.index(s) for s in stages)
    progress = [info.progress for info in history]
    assert progress == sorted(progress) and any(0 < p < 1 for p in progress)
    assert Registry(tmp_path).get_manifest(request.model_id).job_id == job_id
    assert backend.queued_count() == 0 and backend.ping()
    with pytest.raises(NotFound):
        backend.get("no-such-job")


def test_in_process_failure_is_a_failed_status(tmp_path: Path) -> None:
    backend = InProcessJobBackend(tmp_path)
    shutil.rmtree(tmp_path / "scenes")
    (tmp_path / "scenes").write_text("a file where the scenes directory should be")
    try:
        job_id = backend.submit(tiny_request())
        final = wait_until_done(backend, job_id, timeout_s=60)[-1]
    finally:
        backend.close()
    assert final.status == "failed"
    assert final.error is not None and final.error.startswith("NotADirectoryError")


def test_in_process_close_finishes_the_running_job_and_fails_the_queued(tmp_path: Path) -> None:
    backend = InProcessJobBackend(tmp_path, max_workers=1)
    running = backend.submit(tiny_request(seed=1))
    queued = backend.submit(tiny_request(seed=2))
    deadline = time.monotonic() + 60
    while backend.get(running).status == "queued":
        assert time.monotonic() < deadline
        time.sleep(0.01)
    assert backend.queued_count() == 1  # one worker thread: the second waits
    backend.close()
    assert backend.get(running).status == "finished"
    assert backend.get(queued).status == "failed"
    assert backend.get(queued).error == "canceled: the service shut down"


@pytest.mark.slow
def test_rq_backend_submit_worker_finished(worker_redis: Redis, tmp_path: Path) -> None:
    queue = unique_queue()
    backend = RQJobBackend(WORKER_REDIS_URL, queue, policy=NO_RETRY, registry_root=tmp_path)
    request = tiny_request()
    try:
        job_id = backend.submit(request)
        assert backend.ping() and backend.queued_count() == 1
        queued = backend.get(job_id)
        assert (queued.status, queued.model_id, queued.progress) == ("queued", request.model_id, 0)

        run_worker(tmp_path, queue, redis=WORKER_REDIS_URL)

        assert backend.queued_count() == 0
        assert backend.get(job_id) == JobInfo(
            job_id=job_id, status="finished", stage="done", progress=1.0, model_id=request.model_id
        )
        job = Job.fetch(job_id, connection=worker_redis)
        assert job.timeout == NO_RETRY.timeout_s and job.result_ttl == NO_RETRY.result_ttl_s
        # Redis forgetting the job (TTL, crash) does not make a published model look lost.
        job.delete()
        assert backend.get(job_id).status == "finished"
        for unknown in ("00000000-0000-0000-0000-000000000000", "../x", "a:b", "a.b", "é"):
            with pytest.raises(NotFound):
                backend.get(unknown)
    finally:
        backend.close()


@pytest.mark.slow
def test_rq_backend_follows_a_fan_out_to_its_final_job(worker_redis: Redis, tmp_path: Path) -> None:
    queue = unique_queue()
    backend = RQJobBackend(WORKER_REDIS_URL, queue, policy=NO_RETRY)
    request = tiny_request(train=1200, test=100, calibration=0)  # chunks: 2 train, 1 test
    small_chunks = {"DEEPCOLLIDE_CHUNK_SIZE": "1000"}
    try:
        job_id = backend.submit(request)
        run_worker(
            tmp_path, queue, "--max-jobs", "1", env=small_chunks, redis=WORKER_REDIS_URL
        )  # the parent fans out
        labeling = backend.get(job_id)
        assert (labeling.status, labeling.stage, labeling.progress) == ("started", "labeling", 0.0)
        assert backend.queued_count() == 0  # chunk jobs wait on their own queue

        run_worker(
            tmp_path, queue, "--max-jobs", "1", env=small_chunks, redis=WORKER_REDIS_URL
        )  # one chunk of three
        one_third = backend.get(job_id)
        assert one_third.status == "started" and 0.0 < one_third.progress < 0.5

        run_worker(tmp_path, queue, env=small_chunks, redis=WORKER_REDIS_URL)
        assert backend.get(job_id) == JobInfo(
            job_id=job_id, status="finished", stage="done", progress=1.0, model_id=request.model_id
        )
        assert Registry(tmp_path).has_model(request.model_id)
    finally:
        backend.close()


def test_rq_backend_reports_a_failed_job_with_its_error(
    worker_redis: Redis, tmp_path: Path
) -> None:
    queue = unique_queue()
    backend = RQJobBackend(WORKER_REDIS_URL, queue, policy=NO_RETRY)
    (tmp_path / "scenes").write_text("a file where the registry's scenes directory belongs")
    try:
        job_id = backend.submit(tiny_request())
        run_worker(tmp_path, queue, redis=WORKER_REDIS_URL)
        info = backend.get(job_id)
    finally:
        backend.close()
    assert info.status == "failed" and info.error is not None
    assert info.error.startswith("FileExistsError"), info.error


def test_rq_backend_maps_canceled_and_lost_jobs_to_failed(worker_redis: Redis) -> None:
    backend = RQJobBackend(WORKER_REDIS_URL, unique_queue(), policy=NO_RETRY)
    try:
        canceled = backend.submit(tiny_request())
        Job.fetch(canceled, connection=worker_redis).cancel()
        info = backend.get(canceled)
        assert info.status == "failed" and info.error == "job canceled without a result"

        lost = backend.submit(tiny_request(seed=3))
        Job.fetch(lost, connection=worker_redis).delete()  # as if Redis lost it in a crash
        info = backend.get(lost)
        assert info.status == "failed" and "no longer known" in (info.error or "")
    finally:
        backend.close()


def test_rq_backend_enqueues_the_job_policy(worker_redis: Redis) -> None:
    policy = JobPolicy(timeout_s=77, result_ttl_s=88, failure_ttl_s=99, retries=2,
                       retry_intervals_s=[3, 5])  # fmt: skip
    queue = unique_queue()
    backend = RQJobBackend(WORKER_REDIS_URL, queue, policy=policy)
    try:
        job = Job.fetch(backend.submit(tiny_request()), connection=worker_redis)
    finally:
        backend.close()
    assert (job.timeout, job.result_ttl, job.failure_ttl) == (77, 88, 99)
    assert (job.retries_left, job.retry_intervals) == (2, [3, 5])
    assert job.meta["retries"] == 2 and job.func_name == "worker.jobs.train"
    assert Queue(queue, connection=worker_redis).job_ids == [job.id]


def test_job_policy_reads_the_environment(monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DEEPCOLLIDE_JOB_TIMEOUT_S", "60")
    monkeypatch.setenv("DEEPCOLLIDE_JOB_RETRY_INTERVALS_S", "[1, 2]")
    policy = JobPolicy()
    assert (policy.timeout_s, policy.retry_intervals_s) == (60, [1, 2])


def test_redis_down_is_queue_unavailable_within_a_second() -> None:
    backend = RQJobBackend(f"redis://127.0.0.1:{free_port()}/0", "deepcollide")
    try:
        for call in (
            lambda: backend.submit(tiny_request()),
            lambda: backend.get("some-job"),
            backend.queued_count,
        ):
            started = time.perf_counter()
            with pytest.raises(QueueUnavailable):
                call()
            # refused at once: redis-py's default retries would take ~4 s
            assert time.perf_counter() - started < 2.0
        started = time.perf_counter()
        assert backend.ping() is False
        assert time.perf_counter() - started < 2.0
    finally:
        backend.close()


@pytest.mark.slow
def test_gpu_worthy_jobs_go_to_the_gpu_queue_and_only_gpu_workers_take_them(
    worker_redis: Redis, tmp_path: Path
) -> None:
    """Routing without a GPU: a network request with enough train rows lands on `<q>-gpu`;
    a CPU worker leaves it there; a worker with `DEEPCOLLIDE_DEVICE=auto` (a GPU worker that
    finds no GPU here) serves that queue and records the device it trained on."""
    queue = unique_queue()
    backend = RQJobBackend(WORKER_REDIS_URL, queue, policy=NO_RETRY, gpu_min_train_rows=200)
    worthy = tiny_request(seed=41)  # the paper's network, 200 train rows
    small = tiny_request(train=100, seed=42)
    try:
        ids = {name: backend.submit(r) for name, r in (("worthy", worthy), ("small", small))}
        origins = {name: Job.fetch(i, connection=worker_redis).origin for name, i in ids.items()}
        assert origins == {"worthy": f"{queue}-gpu", "small": queue}
        assert backend.queued_count() == 2
        assert backend.job_for_model(worthy.model_id) == backend.get(ids["worthy"])

        run_worker(tmp_path, queue, redis=WORKER_REDIS_URL)  # a CPU worker
        assert backend.get(ids["small"]).status == "finished"
        assert backend.get(ids["worthy"]).status == "queued"

        run_worker(tmp_path, queue, redis=WORKER_REDIS_URL, env={"DEEPCOLLIDE_DEVICE": "auto"})
        assert backend.get(ids["worthy"]).status == "finished"
        training = Registry(tmp_path).get_manifest(worthy.model_id).training
        assert training["device"] == ("cuda" if torch.cuda.is_available() else "cpu")
    finally:
        backend.close()


def test_wants_gpu_only_for_network_kinds_with_enough_rows() -> None:
    fastron = TrainingRequest.model_validate(
        tiny_request().model_dump() | {"model": {"kind": "fastron"}}
    )
    assert wants_gpu(tiny_request(), 200)
    assert not wants_gpu(tiny_request(), 201)
    assert not wants_gpu(tiny_request(), None)
    assert not wants_gpu(fastron, 10)
