"""`POST /scenes`, `GET /scenes/{id}` and its image, and the ids the routes accept."""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

import pytest
from fastapi.testclient import TestClient

from deepcollide_core.registry import Registry
from deepcollide_core.spec import TrainingRequest, resolve_scene
from tests.helpers import (
    TinyModel,
    detail_of,
    flushed_database,
    redis_url,
    serve,
    settings_for,
    tiny_request,
)


def test_create_scene_trains_in_process_and_publishes(tmp_path: Path) -> None:
    request = {
        "scene": {"generate": {"robots": 1, "obstacles": 2, "seed": 3}},
        "dataset": {"train": 200, "test": 50, "seed": 0},
        "model": {"kind": "deepcollide", "params": {"epochs": 1, "hidden": 32, "frequencies": 2}},
    }
    with serve(settings_for(tmp_path)) as client:
        created = client.post("/scenes", json=request)
        assert created.status_code == 202, created.text
        body = created.json()
        parsed = TrainingRequest.model_validate(request)
        assert body["model_id"] == parsed.model_id
        assert body["scene_id"] == resolve_scene(parsed.scene).scene_id

        scene = client.get(f"/scenes/{body['scene_id']}")
        assert scene.status_code == 200
        explicit = scene.json()
        assert explicit["dof"] == 7
        assert len(explicit["scene"]["robots"]) == 1
        assert len(explicit["scene"]["obstacles"]) == 2
        assert "position" in explicit["scene"]["obstacles"][0]
        lower, upper = explicit["joint_limits"]["lower"], explicit["joint_limits"]["upper"]
        assert len(lower) == len(upper) == 7
        assert all(lo < hi for lo, hi in zip(lower, upper, strict=True))

        deadline = time.monotonic() + 180
        job: dict[str, Any] = {}
        while time.monotonic() < deadline:
            job = client.get(f"/jobs/{body['job_id']}").json()
            assert job["status"] in ("queued", "started", "finished"), job
            if job["status"] == "finished":
                break
            time.sleep(0.2)
        assert job["status"] == "finished"
        assert job["progress"] == 1.0
        assert job["model_id"] == body["model_id"]
        manifest = client.get(f"/models/{body['model_id']}").json()
        assert manifest["scene_id"] == body["scene_id"]

        again = client.post("/scenes", json=request)  # already published: accepted, done at once
        assert again.status_code == 202
        assert again.json()["model_id"] == body["model_id"]
        deadline = time.monotonic() + 30
        while client.get(f"/jobs/{again.json()['job_id']}").json()["status"] != "finished":
            assert time.monotonic() < deadline
            time.sleep(0.05)


def test_unknown_job_scene_and_bad_ids(client: TestClient) -> None:
    assert client.get("/jobs/no-such-job").status_code == 404
    assert client.get("/scenes/s-0000000000000000").status_code == 404
    assert client.get("/scenes/s-0000000000000000/image").status_code == 404
    assert detail_of(client.get("/scenes/not-a-scene"))[0]["loc"] == ["path", "scene_id"]
    assert detail_of(client.get("/models/not-an-id"))[0]["loc"] == ["path", "model_id"]


def test_scene_image_is_a_png(client: TestClient, tiny_model: TinyModel) -> None:
    scene_id = Registry(tiny_model.root).list_scenes()[0]
    image = client.get(f"/scenes/{scene_id}/image", params={"width": 64, "height": 48})
    assert image.status_code == 200
    assert image.headers["content-type"] == "image/png"
    assert image.content.startswith(b"\x89PNG\r\n\x1a\n")
    assert detail_of(client.get(f"/scenes/{scene_id}/image", params={"width": 99999}))


@pytest.mark.parametrize(
    ("change", "loc_start"),
    [
        ({"model": {"kind": "deepcollide", "params": {"epochs": 1, "typo": 3}}}, "body"),
        ({"model": {"kind": "boosted-trees"}}, "body"),
        ({"dataset": {"train": "200"}}, "body"),
        ({"dataset": {"train": 1_000_000, "test": 100_000}}, "body"),
        ({"extra": 1}, "body"),
    ],
)
def test_bad_training_requests_are_422(
    client: TestClient, change: dict[str, Any], loc_start: str
) -> None:
    body = tiny_request().model_dump(mode="json") | change
    detail = detail_of(client.post("/scenes", json=body))
    assert detail[0]["loc"][0] == loc_start


def test_nan_in_a_scene_is_422_not_500(client: TestClient) -> None:
    body = json.dumps(tiny_request().model_dump(mode="json")).replace(
        '"position": [0.45', '"position": [NaN'
    )
    assert "NaN" in body
    detail = detail_of(
        client.post("/scenes", content=body, headers={"content-type": "application/json"})
    )
    assert "finite_number" in [item["type"] for item in detail]  # among the union's branches


def test_training_queue_cap_answers_429_with_retry_after(tiny_model: TinyModel) -> None:
    with flushed_database(redis_url("service")):
        settings = settings_for(
            tiny_model.root, redis_url=redis_url("service"), queue="service-test", max_queued_jobs=2
        )
        with serve(settings) as client:
            # No worker listens on this queue, so accepted jobs stay queued.
            answers = [
                client.post("/scenes", json=tiny_request(seed=seed).model_dump(mode="json"))
                for seed in (11, 12, 13)
            ]
            assert [a.status_code for a in answers] == [202, 202, 429]
            assert answers[2].headers["retry-after"] == "1"
            assert client.get(f"/jobs/{answers[0].json()['job_id']}").json()["status"] == "queued"
            # A published model does not count against the cap (its job has nothing to do).
            published = client.post("/scenes", json=tiny_request().model_dump(mode="json"))
            assert published.status_code == 202
            assert published.json()["model_id"] == tiny_model.model_id


def test_cells_are_accepted_by_the_learned_kinds_and_unsafe_mesh_paths_are_422(
    tmp_path: Path,
) -> None:
    cell = {"robots": 1, "obstacles": 2, "arrangement": "cell-points", "points": 500, "seed": 1}
    request = {
        "scene": {"generate": cell},
        "dataset": {"train": 200, "test": 50, "calibration": 200},
        "model": {"kind": "deepcollide", "params": {"epochs": 1, "hidden": 32, "frequencies": 2}},
    }
    with serve(settings_for(tmp_path)) as client:
        created = client.post("/scenes", json=request)
        assert created.status_code == 202, created.text
        scene = resolve_scene(TrainingRequest.model_validate(request).scene)
        assert created.json()["scene_id"] == scene.scene_id
        (cloud,) = scene.obstacles
        assert cloud.shape == "points"
        pairs = client.post("/scenes", json={**request, "model": {"kind": "deepcollide-links"}})
        assert pairs.status_code == 202, pairs.text  # the object network learns the cloud
        assert pairs.json()["scene_id"] == scene.scene_id
        escaping = {
            "robots": [{"urdf": "kuka_iiwa/model.urdf"}],
            "obstacles": [{"shape": "mesh", "mesh": "../secrets.obj", "position": [1, 0, 0]}],
        }
        bad = client.post("/scenes", json={**request, "scene": escaping})
        assert bad.status_code == 422
        assert "inside pybullet_data" in bad.text
