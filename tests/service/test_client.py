"""`DeepCollideClient` against a real uvicorn server on a free port (and once via TestClient)."""

from __future__ import annotations

import shutil
import threading
import time
from collections.abc import Iterator
from typing import Any

import httpx
import numpy as np
import pytest
import uvicorn
from fastapi.testclient import TestClient
from rq.job import Job

from deepcollide_core.predictor import Predictor
from service.app import create_app
from service.client import ApiError, DeepCollideClient, JobFailed
from tests.helpers import (
    API_KEY,
    DEAD_REDIS_URL,
    TETRAHEDRON,
    TinyModel,
    flushed_database,
    free_port,
    redis_url,
    settings_for,
    tiny_request,
)

MAX_BODY_BYTES = 256 * 1024


@pytest.fixture(scope="module")
def registry_root(tmp_path_factory: pytest.TempPathFactory, tiny_model: TinyModel) -> TinyModel:
    """A copy of the tiny model's registry: these tests publish and delete models."""
    root = tmp_path_factory.mktemp("client") / "registry"
    shutil.copytree(tiny_model.root, root)
    return TinyModel(root, tiny_model.model_id)


@pytest.fixture(scope="module")
def base_url(registry_root: TinyModel) -> Iterator[str]:
    """A real uvicorn server in a thread (in-process jobs, API key on), stopped afterwards."""
    settings = settings_for(registry_root.root, api_key=API_KEY, max_body_bytes=MAX_BODY_BYTES)
    port = free_port()
    config = uvicorn.Config(create_app(settings), host="127.0.0.1", port=port, log_level="warning")
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        assert thread.is_alive() and time.monotonic() < deadline, "server did not start"
        time.sleep(0.05)
    try:
        yield f"http://127.0.0.1:{port}"
    finally:
        server.should_exit = True
        thread.join(timeout=30)
        assert not thread.is_alive()


@pytest.fixture
def dc(base_url: str) -> Iterator[DeepCollideClient]:
    with DeepCollideClient(base_url, api_key=API_KEY, timeout=30) as client:
        yield client


def test_predict_binary_and_json_agree_with_the_predictor(
    dc: DeepCollideClient, registry_root: TinyModel, tiny_predictor: Predictor
) -> None:
    model_id = registry_root.model_id
    q = np.random.default_rng(0).uniform(tiny_predictor.lower, tiny_predictor.upper, size=(50, 7))
    expected = tiny_predictor.predict_proba(q)
    for binary in (True, False):
        probabilities = dc.predict(model_id, q, probabilities=True, binary=binary)
        assert probabilities.dtype == np.float32
        np.testing.assert_allclose(probabilities, expected, atol=1e-6)
        flags = dc.predict(model_id, q.astype(np.float32), threshold=0.3, binary=binary)
        assert flags.dtype == np.bool_
        np.testing.assert_array_equal(flags, expected >= 0.3)
    raw = dc.predict_raw(model_id, q[:2])
    assert set(raw) == {
        "model_id",
        "device",
        "collision",
        "probability",
        "threshold",
        "verified",
        "latency_ms",
        "gradient",
        "uncertified_terms",
    }
    safe = dc.predict_raw(model_id, q, safety=0.999, verify=True)
    stored = dc.model(model_id)["evaluation"]["operating_points"]
    assert safe["threshold"] == next(p["threshold"] for p in stored if p["target_tpr"] == 0.999)
    assert 0 <= safe["verified"] <= len(q)


def test_reads_and_errors(dc: DeepCollideClient, registry_root: TinyModel) -> None:
    model_id = registry_root.model_id
    assert [m["model_id"] for m in dc.models()] == [model_id]
    manifest = dc.model(model_id)
    assert dc.metrics(model_id)["evaluation"] == manifest["evaluation"]
    scene = dc.scene(manifest["scene_id"])
    assert scene["dof"] == 7
    assert dc.scene_image(manifest["scene_id"], width=32, height=32).startswith(b"\x89PNG")
    assert dc.ready()
    with pytest.raises(ApiError) as missing:
        dc.model("m-0000000000000000")
    assert missing.value.status_code == 404
    with pytest.raises(ApiError) as invalid:
        dc.predict(model_id, np.zeros((2, 6)))
    assert invalid.value.status_code == 422
    assert "(n, 7)" in invalid.value.detail[0]["msg"]
    mesh = dc.upload_mesh(TETRAHEDRON)
    assert mesh["mesh"].startswith("mesh-") and (mesh["pieces"], mesh["triangles"]) == (1, 4)
    with pytest.raises(ApiError) as flat:
        dc.upload_mesh(TETRAHEDRON.replace(b"v 0 0 1", b"v 1 1 0"))
    assert flat.value.status_code == 422 and "no volume" in flat.value.detail[0]["msg"]


