"""`uncertified_terms` on `/predict` and `/predict/segments`: what the manifest's operating
point says is answered without a certificate of its own, null without a safety level."""

from __future__ import annotations

import json
import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import MANIFEST_FILE, Registry
from tests.helpers import TinyModel, clone_model, configurations, serve, settings_for

RARE = "m-00000000000000c1"
"""The tiny model with its 0.995 point's only term marked too rare to certify."""
OLD = "m-00000000000000c2"
"""The tiny model as stored before terms were certified: its points name no term."""
SHORT = "m-00000000000000c3"
"""The tiny model with its 0.995 point not certified."""


def _edit_points(root: Path, source: str, model_id: str, edit: Callable[[dict], None]) -> None:
    target = clone_model(root, source, model_id)
    manifest = json.loads((target / MANIFEST_FILE).read_text())
    for point in manifest["evaluation"]["operating_points"]:
        edit(point)
    (target / MANIFEST_FILE).write_text(json.dumps(manifest))


def _at_995(change: dict[str, Any]) -> Callable[[dict], None]:
    return lambda point: point.update(change) if point["target_tpr"] == 0.995 else None


@pytest.fixture(scope="module")
def root(tiny_model: TinyModel, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("uncertified") / "registry"
    shutil.copytree(tiny_model.root, root)
    source = tiny_model.model_id
    _edit_points(root, source, RARE, _at_995({"terms_too_rare_to_certify": ["arm0-env"]}))
    _edit_points(root, source, OLD, lambda point: point.pop("terms_too_rare_to_certify", None))
    _edit_points(root, source, SHORT, _at_995({"threshold": None, "labels_to_certify": 90_000}))
    return root


@pytest.fixture
def http(root: Path) -> Iterator[TestClient]:
    with serve(settings_for(root)) as client:
        yield client


def _both_routes(http: TestClient, model_id: str, q: np.ndarray, **options: Any) -> list[Any]:
    """`uncertified_terms` of `/predict` and of `/predict/segments` on the same options."""
    segments = np.stack([q[:5], q[5:10]], axis=1).tolist()
    bodies = {
        "/predict": {"configurations": q.tolist()},
        "/predict/segments": {"segments": segments},
    }
    answers = [
        http.post(route, json={"model_id": model_id, **body, **options})
        for route, body in bodies.items()
    ]
    for answer in answers:
        assert answer.status_code == 200, answer.text
    return [answer.json()["uncertified_terms"] for answer in answers]


def test_the_answers_name_the_terms_the_manifest_leaves_uncertified(
    root: Path, http: TestClient, tiny_model: TinyModel
) -> None:
    predictor = Predictor.load(Registry(root), tiny_model.model_id)
    q = configurations(predictor, 10, seed=3)
    point = next(p for p in predictor.operating_points if p.target_tpr == 0.995)
    assert point.threshold is not None and point.terms_too_rare_to_certify == []
    assert _both_routes(http, tiny_model.model_id, q, safety=0.995) == [[], []]
    assert _both_routes(http, tiny_model.model_id, q) == [None, None]  # no safety level asked
    assert _both_routes(http, RARE, q, safety=0.995) == [["arm0-env"], ["arm0-env"]]
    assert _both_routes(http, RARE, q, safety=0.99) == [[], []]  # other levels as stored
    assert _both_routes(http, OLD, q, safety=0.995) == [["arm0-env"], ["arm0-env"]]
    assert Predictor.load(Registry(root), RARE).uncertified_terms(0.995) == ["arm0-env"]


def test_a_level_the_overall_calibration_cannot_certify_stays_a_422(http: TestClient) -> None:
    body = {"model_id": SHORT, "configurations": [[0.0] * 7], "safety": 0.995}
    response = http.post("/predict", json=body)
    assert response.status_code == 422, response.text
    (detail,) = response.json()["detail"]
    assert detail["loc"] == ["body", "safety"] and "90000" in detail["msg"]
