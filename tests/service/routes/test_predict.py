"""`POST /predict` on the tiny model: both bodies, every input error, safety, verify, batching."""

from __future__ import annotations

import asyncio
import io
from pathlib import Path
from typing import Any

import httpx
import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from deepcollide_core.predictor import Predictor
from service.app import create_app
from tests.helpers import (
    NPY_MEDIA_TYPE,
    UNKNOWN_MODEL,
    TinyModel,
    Unpickled,
    clone_model,
    configurations,
    detail_of,
    metric_sample,
    npy,
    serve,
    settings_for,
)


def test_json_and_binary_predictions_agree_with_the_predictor(
    client: TestClient, model_id: str, tiny_predictor: Predictor
) -> None:
    q = configurations(tiny_predictor, 64, seed=7)
    expected = tiny_predictor.predict_proba(q)
    as_json = client.post(
        "/predict",
        json={
            "model_id": model_id,
            "configurations": q.tolist(),
            "threshold": 0.5,
            "return_probabilities": True,
            "device": "cpu",
        },
    )
    assert as_json.status_code == 200, as_json.text
    answer = as_json.json()
    assert answer["model_id"] == model_id
    assert answer["device"] == "cpu"
    assert answer["latency_ms"] > 0
    np.testing.assert_allclose(answer["probability"], expected, atol=1e-6)
    assert answer["collision"] == (expected >= 0.5).tolist()

    # Fortran order and big-endian floats: the header's layout, read once (service.decoding)
    for array in (q, q.astype(np.float32), np.asfortranarray(q), q.astype(">f8")):
        binary = client.post(
            "/predict",
            content=npy(array),
            params={"model_id": model_id, "return_probabilities": "true", "device": "cpu"},
            headers={"content-type": NPY_MEDIA_TYPE},
        )
        assert binary.status_code == 200, binary.text
        assert binary.json()["collision"] == answer["collision"]
        np.testing.assert_allclose(binary.json()["probability"], answer["probability"], atol=1e-6)


def test_threshold_and_default_probability_field(
    client: TestClient, model_id: str, tiny_predictor: Predictor
) -> None:
    q = configurations(tiny_predictor, 20, seed=3).tolist()
    base = {"model_id": model_id, "configurations": q}
    assert client.post("/predict", json=base).json()["probability"] is None
    assert all(client.post("/predict", json=base | {"threshold": 0.0}).json()["collision"])
    answer = client.post("/predict", json=base | {"threshold": 1.0, "return_probabilities": True})
    flags, probabilities = answer.json()["collision"], answer.json()["probability"]
    assert flags == [p >= 1.0 for p in probabilities]


def test_auto_device_and_missing_cuda(
    client: TestClient, model_id: str, tiny_predictor: Predictor
) -> None:
    q = configurations(tiny_predictor, 2).tolist()
    auto = client.post(
        "/predict", json={"model_id": model_id, "configurations": q, "device": "auto"}
    )
    assert auto.json()["device"] == ("cuda" if torch.cuda.is_available() else "cpu")
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA; the missing-CUDA answer cannot be observed")
    cuda = client.post(
        "/predict", json={"model_id": model_id, "configurations": q, "device": "cuda"}
    )
    detail = detail_of(cuda)
    assert detail[0]["loc"] == ["body", "device"]
    assert "no CUDA device" in detail[0]["msg"]
    binary = client.post(
        "/predict",
        content=npy(np.asarray(q)),
        params={"model_id": model_id, "device": "cuda"},
        headers={"content-type": NPY_MEDIA_TYPE},
    )
    assert detail_of(binary)[0]["loc"] == ["query", "device"]


@pytest.mark.gpu
@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs a CUDA device")
def test_cuda_predictions_agree_with_cpu(
    client: TestClient, model_id: str, tiny_predictor: Predictor
) -> None:
    q = configurations(tiny_predictor, 256, seed=9).tolist()
    answers = {
        device: client.post(
            "/predict",
            json={
                "model_id": model_id,
                "configurations": q,
                "device": device,
                "return_probabilities": True,
            },
        ).json()
        for device in ("cpu", "cuda")
    }
    assert answers["cuda"]["device"] == "cuda"
    np.testing.assert_allclose(
        answers["cuda"]["probability"], answers["cpu"]["probability"], atol=1e-4
    )


