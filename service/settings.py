"""Service settings: every limit the API enforces, read once from `DEEPCOLLIDE_*` variables.

`ServiceSettings()` reads the environment; tests build `ServiceSettings(...)` with tiny limits
and pass it to `create_app`, so nothing here is read at import time.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, SecretStr, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

from deepcollide_core.segments import MAX_SEGMENT_POINTS
from deepcollide_core.spec import MAX_TRAIN_SAMPLES
from deepcollide_core.types import Device

PLACEHOLDER_KEYS = frozenset(
    {"changeme", "change-me", "changethis", "secret", "password", "apikey"}
)
"""API keys copied from a template; refused outside `env=dev`."""

MiB = 1024 * 1024


class JobPolicy(BaseSettings):
    """Timeout, TTLs and retries of a training job, read from `DEEPCOLLIDE_JOB_*`.

    Set by the enqueuer (the service), because RQ fixes them at enqueue time; a fanned-out
    job's chunk and final jobs inherit them from it (see `worker.jobs`). Read from its own
    prefix, so `ServiceSettings().job_policy` reads the same variables.
    """

    model_config = SettingsConfigDict(env_prefix="DEEPCOLLIDE_JOB_", extra="ignore", frozen=True)

    timeout_s: int = Field(default=4 * 3600, ge=1)
    """Longest one job attempt may run before RQ kills it. Labeling and training a default
    30 k-row request takes minutes, past RQ's 180 s default; hours leave room for big ones."""
    result_ttl_s: int = Field(default=7 * 24 * 3600, ge=1)
    """How long Redis remembers a finished job (RQ default 500 s), so `GET /jobs/{id}` keeps
    answering for a week; the registry is the permanent record of the model."""
    failure_ttl_s: int = Field(default=7 * 24 * 3600, ge=1)
    """How long Redis remembers a failed job and its error."""
    retries: int = Field(default=1, ge=0, le=10)
    """Extra attempts after a failure (a killed work horse, a lost worker). The pipeline is
    idempotent, so a retry is safe; more than one mostly repeats a deterministic error."""
    retry_intervals_s: list[Annotated[int, Field(ge=0)]] = Field(default=[10], min_length=1)
    """Seconds before each retry (the last repeats): lets a node that ran out of memory
    recover. Needs a worker running RQ's scheduler (`python -m worker` does)."""


