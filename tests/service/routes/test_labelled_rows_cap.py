"""The per-request cap on PyBullet labels (`max_labelled_rows`): it counts every labelled split
and the calibration top-up, and the defaults of every kind fit under it.

The accepted requests go to Redis (database 12) on a queue no worker listens on, so their jobs
stay queued: nothing labels 200 000 rows here.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path
from typing import Any, get_args

import pytest
from fastapi.testclient import TestClient

from deepcollide_core.spec import ModelKind, TrainingRequest
from service.settings import ServiceSettings
from tests.helpers import detail_of, flushed_database, redis_url, serve, settings_for, unique_queue

DEFAULT_CAP: int = ServiceSettings.model_fields["max_labelled_rows"].default
README_REQUEST: dict[str, Any] = {
    "scene": {"generate": {"robots": 3, "obstacles": 25, "arrangement": "default", "seed": 0}}
}
"""The README's first example: only a scene, so the default model and its default dataset."""
AT_CAP = {"train": 375_000, "test": 5_000, "calibration": 20_000}
"""375 000 + 5 000 + 20 000 + 30 × 20 000 top-up = 1 000 000: exactly the default cap, though
train + test alone is 380 000."""


@pytest.fixture
def queued_only(tmp_path: Path) -> Iterator[TestClient]:
    """The app on default settings but for a Redis job backend that no worker serves."""
    with flushed_database(redis_url("service")):
        settings = settings_for(tmp_path, redis_url=redis_url("service"), queue=unique_queue())
        with serve(settings) as client:
            yield client


def test_the_readme_default_request_is_accepted_on_default_settings(
    queued_only: TestClient,
) -> None:
    created = queued_only.post("/scenes", json=README_REQUEST)
    assert created.status_code == 202, created.text
    body = created.json()
    assert body["model_id"] == TrainingRequest.model_validate(README_REQUEST).model_id
    assert queued_only.get(f"/jobs/{body['job_id']}").json()["status"] == "queued"


@pytest.mark.parametrize("kind", [None, *get_args(ModelKind)])
def test_every_kinds_default_dataset_fits_the_default_cap(kind: str | None) -> None:
    body = README_REQUEST | ({} if kind is None else {"model": {"kind": kind}})
    rows = TrainingRequest.model_validate(body).dataset.labelled_rows_upper_bound()
    assert rows.calibration > 0 and rows.top_up > 0  # the defaults calibrate and top up
    assert rows.total <= DEFAULT_CAP, rows.breakdown()


def test_a_request_at_the_cap_is_accepted_and_one_row_more_is_422(
    queued_only: TestClient,
) -> None:
    scene = {"generate": {"robots": 1, "obstacles": 2, "seed": 0}}
    at_cap = queued_only.post("/scenes", json={"scene": scene, "dataset": AT_CAP})
    assert at_cap.status_code == 202, at_cap.text

    over = {**AT_CAP, "train": AT_CAP["train"] + 1}
    (error,) = detail_of(queued_only.post("/scenes", json={"scene": scene, "dataset": over}))
    assert error["loc"] == ["body", "dataset"] and error["type"] == "too_large"
    assert (
        "train 375001 + test 5000 + calibration 20000 + top-up ≤ 600000 = 1000001" in (error["msg"])
    )
    assert f"at most {DEFAULT_CAP}" in error["msg"]


def test_a_sweep_cell_over_the_cap_is_422(queued_only: TestClient) -> None:
    """A cell's dataset calibrates with the defaults (20 000 rows, topped up to 30×)."""
    sweep = {"scenes": {"robots": [1], "obstacles": [2]}, "dataset": {"train": [300, 375_001]}}
    (error,) = detail_of(queued_only.post("/sweeps", json=sweep))
    assert error["loc"] == ["body", "dataset"] and error["type"] == "too_large"
    assert "= 1000001" in error["msg"] and f"at most {DEFAULT_CAP}" in error["msg"]
