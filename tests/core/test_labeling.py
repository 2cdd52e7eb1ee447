"""The labeler: seeded rows, the uniform test split, and the spawn pool's equal answers."""

from __future__ import annotations

import numpy as np
import pytest

from deepcollide_core.dataset import Dataset
from deepcollide_core.errors import InvalidInput
from deepcollide_core.labeling import (
    TERM_TOP_UP_FACTOR,
    Labeler,
    Rows,
    label_options,
    split_sampling,
    term_top_up,
)
from deepcollide_core.sampling import uniform
from deepcollide_core.spec import TrainingRequest, resolve_scene
from tests.helpers import tiny_request, two_arm_request


def top_up_request(term_positives: int) -> TrainingRequest:
    """The two-arm scene (several OR-terms) with a 1,000-row calibration split and no test
    split, wanting `term_positives` positives per term: the request the top-up tests label."""
    return two_arm_request(
        {"train": 10, "test": 0, "calibration": 1000, "term_positives": term_positives}
    )


def test_the_test_split_is_uniform_whatever_the_training_sampling() -> None:
    dataset = tiny_request().dataset.model_copy(update={"sampling": "rejection"})
    assert split_sampling(dataset, "train") == "rejection"
    assert split_sampling(dataset, "test") == "uniform"
    assert Rows.of(dataset, "test", 0, 10).sampling == "uniform"
    blocks = Rows.of(dataset, "train", 500, 2600).blocks()
    assert [(b.start, b.stop) for b in blocks] == [(500, 1000), (1000, 2000), (2000, 2600)]


def test_a_uniform_split_draws_the_configurations_it_labels() -> None:
    """`Rows.configurations` is what the top-up draws without labelling: the very rows
    `Labeler.rows` labels there, across block boundaries; rejection rows exist only labelled."""
    request = tiny_request()
    scene = resolve_scene(request.scene)
    rows = Rows.of(request.dataset, "calibration", 1500, 3700)
    with Labeler(scene, label_options(request), workers=1) as labeler:
        labelled = labeler.rows(rows)
        drawn = rows.configurations(labeler.lower, labeler.upper)
    assert drawn.shape == labelled.q.shape and np.array_equal(drawn, labelled.q)
    train = request.dataset.model_copy(update={"sampling": "rejection"})
    with pytest.raises(InvalidInput, match="need their labels"):
        Rows.of(train, "train", 0, 10).configurations(labeler.lower, labeler.upper)


def test_pool_labels_equal_in_process_labels() -> None:
    request = tiny_request()
    scene = resolve_scene(request.scene)
    with Labeler(scene, label_options(request), workers=2) as pooled:
        rows = pooled.rows(Rows.of(request.dataset, "train", 500, 2600))  # ≥ PARALLEL_MIN_ROWS
        q = uniform(np.random.default_rng(3), pooled.lower, pooled.upper, 2100)
        chosen = pooled.configurations(q)
        assert pooled._pool is not None  # both went through the process pool
    with Labeler(scene, label_options(request), workers=1) as local:
        expected = [
            local.rows(Rows.of(request.dataset, "train", 500, 2600)),
            local.configurations(q),
        ]
        assert local._pool is None
    for got, want in zip([rows, chosen], expected, strict=True):
        assert isinstance(got, Dataset) and len(got) == len(want)
        assert np.array_equal(got.q, want.q) and np.array_equal(got.y, want.y)
        assert np.array_equal(got.terms, want.terms)


def test_term_top_up_adds_calibration_stream_rows_for_the_short_terms_only() -> None:
    request = top_up_request(term_positives=150)
    scene = resolve_scene(request.scene)
    with Labeler(scene, label_options(request), workers=1) as labeler:
        split = labeler.rows(Rows.of(request.dataset, "calibration", 0, 1000))
        counts = split.terms.sum(axis=0)
        short = (counts > 0) & (counts < 150)
        assert short.any() and not short.all()  # the scene has both kinds of term
        top_up = term_top_up(request, scene, split.terms)
        assert top_up is not None and 0 < top_up.labelled <= TERM_TOP_UP_FACTOR * 1000
        stream = labeler.rows(Rows.of(request.dataset, "calibration", 1000, 1000 + top_up.labelled))
    assert not top_up.joins[:, ~short].any()  # a term with enough positives gets none
    assert np.array_equal(top_up.joins, top_up.rows.terms.astype(bool) & top_up.joins)
    kept = {row.tobytes() for row in stream.q[(stream.terms[:, short] == 1).any(axis=1)]}
    assert {row.tobytes() for row in top_up.rows.q} <= kept  # the stream's own rows, no others
    reached = counts + top_up.joins.sum(axis=0)
    assert ((reached >= 150) | ~short).all() or top_up.labelled == TERM_TOP_UP_FACTOR * 1000
    # nothing to do: enough positives everywhere, or the top-up turned off
    assert term_top_up(request, scene, np.ones((1000, 3), dtype=np.uint8)) is None
    off = request.model_copy(
        update={"dataset": request.dataset.model_copy(update={"term_positives": 0})}
    )
    assert term_top_up(off, scene, split.terms) is None