class ServiceSettings(BaseSettings):
    """Process-edge configuration of the HTTP service."""

    model_config = SettingsConfigDict(
        env_prefix="DEEPCOLLIDE_",
        env_ignore_empty=True,
        extra="ignore",
        frozen=True,
        hide_input_in_errors=True,  # errors must never print the API key
    )

    env: Literal["dev", "prod"] = "prod"
    """`dev` allows a placeholder API key; anything deployed runs as `prod`."""
    registry: Path = Path("registry")
    """Directory of the model/scene registry, shared with the workers."""
    redis_url: str | None = None
    """When set, training jobs go through RQ on this Redis; unset, they run in-process."""
    queue: str = Field(default="deepcollide", pattern=r"^[A-Za-z0-9_.-]{1,64}$")
    """RQ queue that training jobs are enqueued on (workers listen on the same name)."""
    host: str = "127.0.0.1"
    """Bind address of `python -m service`; loopback unless deliberately exposed."""
    port: int = Field(default=8000, ge=1, le=65_535)
    access_log: bool = True
    """One log line per request (uvicorn's access log); scripts that print their own progress
    (the demo) turn it off."""
    graceful_shutdown_s: int = Field(default=10, ge=1, le=300)
    """How long uvicorn lets in-flight requests finish after SIGTERM."""
    keep_alive_s: int = Field(default=5, ge=1, le=3600)
    """How long uvicorn keeps an idle client connection open (its default, 5 s): a planner that
    pauses longer between calls reconnects, and one whose idle connection is closed as it sends
    sees "server disconnected"."""
    device: Device = "cpu"
    """Device for predictions that do not name one."""
    api_key: SecretStr | None = None
    """When set, every mutating route (`POST /scenes`, `POST /datasets`, `POST /sweeps`,
    `DELETE /models/{id}`) needs this value in `X-API-Key`."""
    read_api_key: SecretStr | None = None
    """When set, reading routes (predict, models, scenes, jobs, datasets, sweeps) need this
    value or `api_key` in `X-API-Key`: a model and its scene reveal the cell's geometry.
    Probes (`/healthz`, `/readyz…`), `/metrics` and the docs stay open."""

    max_body_bytes: int = Field(default=8 * MiB, ge=1024)
    """Request bodies above this are answered 413 before parsing: the binary predict path
    carries 20k x 21 float64 ~ 3.4 MB, so 8 MiB leaves room without inviting memory abuse."""
    max_dataset_bytes: int = Field(default=64 * MiB, ge=1024)
    """Body limit of `POST /datasets` alone (413 above): 2 M rows of 7 float32 joints with
    their labels fit, which is `MAX_TRAIN_SAMPLES`' worth of a one-arm cell."""
    max_dataset_rows: int = Field(default=MAX_TRAIN_SAMPLES, ge=100)
    """Rows one uploaded dataset may hold (422 above)."""
    max_concurrent_requests: int = Field(default=64, ge=1)
    """Requests handled at once (probes and `/metrics` excepted); the next one is answered 503
    with Retry-After at once. Each may hold a body of up to `max_body_bytes`, so this bounds
    the memory a burst can take."""
    gpu_min_train_rows: int | None = Field(default=None, ge=1)
    """When set, training jobs of a network kind with at least this many train rows go to the
    `<queue>-gpu` queue, which GPU workers (`DEEPCOLLIDE_DEVICE=cuda`) serve first; labelling
    chunks of a fanned-out job still go to every worker's chunk queue. Unset: one queue."""
    max_batch_configurations: int = Field(default=100_000, ge=1)
    """Configurations one predict request may carry (422 above): bounds per-request memory."""
    max_segment_points: int = Field(default=MAX_SEGMENT_POINTS, ge=2)
    """Interpolated configurations one `POST /predict/segments` may check (422 above, naming
    this setting): bounds the batch a few short segments at a fine resolution can ask for."""
    micro_batch_max_configurations: int = Field(default=32_768, ge=1)
    """The micro-batcher stops coalescing once a batch holds this many configurations
    (a larger single request still runs, alone): bounds one forward pass's memory and time."""
    max_wait_ms: float = Field(default=2.0, ge=0.0, le=1000.0)
    """How long the first request of a batch waits for others to join: the latency paid
    for throughput under concurrency."""
    batcher_queue_requests: int = Field(default=1024, ge=1)
    """Requests waiting per (model, device) batcher; beyond it predict answers 503 with
    Retry-After instead of queueing without bound."""
    compute_threads: int = Field(default=2, ge=1, le=64)
    """Threads running forward passes (torch parallelises inside each); two let a CPU and a
    CUDA batch run at once."""
    model_cache_size: int = Field(default=8, ge=1)
    """Loaded (model, device) predictors kept in memory, least recently used evicted."""
    warm_models: int = Field(default=2, ge=0)
    """Newest published models loaded and run once per bucket size (1, 64, 1 024, 16 384) in
    the background at start-up, on the default device: `/readyz` answers 503 "warming" until
    they are, so a load balancer sends no traffic to a cold replica; `/healthz` never waits."""
    max_queued_jobs: int = Field(default=16, ge=1)
    """Training jobs waiting to run; `POST /scenes` answers 429 beyond it."""
    max_labelled_rows: int = Field(default=1_000_000, ge=10)
    """Configurations PyBullet may label for one HTTP training request (or one sweep cell), at
    worst: train (a budget's `max_train`), test, calibration and the calibration top-up of up
    to 30 × the calibration split (`DatasetSpec.labelled_rows_upper_bound`); 422 above. Every
    kind's default dataset fits (tests/service/routes/test_labelled_rows_cap.py); a bigger one
    takes hours of PyBullet time and belongs to the CLI or a planned batch run."""
    retry_after_s: int = Field(default=1, ge=1, le=3600)
    """Value of `Retry-After` on 429/503 answers."""
    serving_latency_window: int = Field(default=10_000, ge=100)
    """Latest request latencies kept per (model, device) for the p50/p95/p99 reported by
    `GET /models/{id}/metrics`."""
    job_policy: JobPolicy = Field(default_factory=JobPolicy)
    """Timeout, TTLs and retries of the training jobs this service enqueues."""
    inline_max_configurations: int = Field(default=64, ge=0)
    """A predict request of at most this many configurations (a segments request of at most
    this many points) that arrives while no other request is being handled is answered on the
    event loop itself, without a thread hop; 0 turns this off. (Any request that arrives alone
    skips the micro-batch wait.)"""

    @model_validator(mode="after")
    def _refuse_placeholder_key(self) -> ServiceSettings:
        for name, key in (("API_KEY", self.api_key), ("READ_API_KEY", self.read_api_key)):
            if (
                self.env != "dev"
                and key is not None
                and key.get_secret_value().strip().lower() in PLACEHOLDER_KEYS
            ):
                raise ValueError(
                    f"DEEPCOLLIDE_{name} is a placeholder value; set a real secret "
                    "(or DEEPCOLLIDE_ENV=dev for local experiments)"
                )
        return self
