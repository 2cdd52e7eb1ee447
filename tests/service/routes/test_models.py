"""`GET /models`, `GET /models/{id}`, its metrics, and `DELETE /models/{id}`."""

from __future__ import annotations

import json
import time
from pathlib import Path

from fastapi.testclient import TestClient

from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import MANIFEST_FILE
from tests.helpers import (
    UNKNOWN_MODEL,
    configurations,
    serve,
    settings_for,
    tiny_request,
)


def test_models_list_read_and_metrics(
    client: TestClient, model_id: str, tiny_predictor: Predictor
) -> None:
    listed = client.get("/models").json()
    assert [m["model_id"] for m in listed] == [model_id]
    manifest = client.get(f"/models/{model_id}").json()
    for key in ("scene_id", "request", "sizes", "versions", "sha256", "joint_limits"):
        assert key in manifest
    assert client.get(f"/models/{UNKNOWN_MODEL}").status_code == 404
    assert client.get(f"/models/{UNKNOWN_MODEL}/metrics").status_code == 404

    before = client.get(f"/models/{model_id}/metrics").json()
    assert before["serving"]["requests"] == 0
    assert before["serving"]["latency_ms"]["p50"] is None
    for n in (1, 5, 9):
        q = configurations(tiny_predictor, n, seed=n)
        answer = client.post("/predict", json={"model_id": model_id, "configurations": q.tolist()})
        assert answer.status_code == 200
    metrics = client.get(f"/models/{model_id}/metrics").json()
    assert metrics["evaluation"] == manifest["evaluation"]
    assert {"accuracy", "tpr", "tnr", "confusion"} <= set(metrics["evaluation"])
    serving = metrics["serving"]
    assert (serving["requests"], serving["configurations"]) == (3, 15)
    assert serving["by_device"]["cpu"]["requests"] == 3
    latency = serving["latency_ms"]
    assert 0 < latency["p50"] <= latency["p95"] <= latency["p99"]


def test_delete_removes_the_model_and_unloads_it(
    writable_root: Path, model_id: str, tiny_predictor: Predictor
) -> None:
    q = configurations(tiny_predictor, 3).tolist()
    with serve(settings_for(writable_root)) as client:
        assert client.post("/predict", json={"model_id": model_id, "configurations": q}).is_success
        assert client.delete(f"/models/{model_id}").json() == {
            "model_id": model_id,
            "deleted": True,
        }
        assert client.get(f"/models/{model_id}").status_code == 404
        gone = client.post("/predict", json={"model_id": model_id, "configurations": q})
        assert gone.status_code == 404
        assert client.delete(f"/models/{model_id}").status_code == 404
        assert client.get("/models").json() == []


def test_manifests_keep_what_they_hold_and_refuse_other_versions(
    writable_root: Path, model_id: str, tiny_predictor: Predictor
) -> None:
    root = writable_root
    path = root / "models" / model_id / MANIFEST_FILE
    written = json.loads(path.read_text())
    old = {k: v for k, v in written.items() if k != "schema_version"} | {"note": {"by": "hand"}}
    path.write_text(json.dumps(old))
    q = configurations(tiny_predictor, 3).tolist()
    body = {"model_id": model_id, "configurations": q}
    with serve(settings_for(root)) as client:
        assert client.get(f"/models/{model_id}").json() == old  # read as version 1, unchanged
        assert client.get("/models").json() == [old]
        assert client.post("/predict", json=body).status_code == 200
    path.write_text(json.dumps(written | {"schema_version": 2}))
    with serve(settings_for(root)) as client:
        for refused in (client.get(f"/models/{model_id}"), client.post("/predict", json=body)):
            assert refused.status_code == 409
            assert "schema version 2" in refused.json()["detail"]
        assert client.get("/models").json() == []


def test_a_reserved_model_id_answers_pending_with_its_job_until_published(
    writable_root: Path,
) -> None:
    request = tiny_request(seed=31).model_dump(mode="json")
    with serve(settings_for(writable_root)) as client:
        created = client.post("/scenes", json=request).json()
        pending = client.get(f"/models/{created['model_id']}")
        assert pending.status_code == 202, pending.text
        body = pending.json()
        assert body["status"] == "pending" and body["model_id"] == created["model_id"]
        assert body["job"]["job_id"] == created["job_id"]
        assert body["job"]["status"] in ("queued", "started")
        deadline = time.monotonic() + 120
        while client.get(f"/jobs/{created['job_id']}").json()["status"] != "finished":
            assert time.monotonic() < deadline
            time.sleep(0.2)
        published = client.get(f"/models/{created['model_id']}")
        assert published.status_code == 200
        assert published.json()["job_id"] == created["job_id"]
        assert client.get(f"/models/{UNKNOWN_MODEL}").status_code == 404
