"""Worker faults with real processes: `python -m worker` on the shared Redis (database 13),
real training jobs submitted through the service's `RQJobBackend`, and real signals.

Whatever kills a job attempt — SIGKILL of the work horse, of the whole worker (parent,
scheduler and horse: a node dying), RQ's own timeout, a double SIGTERM — the job ends
retried or failed *with a reason*, and is never left in `started` once recovery ran.
"""

from __future__ import annotations

import contextlib
import os
import signal
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import psutil
import pytest
from redis import Redis
from rq.job import Job, JobStatus
from rq.registry import FailedJobRegistry, StartedJobRegistry

from deepcollide_core.registry import Registry
from deepcollide_core.spec import TrainingRequest
from service.jobs import JobInfo, RQJobBackend
from service.settings import JobPolicy
from tests.fault.processes import WorkerProcess, worker
from tests.helpers import flushed_database, redis_url, tiny_request, unique_queue

pytestmark = pytest.mark.timeout(120)

REDIS_URL = redis_url("fault")
SOAK = os.environ.get("DEEPCOLLIDE_SOAK") == "1"
RUNNING = ("labeling", "training", "evaluating")
"""Stages a job reports while it works: a kill during one of them is a kill mid-job."""


@pytest.fixture
def redis() -> Iterator[Redis]:
    with flushed_database(REDIS_URL) as client:
        yield client


def wait_for(condition: Callable[[], bool], timeout_s: float, what: str) -> float:
    """Poll `condition` every 10 ms; the seconds it took, or fail after `timeout_s`."""
    started = time.monotonic()
    while not condition():
        assert time.monotonic() - started < timeout_s, f"{what}: not within {timeout_s} s"
        time.sleep(0.01)
    return time.monotonic() - started


def long_training_request() -> TrainingRequest:
    """Seconds of training after the usual start-up: room for two signals. The paper recipe
    has no early stopping, so all 1 000 epochs would run (the test kills it long before)."""
    request = tiny_request(seed=46, train=2000)
    model = request.model.model_copy(update={"params": request.model.params.model_copy(
        update={"epochs": 1000, "recipe": "paper"})})  # fmt: skip
    return request.model_copy(update={"model": model})


class Harness:
    """One queue, one registry, one backend (the service's view) for one test."""

    def __init__(self, redis: Redis, tmp_path: Path, policy: JobPolicy) -> None:
        self.redis = redis
        self.queue = unique_queue()
        self.registry_root = tmp_path / "registry"
        self.logs = tmp_path / "logs"
        self.backend = RQJobBackend(
            REDIS_URL, self.queue, policy=policy, registry_root=self.registry_root
        )

    def worker(self, **env: str) -> contextlib.AbstractContextManager[WorkerProcess]:
        return worker(REDIS_URL, self.queue, self.registry_root, self.logs, env)

    def status(self, job_id: str) -> JobStatus | None:
        return Job.fetch(job_id, connection=self.redis).get_status()

    def stage(self, job_id: str) -> str | None:
        stage: str | None = Job.fetch(job_id, connection=self.redis).meta.get("stage")
        return stage

    def wait_mid_job(self, job_id: str, running: WorkerProcess, timeout_s: float = 90.0) -> int:
        """Wait until `running`'s horse works on the job; its pid. A re-run attempt starts with
        the stage its predecessor left in the meta, so only a new stage counts."""
        stale = self.stage(job_id)
        horse = running.wait_for_horse(timeout_s)
        wait_for(
            lambda: self.stage(job_id) in RUNNING and self.stage(job_id) != stale,
            timeout_s,
            "job reached a working stage",
        )
        return horse

    def info(self, job_id: str) -> JobInfo:
        return self.backend.get(job_id)

    def started_ids(self) -> list[str]:
        return StartedJobRegistry(self.queue, connection=self.redis).get_job_ids()

    def recover_abandoned(self) -> None:
        """What a live worker's maintenance does once a dead worker's entry expired (after
        `job_monitoring_interval` + 60 s): time simulated with a future cut-off."""
        registry = StartedJobRegistry(self.queue, connection=self.redis)
        registry.cleanup(timestamp=time.time() + 10_000)


