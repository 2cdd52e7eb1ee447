"""A links model with term margins: requests naming a safety level get the margined answers,
the others the model's plain ones, through `/predict` and `/predict/segments`."""

from __future__ import annotations

import json
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
import torch
from fastapi.testclient import TestClient

from deepcollide_core.pipeline import run_training
from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import MANIFEST_FILE, Registry
from tests.helpers import clone_model, serve, settings_for, two_arm_request

pytestmark = pytest.mark.slow

MARGINED = "m-000000000000a1a1"
PLAIN = "m-000000000000a1a2"
PLAIN_BF16 = "m-000000000000a1a3"
MARGINS = {"arm0-arm1": 0.03, "arm0-env": 0.01}


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A small links model, cloned as `MARGINED` with `MARGINS` in its stored config."""
    root = tmp_path_factory.mktemp("margins") / "registry"
    request = two_arm_request(
        {"train": 800, "test": 200, "calibration": 2000, "seed": 5},
        {"kind": "deepcollide-links", "params": {"epochs": 2, "hidden": 32}},
    )
    source = run_training(request, Registry(root))
    target = clone_model(root, source, MARGINED)
    manifest = json.loads((target / MANIFEST_FILE).read_text())
    manifest["model_config"]["head"]["term_margins"] = MARGINS
    (target / MANIFEST_FILE).write_text(json.dumps(manifest))
    return root


@pytest.fixture
def http(root: Path) -> Iterator[TestClient]:
    with serve(settings_for(root)) as client:
        yield client


def test_safety_requests_answer_with_the_term_margins(root: Path, http: TestClient) -> None:
    predictor = Predictor.load(Registry(root), MARGINED)
    assert predictor.safety_module is not predictor.module
    rng = np.random.default_rng(9)
    q = rng.uniform(predictor.lower, predictor.upper, (200, predictor.dof))
    plain, margined = predictor.predict_proba(q), predictor.predict_proba(q, margined=True)
    assert (margined >= plain - 1e-6).all() and (margined > plain + 1e-3).any()
    body = {"model_id": MARGINED, "configurations": q.tolist(), "return_probabilities": True}
    default = http.post("/predict", json=body).json()
    np.testing.assert_allclose(default["probability"], plain, atol=1e-5)
    safe = http.post("/predict", json=body | {"safety": 0.99})
    assert safe.status_code == 200, safe.text
    np.testing.assert_allclose(safe.json()["probability"], margined, atol=1e-5)
    assert safe.json()["collision"] == (margined >= safe.json()["threshold"]).tolist()

    segments = np.stack([q[:20], q[20:40]], axis=1)
    for options in ({}, {"safety": 0.99}):
        answer = http.post(
            "/predict/segments",
            json={"model_id": MARGINED, "segments": segments.tolist(), **options},
        )
        assert answer.status_code == 200, answer.text
        expected = predictor.check_segments(segments, **options)  # type: ignore[arg-type]
        assert answer.json()["free"] == expected.free.tolist()


def test_a_model_without_margins_answers_alike_at_every_level(root: Path) -> None:
    """Alike in float32; a model served in bfloat16 answers its safety levels in the dtype
    they were certified in."""
    for model_id, dtype in ((PLAIN, "float32"), (PLAIN_BF16, "bfloat16")):
        target = clone_model(root, MARGINED, model_id)
        manifest = json.loads((target / MANIFEST_FILE).read_text())
        manifest["model_config"]["head"]["term_margins"] = {}
        manifest["evaluation"]["serving_dtype"]["dtype"] = dtype
        (target / MANIFEST_FILE).write_text(json.dumps(manifest))
    predictor = Predictor.load(Registry(root), PLAIN)
    assert predictor.safety_module is predictor.module  # one serving path, not two
    served_bf16 = Predictor.load(Registry(root), PLAIN_BF16)
    assert served_bf16.safety_module is not served_bf16.module
    assert {p.dtype for p in served_bf16.safety_module.parameters()} == {torch.float32}
    assert torch.bfloat16 in {p.dtype for p in served_bf16.module.parameters()}
    q = np.random.default_rng(4).uniform(predictor.lower, predictor.upper, (300, predictor.dof))
    np.testing.assert_array_equal(
        served_bf16.predict_proba(q, margined=True), predictor.predict_proba(q, margined=True)
    )
