"""The API-key guard on the mutating routes."""

from __future__ import annotations

import logging
import shutil
from pathlib import Path

import pytest

from tests.helpers import (
    API_KEY,
    TETRAHEDRON,
    TinyModel,
    serve,
    settings_for,
    tiny_request,
)


def test_mutating_endpoints_need_the_api_key(
    tiny_model: TinyModel, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    root = tmp_path / "registry"
    shutil.copytree(tiny_model.root, root)
    body = tiny_request(seed=21).model_dump(mode="json")
    caplog.set_level(logging.DEBUG)
    with serve(settings_for(root, api_key=API_KEY)) as client:
        for headers in ({}, {"X-API-Key": "wrong"}, {"X-API-Key": API_KEY + "x"}):
            refused = client.post("/scenes", json=body, headers=headers)
            assert refused.status_code == 401
            assert "X-API-Key" in refused.json()["detail"]
            assert (
                client.delete(f"/models/{tiny_model.model_id}", headers=headers).status_code == 401
            )
            assert client.post("/meshes", content=TETRAHEDRON, headers=headers).status_code == 401
        stored = client.post("/meshes", content=TETRAHEDRON, headers={"X-API-Key": API_KEY})
        assert stored.status_code == 201
        assert client.get(f"/meshes/{stored.json()['mesh']}").status_code == 200
        assert client.get("/models").status_code == 200  # reads stay open
        assert client.get(f"/models/{tiny_model.model_id}").status_code == 200
        deleted = client.delete(f"/models/{tiny_model.model_id}", headers={"X-API-Key": API_KEY})
        assert deleted.status_code == 200
    assert API_KEY not in caplog.text


def test_reads_need_a_key_when_a_read_key_is_set(tiny_model: TinyModel) -> None:
    read_key = "planner-read-4c1d"
    model = tiny_model.model_id
    reads = [
        ("GET", "/models", None),
        ("GET", f"/models/{model}", None),
        ("GET", f"/models/{model}/metrics", None),
        ("GET", f"/scenes/{tiny_request().scene.scene_id}", None),  # type: ignore[union-attr]
        ("POST", "/predict", {"model_id": model, "configurations": [[0.0] * 7]}),
        ("POST", "/predict/segments", {"model_id": model, "segments": [[[0.0] * 7] * 2]}),
    ]
    settings = settings_for(tiny_model.root, api_key=API_KEY, read_api_key=read_key)
    with serve(settings) as client:
        for method, path, body in reads:
            for headers in ({}, {"X-API-Key": "wrong"}):
                refused = client.request(method, path, json=body, headers=headers)
                assert refused.status_code == 401, (path, headers)
            for key in (read_key, API_KEY):  # the admin key opens reads too
                allowed = client.request(method, path, json=body, headers={"X-API-Key": key})
                assert allowed.status_code == 200, (path, allowed.text)
        for probe in ("/healthz", "/readyz", "/readyz/training", "/metrics", "/docs"):
            assert client.get(probe).status_code == 200, probe
        body = tiny_request(seed=22).model_dump(mode="json")
        assert client.post("/scenes", json=body, headers={"X-API-Key": read_key}).status_code == 401
