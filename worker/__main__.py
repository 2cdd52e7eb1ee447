"""`python -m worker`: an RQ worker serving the fan-out queue first, then submissions.

Configuration comes from `WorkerSettings` (`DEEPCOLLIDE_REDIS_URL`, `DEEPCOLLIDE_REGISTRY`,
`DEEPCOLLIDE_QUEUE`, …); the flags only shape this run of the loop.
"""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from redis import Redis
from rq import Queue, Worker

from worker.settings import WorkerSettings

PUBSUB_POLL_S = 1
"""Seconds the worker's command listener (shutdown / stop-job messages) blocks per poll.
RQ 3.1 uses 60 s (rq/rq#2228), and a worker that exits waits out the current poll: up to a
minute per `--burst` run. One wake-up a second costs nothing."""


class DeepCollideWorker(Worker):
    """RQ's forking worker, listening for commands with a short poll (see PUBSUB_POLL_S)."""

    def subscribe(self) -> None:
        self.pubsub = self.connection.pubsub()
        self.pubsub.subscribe(**{self.pubsub_channel_name: self.handle_payload})
        self.pubsub_thread = self.pubsub.run_in_thread(  # type: ignore[assignment]  # RQ: None
            sleep_time=PUBSUB_POLL_S, daemon=True, exception_handler=self._pubsub_exception_handler
        )


def build_worker(settings: WorkerSettings, name: str | None = None) -> Worker:
    """A forking RQ worker: each job runs in a fresh work horse, so a crash in PyBullet or an
    out-of-memory kill loses one job attempt (retried per its policy), not the worker."""
    connection = Redis.from_url(settings.redis_url)
    queues = [
        Queue(settings.chunk_queue, connection=connection),
        Queue(settings.queue, connection=connection),
    ]
    return DeepCollideWorker(
        queues,
        name=name,
        connection=connection,
        job_monitoring_interval=settings.job_monitoring_interval_s,
        maintenance_interval=settings.maintenance_interval_s,
    )


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m worker",
        description="Run a DeepCollide RQ worker (settings from DEEPCOLLIDE_* variables).",
    )
    parser.add_argument("--burst", action="store_true", help="exit once the queues are empty")
    parser.add_argument("--name", help="worker name (default: RQ's host.pid name)")
    parser.add_argument("--max-jobs", type=int, help="exit after this many jobs")
    parser.add_argument("--log-level", help="logging level (default: DEEPCOLLIDE_LOG_LEVEL)")
    args = parser.parse_args(argv)
    settings = WorkerSettings()
    settings.registry.mkdir(parents=True, exist_ok=True)
    worker = build_worker(settings, name=args.name)
    # The scheduler moves retries with an interval (and other scheduled jobs) back onto queues.
    worker.work(
        burst=args.burst,
        max_jobs=args.max_jobs,
        logging_level=args.log_level or settings.log_level,
        with_scheduler=True,
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