@pytest.mark.parametrize(
    ("raw_rows", "error_type", "loc"),
    [
        ("[[0, 0, 0, 0, 0, 0]]", "invalid_input", ["body", "configurations"]),
        ("[[0, 0, 0, 0, 0, 0, 0, 0]]", "invalid_input", ["body", "configurations"]),
        ("[[0, 0, 0, 0, 0, 0, 0], [0, 0]]", "ragged_configurations", ["body", "configurations"]),
        ("[[0, 0, 0, NaN, 0, 0, 0]]", "finite_number", ["body", "configurations", 0, 3]),
        ("[[0, 0, 0, Infinity, 0, 0, 0]]", "finite_number", ["body", "configurations", 0, 3]),
        ("[[0, 0, 0, -Infinity, 0, 0, 0]]", "finite_number", ["body", "configurations", 0, 3]),
        ("[[0, 0, 0, 1e309, 0, 0, 0]]", "finite_number", ["body", "configurations", 0, 3]),
        ('[[0, 0, "1.0", 0, 0, 0, 0]]', "float_type", ["body", "configurations", 0, 2]),
        ("[[0, 0, true, 0, 0, 0, 0]]", "float_type", ["body", "configurations", 0, 2]),
        ("[[0, 0, null, 0, 0, 0, 0]]", "float_type", ["body", "configurations", 0, 2]),
        ("[[0, 0, 0, 0, 0, 0, 4.0]]", "invalid_input", ["body", "configurations"]),
        ("[[0, 0, 0, 0, 0, 0, 1e7]]", "invalid_input", ["body", "configurations"]),
        ("[]", "too_short", ["body", "configurations"]),
        ('"abc"', "list_type", ["body", "configurations"]),
    ],
)
def test_bad_configurations_are_422_naming_field_and_reason(
    client: TestClient, model_id: str, raw_rows: str, error_type: str, loc: list[Any]
) -> None:
    body = f'{{"model_id": "{model_id}", "configurations": {raw_rows}}}'
    response = client.post("/predict", content=body, headers={"content-type": "application/json"})
    detail = detail_of(response)
    assert detail[0]["type"] == error_type, detail
    assert detail[0]["loc"] == loc
    assert detail[0]["msg"]


def test_limit_errors_name_the_row_and_joint(client: TestClient, model_id: str) -> None:
    rows = [[0.0] * 7, [0.0] * 6 + [4.0]]
    response = client.post("/predict", json={"model_id": model_id, "configurations": rows})
    msg = detail_of(response)[0]["msg"]
    assert "configurations[1][6]" in msg
    assert "limits" in msg


@pytest.mark.parametrize(
    ("body", "error_type"),
    [
        ({"threshold": 1.5}, "less_than_equal"),
        ({"threshold": "0.5"}, "float_type"),
        ({"device": "tpu"}, "literal_error"),
        ({"return_probabilities": "yes"}, "bool_type"),
        ({"batch": 3}, "extra_forbidden"),
    ],
)
def test_bad_options_are_422(
    client: TestClient, model_id: str, body: dict[str, Any], error_type: str
) -> None:
    payload = {"model_id": model_id, "configurations": [[0.0] * 7]} | body
    assert detail_of(client.post("/predict", json=payload))[0]["type"] == error_type


def test_batch_size_cap_and_unknown_model(client: TestClient, model_id: str) -> None:
    too_many = {"model_id": model_id, "configurations": [[0.0] * 7] * 501}
    assert detail_of(client.post("/predict", json=too_many))[0]["type"] == "too_long"
    binary = client.post(
        "/predict",
        content=npy(np.zeros((501, 7))),
        params={"model_id": model_id},
        headers={"content-type": NPY_MEDIA_TYPE},
    )
    assert detail_of(binary)[0]["type"] == "too_long"
    unknown = client.post("/predict", json={"model_id": UNKNOWN_MODEL, "configurations": [[0.0]]})
    assert unknown.status_code == 404
    assert UNKNOWN_MODEL in unknown.json()["detail"]
    assert (
        client.post("/predict", json={"model_id": "../x", "configurations": [[0.0]]}).status_code
        == 422
    )


def test_malformed_bodies_and_media_types(client: TestClient, model_id: str) -> None:
    json_type = {"content-type": "application/json"}
    assert detail_of(client.post("/predict", content=b"{not json", headers=json_type))
    assert detail_of(client.post("/predict", content=b"\xff\xfe\x00", headers=json_type))
    nested = b"[" * 10_000 + b"]" * 10_000
    assert client.post("/predict", content=nested, headers=json_type).status_code == 422
    text = client.post("/predict", content=b"hello", headers={"content-type": "text/plain"})
    assert text.status_code == 415
    assert "application/x-npy" in text.json()["detail"]
    with_query = client.post(
        "/predict",
        params={"device": "cpu"},
        json={"model_id": model_id, "configurations": [[0.0] * 7]},
    )
    assert detail_of(with_query)[0]["loc"] == ["query", "device"]


