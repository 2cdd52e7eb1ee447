"""Schemathesis over the service's own OpenAPI schema, against a real `python -m service`.

Every operation gets generated requests, valid and invalid (positive and negative modes):
no answer may be a 5xx, every answer must match the schema the route declares (status codes,
error bodies, content types) and no request may hang past the client's timeout. Half of the
JSON predict bodies are pointed at the real model so generated configurations reach the
predictor instead of stopping at "unknown model". Jobs go to Redis database 15 with no worker
listening, so accepted training requests stay queued and the queue cap (429) is exercised.
"""

from __future__ import annotations

import os
from collections.abc import Iterator

import pytest
import schemathesis
from hypothesis import HealthCheck, given, settings
from hypothesis.errors import Unsatisfiable
from schemathesis import APIOperation, GenerationMode
from schemathesis.checks import not_a_server_error
from schemathesis.core.failures import FailureGroup
from schemathesis.core.result import Ok
from schemathesis.specs.openapi.checks import (
    content_type_conformance,
    negative_data_rejection,
    response_headers_conformance,
    response_schema_conformance,
    status_code_conformance,
)
from schemathesis.specs.openapi.schemas import OpenApiSchema

from tests.fault.processes import ServiceProcess, StartService
from tests.helpers import API_KEY, TinyModel, flushed_database, redis_url

pytestmark = [pytest.mark.timeout(300), pytest.mark.slow]

EXAMPLES = int(os.environ.get("DEEPCOLLIDE_FUZZ_EXAMPLES", "25"))
"""Examples per operation and mode; 25 keeps the run near a minute on 2 cores (the reference
checklist asks ≥ 100 per operation: `DEEPCOLLIDE_FUZZ_EXAMPLES=100`)."""
REQUEST_TIMEOUT_S = 10.0
"""Far above any legitimate answer here (the slowest is a 2048² scene rendering): a request
that takes longer counts as a hang."""

CHECKS = [
    not_a_server_error,
    status_code_conformance,
    content_type_conformance,
    response_headers_conformance,
    response_schema_conformance,
    negative_data_rejection,
]
"""Everything but `positive_data_acceptance`: a schema cannot say that a quaternion has unit
length or that a URDF exists, so schema-valid requests can rightly be refused with a 422."""


@pytest.fixture(scope="module")
def server(tiny_service: StartService) -> Iterator[ServiceProcess]:
    env = {
        "DEEPCOLLIDE_API_KEY": API_KEY,
        "DEEPCOLLIDE_REDIS_URL": redis_url("contract"),
        "DEEPCOLLIDE_QUEUE": "fuzz",
        "DEEPCOLLIDE_MAX_QUEUED_JOBS": "2",
        "DEEPCOLLIDE_MAX_BODY_BYTES": str(256 * 1024),
    }
    with flushed_database(redis_url("contract")), tiny_service("contract-fuzz", env) as running:
        yield running


@pytest.fixture(scope="module")
def api_schema(server: ServiceProcess) -> OpenApiSchema:
    schema = schemathesis.openapi.from_url(f"{server.url}/openapi.json")
    schema.config.update(headers={"X-API-Key": API_KEY}, request_timeout=REQUEST_TIMEOUT_S)
    schema.config.generation.update(
        modes=[GenerationMode.POSITIVE, GenerationMode.NEGATIVE], max_examples=EXAMPLES
    )
    return schema


def fuzz(operation: APIOperation, mode: GenerationMode, model_id: str) -> int:
    """Run `EXAMPLES` generated requests against one operation; returns how many were sent."""
    sent = 0

    @settings(
        max_examples=EXAMPLES,
        deadline=None,
        database=None,
        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much],
    )
    @given(case=operation.as_strategy(generation_mode=mode))
    def call(case: schemathesis.Case) -> None:
        nonlocal sent
        sent += 1
        if case.path == "/predict" and isinstance(case.body, dict) and sent % 2:
            case.body["model_id"] = model_id
        case.call_and_validate(checks=CHECKS)

    call()
    return sent


@pytest.mark.parametrize("mode", [GenerationMode.POSITIVE, GenerationMode.NEGATIVE])
def test_no_server_error_and_every_answer_matches_the_schema(
    api_schema: OpenApiSchema, tiny_model: TinyModel, mode: GenerationMode
) -> None:
    """Each operation in turn (schemathesis' lazy pytest loader does not run on pytest 9, so
    hypothesis drives each operation's strategy directly); every failure is collected."""
    failures: dict[str, str] = {}
    sent: dict[str, int] = {}
    for result in api_schema.get_all_operations():
        assert isinstance(result, Ok), f"the service's own schema is invalid: {result.err()}"
        operation = result.ok()
        label = f"{operation.method.upper()} {operation.path}"
        try:
            sent[label] = fuzz(operation, mode, tiny_model.model_id)
        except Unsatisfiable:
            assert mode is GenerationMode.NEGATIVE  # nothing in this operation can be negated
        except (Exception, FailureGroup) as exc:  # every operation's failures, not the first
            failures[label] = f"{type(exc).__name__}: {exc}"[:3000]
    print(f"schemathesis {mode.value}: {sum(sent.values())} requests over {len(sent)} operations")
    assert len(sent) + len(failures) >= 10
    assert not failures, "\n\n".join(f"{label}: {error}" for label, error in failures.items())
