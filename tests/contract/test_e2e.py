"""The whole system as a user runs it: real Redis, `python -m worker`, `python -m service`.

A small scene is posted over HTTP, trained by the worker through RQ, and then asked about fresh
configurations that PyBullet labels here: the model must beat the majority rule, and the
serving metrics (JSON and Prometheus) must show the traffic.
"""

from __future__ import annotations

from pathlib import Path

import httpx
import numpy as np
import pytest

from deepcollide_core.sampling import uniform
from deepcollide_core.scene import Scene
from deepcollide_core.simulation import CollisionWorld
from service.client import DeepCollideClient
from tests.fault.processes import service, worker
from tests.helpers import flushed_database, redis_url

pytestmark = pytest.mark.slow

REDIS_URL = redis_url("e2e")
QUEUE = "e2e"
REQUEST = {
    "scene": {
        "robots": [{"urdf": "kuka_iiwa/model.urdf", "base_position": [0, 0, 0]}],
        "obstacles": [
            {"shape": "box", "half_extents": [0.15, 0.15, 0.15], "position": [0.5, 0.0, 0.5]},
            {"shape": "sphere", "radius": 0.15, "position": [-0.3, 0.4, 0.7]},
        ],
    },
    "dataset": {"train": 3000, "test": 500, "seed": 3},
    "model": {"kind": "deepcollide", "params": {"epochs": 8, "hidden": 64, "frequencies": 4}},
}


@pytest.mark.timeout(600)
def test_train_through_rq_and_predict_over_http(tmp_path: Path) -> None:
    registry = tmp_path / "registry"
    env = {"DEEPCOLLIDE_QUEUE": QUEUE}
    with (
        flushed_database(REDIS_URL),
        worker(REDIS_URL, QUEUE, registry, tmp_path / "logs"),
        service(registry, tmp_path / "logs", env | {"DEEPCOLLIDE_REDIS_URL": REDIS_URL}) as api,
        DeepCollideClient(api.url, timeout=60) as client,
    ):
        created = client.create_scene(REQUEST)
        seen: list[float] = []
        job = client.wait(
            created["job_id"],
            timeout=500,
            poll=0.5,
            on_progress=lambda i: seen.append(i["progress"]),
        )
        assert job["status"] == "finished" and job["model_id"] == created["model_id"]
        assert seen == sorted(seen) and seen[-1] == 1.0

        scene = client.scene(created["scene_id"])
        lower = np.asarray(scene["joint_limits"]["lower"])
        upper = np.asarray(scene["joint_limits"]["upper"])
        q = uniform(np.random.default_rng(99), lower, upper, 600)
        with CollisionWorld(Scene.model_validate(scene["scene"])) as world:
            truth = world.label(q).collision.astype(bool)
        predicted = client.predict(job["model_id"], q)  # binary .npy body
        predicted_json = client.predict(job["model_id"], q, binary=False)
        assert np.array_equal(predicted, predicted_json)
        accuracy = float((predicted == truth).mean())
        majority = max(truth.mean(), 1 - truth.mean())
        assert accuracy > majority + 0.03, (accuracy, majority)

        metrics = client.metrics(job["model_id"])
        assert metrics["serving"]["requests"] == 2
        assert metrics["serving"]["configurations"] == 1200
        assert metrics["serving"]["latency_ms"]["p50"] > 0
        assert metrics["evaluation"]["test_size"] == 500
        exposition = httpx.get(f"{api.url}/metrics", timeout=10).text
        counted = [
            line
            for line in exposition.splitlines()
            if line.startswith("deepcollide_predicted_configurations_total{")
            and job["model_id"] in line
        ]
        assert len(counted) == 1 and counted[0].endswith(" 1200.0")