@pytest.mark.parametrize(
    ("payload", "params", "error_type"),
    [
        (b"definitely not npy", {}, "invalid_input"),
        (npy(np.zeros((3, 7), dtype=np.int64)), {}, "invalid_input"),
        (npy(np.zeros((2, 3, 7))), {}, "invalid_input"),
        (npy(np.zeros((0, 7))), {}, "invalid_input"),
        (npy(np.zeros((2, 5))), {}, "invalid_input"),
        (npy(np.full((2, 7), np.nan)), {}, "invalid_input"),
        (npy(np.zeros((2, 7))), {"threshold": "nan"}, "finite_number"),
        (npy(np.zeros((2, 7))), {"threshold": "2"}, "less_than_equal"),
        (npy(np.zeros((2, 7))), {"colour": "red"}, "extra_forbidden"),
    ],
)
def test_bad_binary_requests_are_422(
    client: TestClient,
    model_id: str,
    payload: bytes,
    params: dict[str, str],
    error_type: str,
) -> None:
    response = client.post(
        "/predict",
        content=payload,
        params={"model_id": model_id, **params},
        headers={"content-type": NPY_MEDIA_TYPE},
    )
    assert detail_of(response)[0]["type"] == error_type


def test_pickled_arrays_are_refused_without_unpickling(
    client: TestClient, model_id: str, tmp_path: Path
) -> None:
    marker = tmp_path / "pwned"
    buffer = io.BytesIO()
    np.save(buffer, np.array([Unpickled(marker)], dtype=object), allow_pickle=True)
    response = client.post(
        "/predict",
        content=buffer.getvalue(),
        params={"model_id": model_id},
        headers={"content-type": NPY_MEDIA_TYPE},
    )
    assert "pickle" in detail_of(response)[0]["msg"].lower()
    assert not marker.exists()


def test_concurrent_requests_are_batched_and_each_gets_its_own_answer(
    tiny_model: TinyModel, model_id: str, tiny_predictor: Predictor
) -> None:
    app = create_app(settings_for(tiny_model.root, max_wait_ms=50.0))
    inputs = [configurations(tiny_predictor, n, seed=100 + n) for n in range(1, 17)]

    async def main() -> tuple[list[httpx.Response], str]:
        async with app.router.lifespan_context(app):
            transport = httpx.ASGITransport(app=app)
            async with httpx.AsyncClient(transport=transport, base_url="http://test") as http:

                async def one(q: np.ndarray, binary: bool) -> httpx.Response:
                    if binary:
                        return await http.post(
                            "/predict",
                            content=npy(q),
                            params={"model_id": model_id, "return_probabilities": "true"},
                            headers={"content-type": NPY_MEDIA_TYPE},
                        )
                    return await http.post(
                        "/predict",
                        json={
                            "model_id": model_id,
                            "configurations": q.tolist(),
                            "return_probabilities": True,
                        },
                    )

                await one(inputs[0], binary=True)  # load the model before the burst
                answers = await asyncio.gather(
                    *(one(q, binary=i % 2 == 0) for i, q in enumerate(inputs))
                )
                metrics = (await http.get("/metrics")).text
        return list(answers), metrics

    answers, metrics = asyncio.run(main())
    for q, answer in zip(inputs, answers, strict=True):
        assert answer.status_code == 200, answer.text
        probability = answer.json()["probability"]
        assert len(probability) == len(q)
        np.testing.assert_allclose(probability, tiny_predictor.predict_proba(q), atol=1e-6)

    labels = {"model": model_id, "device": "cpu"}
    count = metric_sample(metrics, "deepcollide_batch_requests_count", labels)
    total = metric_sample(metrics, "deepcollide_batch_requests_sum", labels)
    assert total == 1 + len(inputs)  # every request was in exactly one batch
    assert count < total  # so at least one batch held more than one request
    single = metric_sample(metrics, "deepcollide_batch_requests_bucket", labels | {"le": "1.0"})
    assert single < count