@pytest.mark.slow
def test_horse_killed_with_a_retry_left_runs_again_and_finishes(
    redis: Redis, tmp_path: Path
) -> None:
    harness = Harness(redis, tmp_path, JobPolicy(retries=1, retry_intervals_s=[0]))
    request = tiny_request(seed=41)
    job_id = harness.backend.submit(request)
    with harness.worker() as running:
        horse = harness.wait_mid_job(job_id, running)
        os.kill(horse, signal.SIGKILL)
        # Re-queued at once (interval 0), not left for the abandoned-job maintenance (60 s+).
        rerun_s = wait_for(
            lambda: bool([pid for pid in running.horse_pids() if pid != horse]),
            30.0,
            "a new horse took the retried job",
        )
        print(f"horse SIGKILL mid-job, 1 retry left: re-run by a new horse after {rerun_s:.3f} s")
        wait_for(lambda: harness.info(job_id).status == "finished", 90.0, "retried job finished")
    job = Job.fetch(job_id, connection=redis)
    assert job.retries_left == 0  # the retry was spent, not a silent duplicate run
    manifest = Registry(harness.registry_root).get_manifest(request.model_id)
    assert manifest.job_id == job_id
    assert harness.started_ids() == []
    # RQ's status is advisory (rq#2424: a finished job later marked abandoned); the registry,
    # which holds the model, decides what the service reports.
    job.set_status(JobStatus.FAILED)
    assert harness.info(job_id).status == "finished"


@pytest.mark.slow
def test_horse_killed_with_no_retry_left_fails_with_the_reason(
    redis: Redis, tmp_path: Path
) -> None:
    harness = Harness(redis, tmp_path, JobPolicy(retries=0))
    request = tiny_request(seed=42)
    job_id = harness.backend.submit(request)
    with harness.worker() as running:
        os.kill(harness.wait_mid_job(job_id, running), signal.SIGKILL)
        # Failed by its worker at once, not left STARTED for the maintenance (60 s+).
        failed_s = wait_for(lambda: harness.status(job_id) == JobStatus.FAILED, 30.0, "failed")
        print(f"horse SIGKILL mid-job, no retry left: FAILED after {failed_s:.3f} s")
    info = harness.info(job_id)
    assert info.status == "failed"
    assert info.error is not None and "Work-horse terminated unexpectedly" in info.error
    assert not Registry(harness.registry_root).has_model(request.model_id)
    assert harness.started_ids() == []


@pytest.mark.slow
def test_a_dead_worker_job_is_requeued_then_failed_never_stuck(
    redis: Redis, tmp_path: Path
) -> None:
    """Kill parent, scheduler and horse at once, twice: the first recovery re-queues the job
    (one retry left), the second fails it with AbandonedJobError."""
    harness = Harness(redis, tmp_path, JobPolicy(retries=1, retry_intervals_s=[0]))
    job_id = harness.backend.submit(tiny_request(seed=43))
    for attempt, expected in ((1, JobStatus.QUEUED), (2, JobStatus.FAILED)):
        with harness.worker() as running:
            horse = harness.wait_mid_job(job_id, running)
            killed = running.kill_everything()
        assert {running.process.pid, horse} <= set(killed)  # (+ the scheduler, if it ran one)
        assert not any(psutil.pid_exists(pid) for pid in killed)
        # Nobody is left to notice: the job sits in STARTED until maintenance runs.
        assert harness.status(job_id) == JobStatus.STARTED
        assert harness.info(job_id).status == "started"
        assert harness.started_ids() == [job_id]
        harness.recover_abandoned()
        assert harness.status(job_id) == expected, attempt
        assert harness.started_ids() == []
    info = harness.info(job_id)
    assert info.status == "failed"
    assert info.error is not None and "AbandonedJobError" in info.error
    assert job_id in FailedJobRegistry(harness.queue, connection=redis).get_job_ids()


