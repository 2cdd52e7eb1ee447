"""What the tests share besides fixtures: tiny inputs, the Redis databases, apps and workers.

Everything here is small enough to label and train in seconds. The queue tests use one Redis
server, `DEEPCOLLIDE_TEST_REDIS_URL` (default redis://127.0.0.1:6379; .ci/run starts its own),
and on it the database numbers of `REDIS_DB`, each flushed before and after the tests that use
it. Without Redis they skip locally and fail in CI (`CI=true`).
"""

from __future__ import annotations

import asyncio
import contextlib
import io
import json
import os
import shutil
import socket
import subprocess
import sys
import uuid
from collections.abc import AsyncIterator, Iterator, Sequence
from pathlib import Path
from typing import Any, NamedTuple, NoReturn

import httpx
import numpy as np
import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient
from prometheus_client.parser import text_string_to_metric_families
from redis import Redis
from redis.exceptions import ConnectionError as RedisConnectionError

from deepcollide_core.dataset import Dataset
from deepcollide_core.manifest import MANIFEST_SCHEMA_VERSION, Manifest
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import MANIFEST_FILE
from deepcollide_core.scene import BoxObstacle, Robot, Scene, SphereObstacle
from deepcollide_core.spec import TrainingRequest
from deepcollide_core.sweep import SweepRequest
from service.app import create_app
from service.batcher import MicroBatcher
from service.settings import ServiceSettings

REPO_ROOT = Path(__file__).resolve().parents[1]

REDIS_SERVER = os.environ.get("DEEPCOLLIDE_TEST_REDIS_URL", "redis://127.0.0.1:6379").rstrip("/")
"""The Redis server of every queue test."""
REDIS_DB = {"worker": 7, "e2e": 10, "sweeps": 11, "service": 12, "fault": 13, "contract": 15}
"""The database each suite uses on `REDIS_SERVER` (and empties): suites can run side by side."""
DEAD_REDIS_URL = "redis://127.0.0.1:1/0"
"""Nothing listens on port 1: every connection is refused at once."""
API_KEY = "test-key-7f3a9c"
NPY_MEDIA_TYPE = "application/x-npy"
"""The binary body type, spelled out here: the API's contract, not the service's constant."""
UNKNOWN_MODEL = "m-0000000000000000"
"""A well-formed model id that no test registry holds."""
TETRAHEDRON = b"v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 2 4\nf 1 3 4\nf 2 3 4\n"
"""The smallest mesh PyBullet collides: an OBJ of one convex piece, four triangles."""
WORKER_TIMEOUT_S = 240
PIPELINE_SIZES: dict[str, Any] = {
    "train": 600,
    "test": 200,
    "calibration": 1500,
    "seed": 1,
    "epochs": 2,
}
"""`tiny_request(**PIPELINE_SIZES)`: enough rows for the core tests' validation and test splits."""


class TinyModel(NamedTuple):
    """A registry holding `tiny_request()`'s published model, and that model's id."""

    root: Path
    model_id: str


def one_arm_scene() -> Scene:
    """One Kuka at the origin, a box in front of it and a sphere beside it."""
    return Scene(
        robots=[Robot()],
        obstacles=[
            BoxObstacle(half_extents=(0.1, 0.1, 0.1), position=(0.45, 0.0, 0.6)),
            SphereObstacle(radius=0.12, position=(0.0, 0.45, 0.7)),
        ],
    )


def two_arm_scene() -> Scene:
    """Two Kukas within reach of each other, a turned box, a sphere and a flat box."""
    return Scene(
        robots=[Robot(), Robot(base_position=(0.7, 0.1, 0.0))],
        obstacles=[
            BoxObstacle(
                half_extents=(0.1, 0.1, 0.1),
                position=(0.35, 0.45, 0.6),
                orientation=(0.2, 0.1, 0.3, 0.927),
            ),
            SphereObstacle(radius=0.12, position=(0.3, -0.45, 0.5)),
            BoxObstacle(half_extents=(0.05, 0.2, 0.1), position=(1.0, 0.5, 0.7)),
        ],
    )


def two_arm_request(
    dataset: dict[str, Any], model: dict[str, Any] | None = None
) -> TrainingRequest:
    """A request on `two_arm_scene`, whose arm-arm and arm-environment terms give the
    certification and top-up tests more than one OR-term; `model` None is the default kind."""
    body: dict[str, Any] = {"scene": two_arm_scene().model_dump(), "dataset": dataset}
    if model is not None:
        body["model"] = model
    return TrainingRequest.model_validate(body)