def test_a_reloaded_model_gets_a_batcher_bound_to_it(
    tiny_model: TinyModel, writable_root: Path, tiny_predictor: Predictor
) -> None:
    """With room for one tiny_predictor, alternating models evicts each in turn: the evicted one's
    batcher is retired with it and the reloaded tiny_predictor gets its own."""
    root = writable_root
    other = "m-00000000000000c1"
    clone_model(root, tiny_model.model_id, other)
    q = configurations(tiny_predictor, 5, seed=4)
    expected = tiny_predictor.predict_proba(q)
    with serve(settings_for(root, model_cache_size=1)) as client:
        state = client.app.state.service  # type: ignore[attr-defined]
        for model_id in (tiny_model.model_id, other, tiny_model.model_id, other):
            body = {"model_id": model_id, "configurations": q.tolist()}
            answer = client.post("/predict", json=body | {"return_probabilities": True})
            assert answer.status_code == 200, answer.text
            np.testing.assert_allclose(answer.json()["probability"], expected, atol=1e-6)
            loaded = state.cache.get(model_id, "cpu")
            bound = state.batchers._batchers  # the pool's live (owner, batcher) entries
            assert [owner for owner, _ in bound.values()] == [loaded]


def test_predict_with_safety_uses_the_stored_threshold(
    client: TestClient, model_id: str, tiny_predictor: Predictor
) -> None:
    q = configurations(tiny_predictor, 50, seed=5).tolist()
    body = {"model_id": model_id, "configurations": q, "safety": 0.995}
    answer = client.post("/predict", json=body).json()
    stored = next(p for p in tiny_predictor.operating_points if p.target_tpr == 0.995)
    assert answer["threshold"] == pytest.approx(stored.threshold)
    assert answer["verified"] == 0


@pytest.mark.parametrize(
    ("extra", "field"),
    [({"safety": 0.97}, "safety"), ({"safety": 0.995, "threshold": 0.3}, "safety")],
)
def test_bad_safety_requests_are_422(
    client: TestClient, model_id: str, extra: dict[str, float], field: str
) -> None:
    body = {"model_id": model_id, "configurations": [[0.0] * 7], **extra}
    response = client.post("/predict", json=body)
    assert response.status_code == 422
    assert response.json()["detail"][0]["loc"] == ["body", field]


def test_verify_over_http_counts_verified_rows(
    client: TestClient, model_id: str, tiny_predictor: Predictor
) -> None:
    q = configurations(tiny_predictor, 300, seed=5)
    body = {"model_id": model_id, "configurations": q.tolist(), "verify": True}
    answer = client.post("/predict", json=body).json()
    assert answer["verified"] > 0
    serving = client.get(f"/models/{model_id}/metrics").json()["serving"]
    assert serving["verified_configurations"] == answer["verified"]
    assert "deepcollide_verified_configurations_total" in client.get("/metrics").text


def test_return_gradient_matches_finite_differences_of_the_logit(
    client: TestClient, model_id: str, tiny_predictor: Predictor
) -> None:
    q = configurations(tiny_predictor, 6, seed=21) * 0.8  # inside the limits by a margin
    body = {"model_id": model_id, "configurations": q.tolist(), "return_gradient": True}
    answer = client.post("/predict", json=body)
    assert answer.status_code == 200, answer.text
    gradient = np.asarray(answer.json()["gradient"])
    assert gradient.shape == (6, 7)
    h = 1e-3
    numeric = np.empty_like(gradient)
    for joint in range(7):
        step = np.zeros(7)
        step[joint] = h
        above = tiny_predictor.logit_gradient(q + step)[0]
        below = tiny_predictor.logit_gradient(q - step)[0]
        numeric[:, joint] = (above - below) / (2 * h)
    scale = np.abs(numeric).max()
    assert scale > 1e-3  # the logit does change with the joints: the comparison means something
    np.testing.assert_allclose(gradient, numeric, atol=0.02 * scale)
    plain = client.post("/predict", json=body | {"return_gradient": False}).json()
    assert plain["gradient"] is None
    assert plain["collision"] == answer.json()["collision"]


def test_gradient_is_refused_for_binary_bodies_with_the_reason(
    client: TestClient, model_id: str
) -> None:
    response = client.post(
        "/predict",
        content=npy(np.zeros((2, 7))),
        params={"model_id": model_id, "return_gradient": "true"},
        headers={"content-type": NPY_MEDIA_TYPE},
    )
    detail = detail_of(response)
    assert detail[0]["loc"] == ["query", "return_gradient"]
    assert "JSON" in detail[0]["msg"]


def test_a_json_syntax_error_says_its_reason_once(client: TestClient) -> None:
    response = client.post(
        "/predict", content=b'{"model_id": "x", ', headers={"content-type": "application/json"}
    )
    (error,) = detail_of(response)
    assert error["type"] == "json_invalid"
    assert "EOF while parsing" in error["msg"]
    assert error["msg"].count("EOF while parsing") == 1, error["msg"]
