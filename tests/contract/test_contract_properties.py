"""Properties of the serving core on a real trained model (hypothesis).

`Predictor`: any finite (B, dof) array inside the joint limits gives B probabilities in
[0, 1], the same on every call and the same whatever the batch around a row; anything else —
a non-finite value, a joint past its limit, any other shape, non-numbers — raises
`InvalidInput` naming what is wrong (never a torch shape error). `MicroBatcher`: however
requests arrive and coalesce, each caller gets exactly its own rows' answers.
"""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor
from functools import partial
from typing import Any

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import array_shapes, arrays

from deepcollide_core.errors import InvalidInput
from deepcollide_core.predictor import Predictor
from service.batcher import MicroBatcher
from tests.helpers import submit_staggered

pytestmark = pytest.mark.timeout(240)

PROPERTY_SETTINGS = settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
DOF = 7  # tests.helpers.tiny_request(): one Kuka iiwa


@pytest.fixture(scope="module")
def predictor(tiny_predictor: Predictor) -> Predictor:
    """The tiny model's predictor, whose dof the strategies below are drawn for."""
    assert tiny_predictor.dof == DOF
    return tiny_predictor


def unit_rows(max_rows: int = 1024) -> st.SearchStrategy[np.ndarray]:
    """(B, dof) arrays of fractions of each joint's range, 1 <= B <= max_rows."""
    return st.integers(1, max_rows).flatmap(
        lambda b: arrays(np.float64, (b, DOF), elements=st.floats(0.0, 1.0))
    )


def inside(predictor: Predictor, fractions: np.ndarray) -> np.ndarray:
    return predictor.lower + fractions * (predictor.upper - predictor.lower)


@PROPERTY_SETTINGS
@given(fractions=unit_rows(), as_float32=st.booleans(), row=st.integers(0, 1023))
def test_any_valid_batch_gives_deterministic_probabilities(
    predictor: Predictor, fractions: np.ndarray, as_float32: bool, row: int
) -> None:
    q = inside(predictor, fractions)
    q = q.astype(np.float32) if as_float32 else q
    first = predictor.predict_proba(q)
    assert first.shape == (len(q),) and first.dtype == np.float32
    assert np.all((first >= 0.0) & (first <= 1.0))
    np.testing.assert_array_equal(predictor.predict_proba(q), first)
    i = row % len(q)  # a row's answer does not depend on the batch around it
    np.testing.assert_allclose(predictor.predict_proba(q[i : i + 1]), first[i : i + 1], atol=1e-6)


@PROPERTY_SETTINGS
@given(
    fractions=unit_rows(64),
    where=st.tuples(st.integers(0, 63), st.integers(0, DOF - 1)),
    bad=st.sampled_from([np.nan, np.inf, -np.inf]),
)
def test_a_non_finite_value_is_invalid_input_naming_it(
    predictor: Predictor, fractions: np.ndarray, where: tuple[int, int], bad: float
) -> None:
    q = inside(predictor, fractions)
    row, joint = where[0] % len(q), where[1]
    q[row, joint] = bad
    with pytest.raises(
        InvalidInput, match=rf"configurations\[{row}\]\[{joint}\] is not a finite number"
    ):
        predictor.predict_proba(q)


@PROPERTY_SETTINGS
@given(
    fractions=unit_rows(64),
    where=st.tuples(st.integers(0, 63), st.integers(0, DOF - 1)),
    excess=st.floats(1e-5, 1e6),
    above=st.booleans(),
)
def test_a_joint_past_its_limit_is_invalid_input_naming_it(
    predictor: Predictor,
    fractions: np.ndarray,
    where: tuple[int, int],
    excess: float,
    above: bool,
) -> None:
    q = inside(predictor, fractions)
    row, joint = where[0] % len(q), where[1]
    q[row, joint] = predictor.upper[joint] + excess if above else predictor.lower[joint] - excess
    with pytest.raises(InvalidInput, match=rf"configurations\[{row}\]\[{joint}\] = .* limits"):
        predictor.predict_proba(q)


def wrong_shape(shape: tuple[int, ...]) -> bool:
    return not (len(shape) == 2 and shape[1] == DOF and shape[0] >= 1)


@PROPERTY_SETTINGS
@given(
    q=arrays(
        st.sampled_from([np.float32, np.float64]),
        array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=9).filter(wrong_shape),
        elements=st.floats(-1.0, 1.0, width=32),
    )
)
def test_any_other_shape_is_invalid_input_not_a_torch_error(
    predictor: Predictor, q: np.ndarray
) -> None:
    with pytest.raises(InvalidInput, match=r"shape \(n, 7\)"):
        predictor.predict_proba(q)


@pytest.mark.parametrize(
    "q",
    [
        [[0.0] * DOF, [0.0] * (DOF - 1)],
        [["a"] * DOF],
        [[None] * DOF],
        [[{}] * DOF],
        "0, 0, 0, 0, 0, 0, 0",
    ],
    ids=["ragged", "strings", "nones", "dicts", "a-string"],
)
def test_non_numbers_are_invalid_input(predictor: Predictor, q: Any) -> None:
    with pytest.raises(InvalidInput):
        predictor.predict_proba(q)


@settings(max_examples=25, deadline=None)
@given(
    requests=st.lists(unit_rows(64), min_size=1, max_size=10),
    delays=st.lists(st.sampled_from([0.0, 0.0, 0.0005, 0.002]), min_size=10, max_size=10),
    cap=st.integers(1, 256),
    wait_ms=st.sampled_from([0.0, 1.0, 5.0]),
)
def test_micro_batched_answers_equal_the_unbatched_predictor(
    predictor: Predictor,
    requests: list[np.ndarray],
    delays: list[float],
    cap: int,
    wait_ms: float,
) -> None:
    inputs = [predictor.validate(inside(predictor, fractions)) for fractions in requests]
    formed: list[int] = []

    async def main(executor: ThreadPoolExecutor) -> list[np.ndarray]:
        batcher = MicroBatcher(
            partial(predictor.predict_proba, validated=True),
            executor=executor,
            max_batch_configurations=cap,
            max_wait_s=wait_ms / 1e3,
            max_queue_requests=len(inputs),
            on_batch=lambda requests, configurations, seconds: formed.append(requests),
        )
        return await submit_staggered(batcher, inputs, delays)

    with ThreadPoolExecutor(2) as executor:
        answers = asyncio.run(main(executor))
    assert sum(formed) == len(inputs)  # every request in exactly one forward pass
    for q, answer in zip(inputs, answers, strict=True):
        assert answer.shape == (len(q),)
        assert np.all((answer >= 0.0) & (answer <= 1.0))
        np.testing.assert_allclose(answer, predictor.predict_proba(q, validated=True), atol=1e-6)
