"""`POST /predict/segments`: answers checked against PyBullet along the same edges, both body
forms, the typed client, and every refusal (shape, NaN, limits, point cap, safety, verify)."""

from __future__ import annotations

import json
import math
import shutil
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

from deepcollide_core.predictor import Predictor
from deepcollide_core.registry import MANIFEST_FILE
from deepcollide_core.simulation import CollisionWorld
from service.client import DeepCollideClient
from tests.helpers import (
    NPY_MEDIA_TYPE,
    TinyModel,
    clone_model,
    detail_of,
    npy,
    one_arm_scene,
    serve,
    settings_for,
)

EXACT_MODEL = "m-00000000000000e1"
"""The tiny model with no verify band and one uncertified safety target: its verified answers
are PyBullet's on every point."""
RESOLUTION = 0.05
THROUGH_THE_BOX = (np.zeros(7), np.array([0, 1.6, 0, 0, 0, 0, 0.0]))
"""The shoulder swings the arm forward through the box in front of it and out again: both
ends free, the middle colliding (one_arm_scene)."""
CLEAR = (np.zeros(7), np.array([0, 0, 0, 0.5, 0, 0, 0.0]))
"""The elbow bends half a radian with the arm upright: free all along."""


def exact_clone(root: Path, source: str) -> None:
    """`EXACT_MODEL`: the source's weights; its manifest without a verify band (verified
    mode then re-checks every point) and with the 0.999 target uncertified."""
    target = clone_model(root, source, EXACT_MODEL)
    manifest = json.loads((target / MANIFEST_FILE).read_text())
    evaluation = manifest["evaluation"]
    evaluation["verification_band"] = None
    for point in evaluation["operating_points"]:
        if point["target_tpr"] == 0.999:
            point.update(threshold=None, positives=12, labels_to_certify=60_000)
    (target / MANIFEST_FILE).write_text(json.dumps(manifest))


@pytest.fixture(scope="module")
def root(tiny_model: TinyModel, tmp_path_factory: pytest.TempPathFactory) -> Path:
    copy = tmp_path_factory.mktemp("segments") / "registry"
    shutil.copytree(tiny_model.root, copy)
    exact_clone(copy, tiny_model.model_id)
    return copy


@pytest.fixture
def http(root: Path) -> Iterator[TestClient]:
    with serve(settings_for(root, max_segment_points=2_000)) as client:
        yield client


def segments_body(model_id: str, segments: Any, **options: Any) -> dict[str, Any]:
    return {"model_id": model_id, "segments": np.asarray(segments).tolist(), **options}


def first_contact(start: np.ndarray, end: np.ndarray, steps: int = 2_000) -> float:
    """The fraction along start → end of PyBullet's first contact, on a 0.08 % grid."""
    fractions = np.linspace(0.0, 1.0, steps + 1)
    with CollisionWorld(one_arm_scene()) as world:
        hits = world.label(start + fractions[:, None] * (end - start)).collision.astype(bool)
    assert hits.any(), "the segment never touches the box: the test scene changed"
    return float(fractions[np.argmax(hits)])


def test_a_segment_through_an_obstacle_collides_where_pybullet_first_reports_contact(
    http: TestClient,
) -> None:
    body = segments_body(EXACT_MODEL, [THROUGH_THE_BOX, CLEAR], verify=True)
    answer = http.post("/predict/segments", json=body)
    assert answer.status_code == 200, answer.text
    result = answer.json()
    expected_points = (math.ceil(1.6 / RESOLUTION) + 1) + (math.ceil(0.5 / RESOLUTION) + 1)
    assert result["configurations"] == expected_points
    assert result["verified"] == expected_points  # no band: PyBullet answered every point
    assert result["free"] == [False, True]
    assert result["first_collision"][1] is None
    step = RESOLUTION / 1.6  # one resolution step, as a fraction of this segment
    truth = first_contact(*THROUGH_THE_BOX)
    assert truth <= result["first_collision"][0] < truth + step + 1e-9

    binary = http.post(
        "/predict/segments",
        content=npy(np.stack([np.stack(THROUGH_THE_BOX), np.stack(CLEAR)])),
        params={"model_id": EXACT_MODEL, "verify": "true", "resolution": str(RESOLUTION)},
        headers={"content-type": NPY_MEDIA_TYPE},
    )
    assert binary.status_code == 200, binary.text
    assert {k: v for k, v in binary.json().items() if k != "latency_ms"} == {
        k: v for k, v in result.items() if k != "latency_ms"
    }


