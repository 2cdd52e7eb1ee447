"""Term margins: a hard OR-term gets its own clearance margin, and the others keep theirs."""

from __future__ import annotations

import numpy as np
import pytest

from deepcollide_core.calibration import calibrate
from deepcollide_core.models.links import LOGIT_METRES
from deepcollide_core.termmargins import (
    MARGIN_BASE_TARGET,
    certified_margin,
    choose_term_margins,
)

NAMES = ["arm0-env", "arm1-env", "arm0-arm1"]


def test_certified_margin_is_the_clearance_the_bound_needs() -> None:
    clearance = -np.linspace(0.001, 0.05, 1000)
    margin = certified_margin(clearance, 0.99)
    assert margin is not None
    caught = int((clearance <= margin).sum())
    assert 990 <= caught < 1000  # a few misses still certify 99 % on 1 000 positives
    assert certified_margin(clearance[:100], 0.99) is None  # too few for a 95 % bound


def _scene(rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Per-term predicted clearance (n, 3) and labels (n, 3) of 40 000 calibration rows:
    arm0-env collides often and is learned well; arm0-arm1 is rare and a few of its
    positives are predicted 9 mm clear."""
    n = 40_000
    terms = np.zeros((n, 3), dtype=np.uint8)
    terms[: n // 4, 0] = 1
    terms[n // 4 : n // 4 + 600, 2] = 1
    clearance = rng.uniform(0.002, 0.2, (n, 3))  # free: at least 2 mm clear
    clearance[:, 2] += 0.05  # the two arms are rarely near each other
    for t in range(3):
        positive = terms[:, t] == 1
        clearance[positive, t] = -rng.uniform(0.0005, 0.03, positive.sum())
    rare = np.flatnonzero(terms[:, 2])
    clearance[rare[:8], 2] = 0.009
    return clearance, terms


def test_a_hard_rare_term_gets_its_margin_and_free_space_is_kept() -> None:
    clearance, terms = _scene(np.random.default_rng(0))
    y = terms.max(axis=1)
    overall = clearance[y == 1].min(axis=1)
    positives = [clearance[terms[:, t] == 1] for t in range(3)]
    margins = choose_term_margins(overall, positives, NAMES)
    base = certified_margin(overall, MARGIN_BASE_TARGET)
    assert base is not None
    assert set(margins) == {"arm0-arm1"}  # arm0-env needs no more; arm1-env never collides
    assert margins["arm0-arm1"] == pytest.approx(0.009 - base)

    def point(margin: np.ndarray) -> dict:
        prob = 1 / (1 + np.exp((clearance - margin).min(axis=1) / LOGIT_METRES))
        result = calibrate((prob, y, terms), NAMES, None)
        return next(p for p in result["operating_points"] if p["target_tpr"] == 0.995)

    plain = point(np.zeros(3))
    margined = point(np.array([margins.get(name, 0.0) for name in NAMES]))
    for p in (plain, margined):
        terms_at = p["calibration"]["terms"]
        assert terms_at["arm0-arm1"]["tpr_lower_bound"] >= p["term_target_tpr"]
        assert p["tpr_lower_bound"] >= 0.995
    # one threshold for all calls every row within 9 mm colliding; the margin, only arm0-arm1's
    assert plain["calibration"]["tnr"] < 0.97
    assert margined["calibration"]["tnr"] > 0.999


def test_a_positive_another_term_catches_needs_no_margin() -> None:
    clearance, terms = _scene(np.random.default_rng(1))
    rare = np.flatnonzero(terms[:, 2])[:8]
    clearance[rare, 0] = -0.01  # the rare pair's misses all collide with the obstacles too
    terms[rare, 0] = 1
    y = terms.max(axis=1)
    positives = [clearance[terms[:, t] == 1] for t in range(3)]
    assert choose_term_margins(clearance[y == 1].min(axis=1), positives, NAMES) == {}