def test_a_job_past_its_timeout_fails_with_job_timeout(redis: Redis, tmp_path: Path) -> None:
    """The timeout is long enough for the job's imports on a loaded machine (a timeout that
    fires inside an extension's import surfaces as that import's ImportError instead) and far
    shorter than the job (labels for 20 000 rows, then 1 000 epochs)."""
    timeout = 10
    harness = Harness(redis, tmp_path, JobPolicy(timeout_s=timeout, retries=0))
    request = long_training_request()
    job_id = harness.backend.submit(
        request.model_copy(update={"dataset": tiny_request(seed=44, train=20_000).dataset})
    )
    with harness.worker():
        wait_for(lambda: harness.status(job_id) == JobStatus.FAILED, 90.0, "timed-out job failed")
    job = Job.fetch(job_id, connection=redis)
    assert job.started_at is not None and job.ended_at is not None
    ran_s = (job.ended_at - job.started_at).total_seconds()
    print(f"job_timeout={timeout} s: FAILED after {ran_s:.2f} s of running")
    assert ran_s >= timeout  # not before its timeout; the error below says the timeout ended it
    info = harness.info(job_id)
    assert info.error is not None and "JobTimeoutException" in info.error


@pytest.mark.slow
def test_one_sigterm_lets_the_job_finish_a_second_one_stops_it(
    redis: Redis, tmp_path: Path
) -> None:
    """Warm shutdown (deploys, scale-down) loses nothing; a cold one ends the attempt and
    the job is recoverable like any abandoned one, never silently finished or lost."""
    harness = Harness(redis, tmp_path, JobPolicy(retries=0))
    warm = tiny_request(seed=45)
    warm_id = harness.backend.submit(warm)
    with harness.worker() as running:
        harness.wait_mid_job(warm_id, running)
        running.process.send_signal(signal.SIGTERM)
        assert running.process.wait(90) == 0
    assert harness.info(warm_id).status == "finished"
    assert Registry(harness.registry_root).has_model(warm.model_id)

    cold_id = harness.backend.submit(long_training_request())
    with harness.worker() as running:
        horse = harness.wait_mid_job(cold_id, running)
        running.process.send_signal(signal.SIGTERM)
        time.sleep(1.5)  # RQ ignores a second signal within 1 s (duplicate from a pool)
        assert psutil.pid_exists(horse), "job ended before the second SIGTERM: make it longer"
        running.process.send_signal(signal.SIGTERM)
        running.process.wait(30)
        wait_for(lambda: not psutil.pid_exists(horse), 10.0, "cold shutdown killed the horse")
    # RQ records nothing on a cold shutdown: the job is left to maintenance, as a dead worker's.
    assert harness.status(cold_id) == JobStatus.STARTED
    harness.recover_abandoned()
    info = harness.info(cold_id)
    assert info.status == "failed"
    assert info.error is not None and "AbandonedJobError" in info.error
    assert harness.started_ids() == []


@pytest.mark.slow
@pytest.mark.skipif(not SOAK, reason="needs ~75 s; set DEEPCOLLIDE_SOAK=1")
@pytest.mark.timeout(300)
def test_a_live_worker_recovers_a_dead_workers_job_by_itself(redis: Redis, tmp_path: Path) -> None:
    """The real path, no simulated time: RQ lets a started entry live monitoring interval +
    60 s past the last heartbeat (fixed in RQ), then the next maintenance re-queues it."""
    harness = Harness(redis, tmp_path, JobPolicy(retries=1, retry_intervals_s=[0]))
    job_id = harness.backend.submit(tiny_request(seed=47))
    fast = {"DEEPCOLLIDE_JOB_MONITORING_INTERVAL_S": "1", "DEEPCOLLIDE_MAINTENANCE_INTERVAL_S": "1"}
    with harness.worker(**fast) as running:
        harness.wait_mid_job(job_id, running)
        running.kill_everything()
    died = time.monotonic()
    with harness.worker(**fast):
        recovered_s = wait_for(
            lambda: harness.status(job_id) != JobStatus.STARTED, 1 + 60 + 1 + 5, "recovered"
        )
        print(f"dead worker's job re-queued by a live worker after {recovered_s:.1f} s")
        wait_for(lambda: harness.info(job_id).status == "finished", 120.0, "finished")
    print(f"... and finished {time.monotonic() - died:.1f} s after the death")
