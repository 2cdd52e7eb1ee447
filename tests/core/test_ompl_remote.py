"""The remote edge checker against the app in-process (ASGI, through Starlette's TestClient, an
httpx client): the same answers as the local predictor, through OMPL's validators too."""

from __future__ import annotations

import os
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from fastapi.testclient import TestClient

if os.environ.get("CI") != "true":  # CI installs the extra (ompl, coal): there a missing one fails
    pytest.importorskip("ompl")
    pytest.importorskip("coal")

from deepcollide_core.planners import (
    ModelEdges,
    RemoteEdges,
    ServiceError,
    plan,
    space_information,
    state,
)
from deepcollide_core.predictor import Predictor
from tests.helpers import TinyModel, configurations, serve, settings_for

URL = "http://testserver"


@pytest.fixture(scope="module")
def app(tiny_model: TinyModel) -> Iterator[TestClient]:
    with serve(settings_for(tiny_model.root)) as client:
        yield client


@pytest.mark.parametrize(
    "options", [{"threshold": 0.54}, {"safety": 0.995}, {"verify": True}], ids=str
)
def test_remote_answers_are_the_local_ones(
    app: TestClient, tiny_model: TinyModel, tiny_predictor: Predictor, options: dict[str, Any]
) -> None:
    remote = RemoteEdges(URL, tiny_model.model_id, http=app, **options)
    local = ModelEdges(tiny_predictor, **options)
    np.testing.assert_array_equal(remote.lower, local.lower)
    np.testing.assert_array_equal(remote.upper, local.upper)
    q = configurations(tiny_predictor, 12, seed=4)
    for start, end in zip(q[:-1], q[1:], strict=True):
        assert remote.first_collision(start, end) == local.first_collision(start, end)
        assert remote.is_free(start) == local.is_free(start)
    assert (remote.configurations, remote.verified) == (local.configurations, local.verified)
    si = space_information(remote)
    assert si.checkMotion(state(si, q[0]), state(si, q[1])) == (
        local.first_collision(q[0], q[1]) is None
    )


def test_a_planner_plans_through_the_service(
    app: TestClient, tiny_model: TinyModel, tiny_predictor: Predictor
) -> None:
    remote = RemoteEdges(URL, tiny_model.model_id, http=app, verify=True)
    free = [q for q in configurations(tiny_predictor, 40, seed=6) if remote.is_free(q)]
    result = plan(space_information(remote), free[0], free[1], budget=20.0)
    assert result.path is not None, result.status
    local = ModelEdges(tiny_predictor, verify=True)
    edges = zip(result.path[:-1], result.path[1:], strict=True)
    assert all(local.first_collision(a, b) is None for a, b in edges)


def test_the_services_refusals_are_errors_naming_them(
    app: TestClient, tiny_model: TinyModel
) -> None:
    with pytest.raises(ServiceError, match="404"):
        RemoteEdges(URL, "m-0000000000000000", http=app)
    remote = RemoteEdges(URL, tiny_model.model_id, http=app, safety=0.5)
    with pytest.raises(ServiceError, match="422.*safety"):
        remote.is_free(np.zeros(remote.dof))
