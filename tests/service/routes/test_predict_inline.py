"""Small requests answered on the event loop when nothing else is in flight: the same answers
and metrics as through the micro-batcher, and the batcher's path whenever another request is
being handled."""

from __future__ import annotations

import asyncio
import json
import threading
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from deepcollide_core.predictor import Predictor
from deepcollide_core.segments import SegmentAnswer
from service.app import create_app
from tests.helpers import (
    NPY_MEDIA_TYPE,
    TinyModel,
    asgi_client,
    configurations,
    held_body,
    metric_sample,
    npy,
    serve,
    settings_for,
)

COMPUTE_THREAD = "predict"
"""Prefix of the app's compute threads (the executor behind the micro-batcher)."""
SERIES = (
    "deepcollide_predict_request_seconds_count",
    "deepcollide_predict_queue_wait_seconds_count",
    "deepcollide_model_compute_seconds_count",
    "deepcollide_batch_requests_count",
    "deepcollide_batch_requests_sum",
    "deepcollide_batch_configurations_sum",
    "deepcollide_predicted_configurations_total",
    "deepcollide_verified_configurations_total",
)


def spy_threads(monkeypatch: pytest.MonkeyPatch, method: str) -> list[str]:
    """Names of the threads that run `Predictor.<method>` from now on in this test (patched
    before an app starts, its batchers bind the spy)."""
    names: list[str] = []
    original: Callable[..., Any] = getattr(Predictor, method)

    def recorded(self: Predictor, *args: Any, **kwargs: Any) -> Any:
        names.append(threading.current_thread().name)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(Predictor, method, recorded)
    return names


@pytest.fixture
def compute_threads(monkeypatch: pytest.MonkeyPatch) -> list[str]:
    """The threads that run `Predictor.predict_proba` in this test."""
    return spy_threads(monkeypatch, "predict_proba")


def post_predict(client: Any, model_id: str, q: np.ndarray, binary: bool) -> Any:
    if binary:
        params = {"model_id": model_id, "return_probabilities": "true"}
        return client.post(
            "/predict", content=npy(q), params=params, headers={"content-type": NPY_MEDIA_TYPE}
        )
    body = {"model_id": model_id, "configurations": q.tolist(), "return_probabilities": True}
    return client.post("/predict", json=body)


@pytest.mark.parametrize("binary", [False, True], ids=["json", "npy"])
def test_a_request_alone_is_answered_inline_as_the_batcher_answers_it(
    tiny_model: TinyModel,
    model_id: str,
    tiny_predictor: Predictor,
    compute_threads: list[str],
    binary: bool,
) -> None:
    q = configurations(tiny_predictor, 5, seed=31)
    runs: dict[int, tuple[list[float], dict[str, float], dict[str, Any], list[str]]] = {}
    for cap in (128, 0):  # inline, then the batcher's path (inline off)
        compute_threads.clear()
        with serve(settings_for(tiny_model.root, inline_max_configurations=cap)) as client:
            answers = [post_predict(client, model_id, q, binary) for _ in range(3)]
            assert all(a.status_code == 200 for a in answers), answers[0].text
            assert len({json.dumps(a.json()["probability"]) for a in answers}) == 1
            exposition = client.get("/metrics").text
            labels = {"model": model_id, "device": "cpu"}
            series = {name: metric_sample(exposition, name, labels) for name in SERIES}
            waited = metric_sample(exposition, "deepcollide_predict_queue_wait_seconds_sum", labels)
            serving = client.get(f"/models/{model_id}/metrics").json()["serving"]
        runs[cap] = (answers[0].json()["probability"], series, serving, list(compute_threads))
        assert (waited == 0.0) is (cap > 0), waited  # inline: nothing waited in a queue

    (inline, inline_series, inline_serving, inline_threads) = runs[128]
    (batched, batched_series, batched_serving, batched_threads) = runs[0]
    assert inline == batched
    np.testing.assert_allclose(inline, tiny_predictor.predict_proba(q), atol=1e-6)
    assert inline_series == batched_series
    assert inline_series["deepcollide_batch_requests_count"] == 3  # a batch of one each
    assert inline_series["deepcollide_batch_configurations_sum"] == 15
    for block in (inline_serving, batched_serving):
        block.pop("latency_ms")
        block["by_device"]["cpu"].pop("latency_ms")
    assert inline_serving == batched_serving
    assert inline_serving["requests"] == 3
    assert inline_threads and not any(t.startswith(COMPUTE_THREAD) for t in inline_threads)
    assert batched_threads and all(t.startswith(COMPUTE_THREAD) for t in batched_threads)


