"""`DatasetSpec.labelled_rows_upper_bound`: the most rows labelling can ask PyBullet for, which
the service caps; it must hold for the top-up that really runs."""

from __future__ import annotations

import numpy as np

from deepcollide_core.labeling import term_top_up
from deepcollide_core.spec import DatasetSpec, LabelledRows, TrainingRequest, resolve_scene
from tests.helpers import one_arm_scene


def test_a_term_that_never_gets_enough_positives_labels_exactly_the_top_up_bound() -> None:
    """term_positives out of reach: the top-up runs to its limit, which is the bound."""
    dataset = {"train": 10, "test": 0, "calibration": 10, "term_positives": 200_000}
    request = TrainingRequest.model_validate(
        {"scene": one_arm_scene().model_dump(), "dataset": dataset}
    )
    bound = request.dataset.labelled_rows_upper_bound()
    assert bound == LabelledRows(train=10, test=0, calibration=10, top_up=300)
    short = np.ones((10, 1), dtype=bool)  # the one term has 10 positives of the 200 000 wanted
    top_up = term_top_up(request, resolve_scene(request.scene), short)
    assert top_up is not None and top_up.labelled == bound.top_up


def test_a_budget_counts_its_largest_round_and_no_top_up_counts_none() -> None:
    budgeted = DatasetSpec(train=1_000, budget={"seconds": 60.0, "max_train": 50_000})
    assert budgeted.labelled_rows_upper_bound().train == 50_000
    off = DatasetSpec(term_positives=0).labelled_rows_upper_bound()
    assert off.top_up == 0 and off.total == off.train + off.test + off.calibration


def test_an_uploaded_dataset_asks_pybullet_for_nothing() -> None:
    uploaded = DatasetSpec.model_validate({"from": "d-0123456789abcdef", "train": 1_000})
    assert uploaded.labelled_rows_upper_bound().total == 0
