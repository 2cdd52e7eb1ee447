"""A training request's model id: the content hash its model is published and reused under."""

import itertools

from deepcollide_core.spec import TrainingRequest

SCENE = {"generate": {"robots": 1, "obstacles": 2, "seed": 3}}
DATASET: dict[str, object] = {"train": 500, "test": 100, "calibration": 400, "term_positives": 0}


def _id(model: dict[str, object] | None, dataset: dict[str, object] | None = None) -> str:
    body: dict[str, object] = {"scene": SCENE}
    if model is not None:
        body["model"] = model
    if dataset is not None:
        body["dataset"] = dataset
    return TrainingRequest.model_validate(body).model_id


def test_two_kinds_with_equal_parameters_never_share_an_id() -> None:
    """Every dataset field named, so no kind-dependent default tells the kinds apart: only the
    kind does (the pair kind's `{"epochs": 1}` once came back as the paper network's model)."""
    kinds = ["deepcollide", "deepcollide-links", "deepcollide-composite"]
    ids = {kind: _id({"kind": kind, "params": {"epochs": 1}}, DATASET) for kind in kinds}
    assert len(set(ids.values())) == len(kinds), ids
    for a, b in itertools.combinations(["fastron", "spheres", *kinds], 2):
        assert _id({"kind": a}, DATASET) != _id({"kind": b}, DATASET)


def test_the_default_kind_is_hashed_by_name_and_the_paper_network_keeps_its_old_id() -> None:
    assert _id(None) == _id({"kind": "deepcollide-links"})
    assert _id({"kind": "deepcollide"}) == _id({"kind": "deepcollide", "params": {}})
    assert _id({"kind": "deepcollide"}) != _id(None)