def tiny_request(
    train: int = 200,
    test: int = 100,
    seed: int = 0,
    calibration: int = 20_000,
    **model_params: object,
) -> TrainingRequest:
    """The one-arm scene, `train` + `test` rows, a 32-wide net trained for one epoch (unless
    `model_params` say otherwise): seconds end to end. `tiny_request()` is `tiny_model`'s."""
    params = {"epochs": 1, "hidden": 32, "frequencies": 2, **model_params}
    return TrainingRequest.model_validate(
        {
            "scene": one_arm_scene().model_dump(),
            "dataset": {"train": train, "test": test, "seed": seed, "calibration": calibration},
            "model": {"kind": "deepcollide", "params": params},
        }
    )


def tiny_sweep(**model_params: list[Any]) -> SweepRequest:
    """Two cells (σ ∈ {1, 2}) of a 1-arm, 2-obstacle scene: 300 train, 100 test, 1 epoch."""
    params: dict[str, list[Any]] = {
        "epochs": [1],
        "hidden": [32],
        "frequencies": [2],
        "sigma": [1.0, 2.0],
        **model_params,
    }
    return SweepRequest.model_validate(
        {
            "scenes": {"robots": [1], "obstacles": [2], "seeds": [0]},
            "dataset": {"train": [300], "test": 100},
            "model": {"kind": "deepcollide", "params": params},
        }
    )


def labelled(q: np.ndarray, y: np.ndarray) -> Dataset:
    """Configurations with labels of a made-up rule, as a one-term Dataset a trainer takes."""
    labels = np.asarray(y, dtype=np.uint8)
    return Dataset(q, labels, labels[:, None], ["arm0-env"], np.zeros(len(q), dtype=np.float32))


def configurations(predictor: Predictor, n: int, seed: int = 0) -> np.ndarray:
    """n random configurations inside the model's joint limits, float64 radians."""
    rng = np.random.default_rng(seed)
    return rng.uniform(predictor.lower, predictor.upper, size=(n, predictor.dof))


def npy(array: np.ndarray) -> bytes:
    """`np.save` bytes of an array (an object array is pickled, as a hostile client would)."""
    buffer = io.BytesIO()
    np.save(buffer, array, allow_pickle=array.dtype == object)
    return buffer.getvalue()


class Unpickled:
    """Unpickling this creates `path`: the marker of code run by a pickle load."""

    def __init__(self, path: Path) -> None:
        self.path = path

    def __reduce__(self) -> tuple[Any, ...]:
        return (open, (str(self.path), "w"))


def stub_manifest(model_id: str, **changes: Any) -> Manifest:
    """A well-formed manifest of a made-up model, for registry tests that store any tensors;
    `changes` replace fields or add unknown keys."""
    request = tiny_request()
    fields: dict[str, Any] = {
        "schema_version": MANIFEST_SCHEMA_VERSION,
        "model_id": model_id,
        "kind": request.model.kind,
        "params": request.model.params.model_dump(),
        "scene_id": one_arm_scene().scene_id,
        "request": request,
        "job_id": None,
        "dof": 7,
        "joint_limits": {"lower": [-1.0] * 7, "upper": [1.0] * 7},
        "term_names": ["arm0-env"],
        "model_config": {},
        "sizes": {"train": 0, "validation": 0, "test": 0},
        "training": {},
        "evaluation": {},
        "versions": {},
    }
    return Manifest.model_validate(fields | changes)


def clone_model(root: Path, source: str, model_id: str) -> Path:
    """A second servable model in a registry: the source's files under another id."""
    target = root / "models" / model_id
    shutil.copytree(root / "models" / source, target)
    manifest = json.loads((target / MANIFEST_FILE).read_text())
    manifest["model_id"] = model_id
    (target / MANIFEST_FILE).write_text(json.dumps(manifest))
    return target


def free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        port: int = probe.getsockname()[1]
        return port


# Apps ---------------------------------------------------------------------------------------


def settings_for(root: Path, **overrides: Any) -> ServiceSettings:
    """Settings for a test app: explicit registry, no Redis unless asked, no environment."""
    values: dict[str, Any] = {
        "registry": root,
        "redis_url": None,
        "api_key": None,
        "warm_models": 0,  # readiness right away; tests of the warm-up ask for it
    }
    return ServiceSettings(**(values | overrides))