def test_term_top_up_counts_only_the_configurations_that_count() -> None:
    """With `counts_for` (the model's unproven configurations, in the pipeline), only counting
    positives join a term's certification, and a short term is topped up until it has enough
    of those."""
    request = top_up_request(term_positives=150)
    scene = resolve_scene(request.scene)

    def counts_for(q: np.ndarray) -> np.ndarray:
        return q[:, 0] > 0.0  # half of the configurations, a function of the configuration

    with Labeler(scene, label_options(request), workers=1) as labeler:
        split = labeler.rows(Rows.of(request.dataset, "calibration", 0, 1000))
        scene_lower, scene_upper = labeler.lower, labeler.upper
    counting = split.terms & counts_for(split.q)[:, None]
    every = term_top_up(request, scene, split.terms)
    top_up = term_top_up(request, scene, counting, counts_for)
    assert every is not None and top_up is not None and not top_up.overall.any()
    assert counts_for(top_up.rows.q[top_up.joins.any(axis=1)]).all()
    assert top_up.drawn >= every.drawn  # fewer positives count: at least as many rows
    # only the drawn rows that count cost a PyBullet label
    drawn = Rows.of(request.dataset, "calibration", 1000, 1000 + top_up.drawn)
    assert top_up.labelled == counts_for(drawn.configurations(scene_lower, scene_upper)).sum()
    assert 0 < top_up.labelled < top_up.drawn and every.labelled == every.drawn
    counts = counting.sum(axis=0)
    short = (counts > 0) & (counts < 150)
    reached = counts + top_up.joins.sum(axis=0)
    assert ((reached >= 150) | ~short).all() or top_up.drawn == TERM_TOP_UP_FACTOR * 1000
    # the overall certification is topped up too while it is short of counting positives
    overall = int(counting.any(axis=1).sum())
    wanted = overall + 400
    both = term_top_up(request, scene, counting, counts_for, overall_positives=wanted)
    assert both is not None and both.drawn >= top_up.drawn
    joined = both.rows.rows(both.overall)
    assert (joined.y == 1).all() and counts_for(joined.q).all()
    assert overall + len(joined) >= wanted or both.drawn == TERM_TOP_UP_FACTOR * 1000


def test_the_parts_of_a_top_up_label_disjoint_rows_within_their_share() -> None:
    """Two parts of the calibration stream (term margins fitted on one, certified on the
    other) label different chunks after the split, each at most half the cap, and each
    counts only its own positives: what one labels does not depend on the other's rows."""
    request = top_up_request(term_positives=400)
    scene = resolve_scene(request.scene)
    with Labeler(scene, label_options(request), workers=1) as labeler:
        split = labeler.rows(Rows.of(request.dataset, "calibration", 0, 1000))
    halves = split.rows(slice(0, 500)), split.rows(slice(500, None))
    parts = []
    for index, half in enumerate(halves):
        part = term_top_up(request, scene, half.terms, part=(index, 2))
        assert part is not None
        parts.append(part)
    seen = [{row.tobytes() for row in part.rows.q} for part in parts]
    assert not seen[0] & seen[1] and not seen[0] & {row.tobytes() for row in split.q}
    for part, half in zip(parts, halves, strict=True):
        assert 0 < part.labelled <= TERM_TOP_UP_FACTOR * 1000 // 2
        reached = half.terms.sum(axis=0) + part.joins.sum(axis=0)
        short = (half.terms.sum(axis=0) > 0) & (half.terms.sum(axis=0) < 400)
        assert ((reached >= 400) | ~short).all() or part.labelled == TERM_TOP_UP_FACTOR * 500
    alone = term_top_up(request, scene, halves[1].terms, part=(1, 2))
    assert alone is not None and np.array_equal(alone.rows.q, parts[1].rows.q)  # on its own