def test_answers_are_the_predictors_and_the_client_types_them(
    root: Path, tiny_model: TinyModel, tiny_predictor: Predictor
) -> None:
    rng = np.random.default_rng(11)
    segments = rng.uniform(tiny_predictor.lower, tiny_predictor.upper, (20, 2, 7)) * 0.3
    uncertified = tiny_predictor.uncertified_terms(0.995)
    with serve(settings_for(root)) as http:
        dc = DeepCollideClient("http://testserver", http_client=http)
        for binary in (True, False):
            for earliest in (True, False):  # False: any colliding point, as the walk finds it
                expected = tiny_predictor.check_segments(
                    segments, 0.1, safety=0.995, earliest=earliest
                )
                answer = dc.check_segments(
                    tiny_model.model_id,
                    segments,
                    0.1,
                    safety=0.995,
                    earliest=earliest,
                    binary=binary,
                )
                assert answer.free.dtype == np.bool_
                np.testing.assert_array_equal(answer.free, expected.free)
                assert answer.first_collision == pytest.approx(expected.first_collision)
                assert answer.configurations == expected.configurations
                assert answer.threshold == pytest.approx(expected.threshold)
                assert answer.verified == 0
                assert answer.uncertified_terms == uncertified


@pytest.mark.parametrize(
    ("segments", "error_type", "loc", "says"),
    [
        ([[[0.0] * 6, [0.0] * 6]], "invalid_input", ["body", "segments"], "(m, 2, 7)"),
        ([[[0.0] * 7]], "too_short", ["body", "segments", 0], ""),
        ([[[0.0] * 7] * 3], "too_long", ["body", "segments", 0], ""),
        ([[[0.0] * 7, [0.0] * 6 + [4.0]]], "invalid_input", ["body", "segments"], "limits"),
        (
            [[[0.0] * 7, [0.0] * 7], [[0.0] * 6, [0.0] * 6]],
            "invalid_input",
            ["body", "segments"],
            "",
        ),
        ([], "too_short", ["body", "segments"], ""),
    ],
)
def test_bad_segments_are_422_naming_field_and_reason(
    http: TestClient, segments: Any, error_type: str, loc: list[Any], says: str
) -> None:
    detail = detail_of(
        http.post("/predict/segments", json={"model_id": EXACT_MODEL, "segments": segments})
    )
    assert detail[0]["type"] == error_type, detail
    assert detail[0]["loc"] == loc
    assert says in detail[0]["msg"]


def test_non_finite_numbers_and_bad_options_are_422(http: TestClient) -> None:
    nan = f'{{"model_id": "{EXACT_MODEL}", "segments": [[[0,0,0,NaN,0,0,0],[0,0,0,0,0,0,0]]]}}'
    response = http.post(
        "/predict/segments", content=nan, headers={"content-type": "application/json"}
    )
    assert detail_of(response)[0]["type"] == "finite_number"
    base = segments_body(EXACT_MODEL, [CLEAR])
    cases: list[tuple[dict[str, Any], str]] = [
        ({"resolution": 0.0}, "greater_than_equal"),
        ({"resolution": "0.05"}, "float_type"),
        ({"resolution": 7.0}, "less_than_equal"),
        ({"threshold": 0.5, "safety": 0.995}, "invalid_input"),
        ({"colour": "red"}, "extra_forbidden"),
    ]
    for options, error_type in cases:
        detail = detail_of(http.post("/predict/segments", json=base | options))
        assert detail[0]["type"] == error_type, (options, detail)
    binary = http.post(
        "/predict/segments",
        content=npy(np.full((1, 2, 7), np.nan)),
        params={"model_id": EXACT_MODEL},
        headers={"content-type": NPY_MEDIA_TYPE},
    )
    assert "not a finite number" in detail_of(binary)[0]["msg"]
    flat = http.post(
        "/predict/segments",
        content=npy(np.zeros((2, 7))),
        params={"model_id": EXACT_MODEL},
        headers={"content-type": NPY_MEDIA_TYPE},
    )
    assert "(m, 2, dof)" in detail_of(flat)[0]["msg"]


def test_the_point_cap_is_a_422_naming_the_setting(http: TestClient) -> None:
    fine = segments_body(EXACT_MODEL, [THROUGH_THE_BOX], resolution=0.0005)  # 3 201 points
    detail = detail_of(http.post("/predict/segments", json=fine))
    assert detail[0]["type"] == "too_long"
    assert "3201 configurations" in detail[0]["msg"]
    assert "2000" in detail[0]["msg"] and "DEEPCOLLIDE_MAX_SEGMENT_POINTS" in detail[0]["msg"]
    tiniest = segments_body(EXACT_MODEL, [THROUGH_THE_BOX], resolution=1e-4)
    assert detail_of(http.post("/predict/segments", json=tiniest))[0]["type"] == "too_long"


def test_an_uncertified_safety_target_says_what_would_certify_it(http: TestClient) -> None:
    body = segments_body(EXACT_MODEL, [CLEAR], safety=0.999)
    detail = detail_of(http.post("/predict/segments", json=body))
    assert detail[0]["loc"] == ["body", "safety"]
    assert "60000" in detail[0]["msg"] and EXACT_MODEL in detail[0]["msg"]
    unknown = http.post("/predict/segments", json=segments_body("m-0000000000000000", [CLEAR]))
    assert unknown.status_code == 404