def test_requests_over_the_inline_cap_go_through_the_batcher(
    tiny_model: TinyModel, model_id: str, tiny_predictor: Predictor, compute_threads: list[str]
) -> None:
    with serve(settings_for(tiny_model.root, inline_max_configurations=4)) as client:
        for n in (4, 5):
            answer = post_predict(client, model_id, configurations(tiny_predictor, n), False)
            assert answer.status_code == 200, answer.text
    inline, batched = compute_threads
    assert not inline.startswith(COMPUTE_THREAD)
    assert batched.startswith(COMPUTE_THREAD)


def test_a_request_beside_one_in_flight_goes_through_the_batcher(
    tiny_model: TinyModel, model_id: str, tiny_predictor: Predictor, compute_threads: list[str]
) -> None:
    """One request is held mid-body; a small request sent meanwhile is not alone, so it waits
    in the batcher (where the held one could have joined it) and runs in the executor."""
    app = create_app(settings_for(tiny_model.root, max_wait_ms=0.0))
    q = configurations(tiny_predictor, 2, seed=5)
    body = json.dumps({"model_id": model_id, "configurations": q.tolist()}).encode()
    release = asyncio.Event()

    async def main() -> None:
        async with asgi_client(app) as http:
            headers = {"content-type": "application/json"}
            assert (await http.post("/predict", content=body, headers=headers)).is_success
            held = asyncio.create_task(
                http.post("/predict", content=held_body(body, release), headers=headers)
            )
            await asyncio.sleep(0.2)  # inside the app, reading its body
            beside = await http.post("/predict", content=body, headers=headers)
            assert beside.status_code == 200, beside.text
            release.set()
            assert (await held).status_code == 200

    asyncio.run(main())
    alone, beside, held = compute_threads
    assert not alone.startswith(COMPUTE_THREAD)
    assert beside.startswith(COMPUTE_THREAD)
    assert not held.startswith(COMPUTE_THREAD)  # alone again once the other had finished


def test_a_short_edge_alone_is_checked_inline_with_the_executors_answer(
    tiny_model: TinyModel,
    model_id: str,
    tiny_predictor: Predictor,
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """`inline_max_configurations` bounds the points of a segments request checked on the
    event loop; verified checks (PyBullet) always go to the executor."""
    segments = np.stack([configurations(tiny_predictor, 2, seed=s) for s in range(3)])
    body: dict[str, Any] = {"model_id": model_id, "segments": segments.tolist()}
    expected: SegmentAnswer = tiny_predictor.check_segments(segments)
    compute_threads = spy_threads(monkeypatch, "check_segments")
    answers = []
    for cap in (10_000, 0):
        with serve(settings_for(tiny_model.root, inline_max_configurations=cap)) as client:
            answers.append(client.post("/predict/segments", json=body).json())
            verified = client.post("/predict/segments", json=body | {"verify": True})
            assert verified.status_code == 200, verified.text
    for answer in answers:
        assert answer["free"] == expected.free.tolist()
        assert answer["first_collision"] == expected.first_collision
        assert answer["configurations"] == expected.configurations
    inline, inline_verified, batched, batched_verified = compute_threads
    assert not inline.startswith(COMPUTE_THREAD)
    for thread in (inline_verified, batched, batched_verified):
        assert thread.startswith(COMPUTE_THREAD)