def test_create_wait_and_delete_with_the_key(base_url: str, dc: DeepCollideClient) -> None:
    request = tiny_request(train=100, test=20, seed=31)
    with DeepCollideClient(base_url) as anonymous, pytest.raises(ApiError) as refused:
        anonymous.create_scene(request)
    assert refused.value.status_code == 401
    created = dc.create_scene(request)
    assert created["model_id"] == request.model_id
    seen: list[dict[str, Any]] = []
    info = dc.wait(created["job_id"], timeout=180, poll=0.1, on_progress=seen.append)
    assert info["status"] == "finished"
    assert seen[-1] == info
    progress = [s["progress"] for s in seen]
    assert progress == sorted(progress)
    assert dc.delete_model(created["model_id"]) == {
        "model_id": created["model_id"],
        "deleted": True,
    }
    with pytest.raises(ApiError) as gone:
        dc.model(created["model_id"])
    assert gone.value.status_code == 404


def test_a_chunked_body_over_the_limit_is_413_json(base_url: str, registry_root: TinyModel) -> None:
    def chunks() -> Iterator[bytes]:
        for _ in range(MAX_BODY_BYTES // 4096 + 2):
            yield b" " * 4096

    with httpx.Client() as http:
        response = http.post(
            f"{base_url}/predict",
            content=chunks(),
            params={"model_id": registry_root.model_id},
            headers={"content-type": "application/x-npy"},
        )
    assert response.request.headers.get("transfer-encoding") == "chunked"
    assert response.status_code == 413
    assert "exceeds" in response.json()["detail"]


def test_wait_reports_failed_and_timed_out_jobs(registry_root: TinyModel) -> None:
    with flushed_database(redis_url("service")) as redis:
        settings = settings_for(
            registry_root.root, redis_url=redis_url("service"), queue="client-test"
        )
        with (
            TestClient(create_app(settings)) as http,
            DeepCollideClient("http://testserver", http_client=http) as dc,
        ):
            # No worker serves this queue: the job stays queued until cancelled.
            queued = dc.create_scene(tiny_request(seed=41).model_dump(mode="json"))
            with pytest.raises(TimeoutError):
                dc.wait(queued["job_id"], timeout=0.3, poll=0.1)
            Job.fetch(queued["job_id"], connection=redis).cancel()  # an operator cancels it
            with pytest.raises(JobFailed) as failed:
                dc.wait(queued["job_id"], timeout=10, poll=0.1)
            assert failed.value.info["status"] == "failed"


def test_unavailable_queue_carries_retry_after(registry_root: TinyModel) -> None:
    settings = settings_for(registry_root.root, redis_url=DEAD_REDIS_URL)
    with (
        TestClient(create_app(settings)) as http,
        DeepCollideClient("http://testserver", http_client=http) as dc,
    ):
        with pytest.raises(ApiError) as unavailable:
            dc.create_scene(tiny_request(seed=51))
        assert unavailable.value.status_code == 503
        assert unavailable.value.retry_after_s == 1.0
        assert dc.ready()  # predictions need no queue
        assert not dc.ready(training=True)


def test_gradients_come_back_per_configuration(
    dc: DeepCollideClient, registry_root: TinyModel, tiny_predictor: Predictor
) -> None:
    q = np.random.default_rng(2).uniform(tiny_predictor.lower, tiny_predictor.upper, (5, 7))
    answer = dc.predict_raw(registry_root.model_id, q * 0.5, gradient=True)  # goes as JSON
    np.testing.assert_allclose(
        answer["gradient"], tiny_predictor.logit_gradient(q * 0.5)[1], rtol=1e-5, atol=1e-6
    )