@contextlib.contextmanager
def serve(settings: ServiceSettings) -> Iterator[TestClient]:
    """A TestClient with the app's lifespan running (startup on enter, shutdown on exit)."""
    with TestClient(create_app(settings)) as client:
        yield client


def detail_of(response: httpx.Response) -> list[dict[str, Any]]:
    """The 422 detail list, after checking it names no input."""
    assert response.status_code == 422, response.text
    detail = response.json()["detail"]
    assert isinstance(detail, list)
    assert all(set(item) == {"type", "loc", "msg"} for item in detail)
    return detail


def metric_sample(exposition: str, name: str, labels: dict[str, str]) -> float:
    """One sample's value from Prometheus text."""
    for family in text_string_to_metric_families(exposition):
        for sample in family.samples:
            if sample.name == name and sample.labels == labels:
                return float(sample.value)
    raise AssertionError(f"{name}{labels} missing from /metrics")


# Redis and workers --------------------------------------------------------------------------


def redis_url(suite: str) -> str:
    """The URL of `suite`'s database (`REDIS_DB`) on the test Redis server."""
    return f"{REDIS_SERVER}/{REDIS_DB[suite]}"


WORKER_REDIS_URL = redis_url("worker")
"""The database of the worker and job-backend suites (`worker_redis` flushes it around a test)."""


def skip_unless_ci(reason: str) -> NoReturn:
    """Skip a test whose service (Redis, redis-server) is missing, but fail it in CI: a CI run
    that skipped the queue tests would pass without testing the queue. CI sets `CI=true`."""
    if os.environ.get("CI", "").strip().lower() in ("1", "true", "yes"):
        pytest.fail(f"{reason}; with CI=true the Redis-backed tests must run", pytrace=False)
    pytest.skip(reason)


@contextlib.contextmanager
def flushed_database(url: str) -> Iterator[Redis]:
    """A client on `url`'s database, flushed before and after; no Redis: `skip_unless_ci`."""
    client = Redis.from_url(url, socket_connect_timeout=1.0)
    try:
        client.ping()
    except RedisConnectionError:
        skip_unless_ci(f"no Redis server at {url}")
    client.flushdb()
    try:
        yield client
    finally:
        client.flushdb()
        client.close()


def unique_queue() -> str:
    return f"test-{uuid.uuid4().hex[:12]}"


def run_worker(
    registry: Path, queue: str, *args: str, redis: str, env: dict[str, str] | None = None
) -> subprocess.CompletedProcess[str]:
    """`python -m worker --burst` as a real subprocess on `redis`; returns when it exits."""
    environment = {
        **os.environ,
        "DEEPCOLLIDE_REDIS_URL": redis,
        "DEEPCOLLIDE_REGISTRY": str(registry),
        "DEEPCOLLIDE_QUEUE": queue,
        "DEEPCOLLIDE_PROGRESS_INTERVAL_S": "0",
        **(env or {}),
    }
    process = subprocess.run(
        [sys.executable, "-m", "worker", "--burst", "--log-level", "WARNING", *args],
        cwd=REPO_ROOT,
        env=environment,
        capture_output=True,
        text=True,
        timeout=WORKER_TIMEOUT_S,
    )
    assert process.returncode == 0, process.stderr
    return process


async def submit_staggered(
    batcher: MicroBatcher, inputs: Sequence[np.ndarray], delays: Sequence[float]
) -> list[np.ndarray]:
    """Each input submitted after its own delay, all concurrently, then the batcher closed:
    the arrival orders and overlaps the batcher property tests draw. `delays` may be longer
    than `inputs` (a drawn list of fixed size); the extra ones are unused."""

    async def one(q: np.ndarray, delay: float) -> np.ndarray:
        await asyncio.sleep(delay)
        return (await batcher.submit(q)).values

    answers = await asyncio.gather(*(one(q, d) for q, d in zip(inputs, delays, strict=False)))
    await batcher.close()
    return list(answers)


async def held_body(body: bytes, release: asyncio.Event) -> AsyncIterator[bytes]:
    """A request body that arrives once `release` is set: it holds its request inside the app
    (counted in flight, reading its body) for as long as a test needs."""
    await release.wait()
    yield body


@contextlib.asynccontextmanager
async def asgi_client(app: FastAPI) -> AsyncIterator[httpx.AsyncClient]:
    """An async httpx client on `app` through ASGI, inside the app's lifespan: requests that a
    test can hold open and interleave on one event loop."""
    async with app.router.lifespan_context(app):
        transport = httpx.ASGITransport(app=app)
        async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:
            yield http
