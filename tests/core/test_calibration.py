import math

import numpy as np
import pytest
from scipy.stats import beta, binom

from deepcollide_core.calibration import (
    CONFIDENCE,
    TERM_TPR_TARGET,
    band_performance,
    bound_confidence,
    calibrate,
    certified_band,
    certified_threshold,
    labels_to_certify,
    lower_bound,
    operating_point,
    planner_bounds,
    upper_bound,
)
from deepcollide_core.predictor import Predictor
from deepcollide_core.simulation import CollisionWorld


def test_clopper_pearson_bounds_match_the_binomial() -> None:
    # the lower bound p of k successes in n is where P(X >= k | p) = 1 - confidence
    k, n = 190, 200
    p = lower_bound(k, n)
    assert binom.sf(k - 1, n, p) == pytest.approx(1 - CONFIDENCE, abs=1e-9)
    q = upper_bound(3, 1000)
    assert binom.cdf(3, 1000, q) == pytest.approx(1 - CONFIDENCE, abs=1e-9)
    assert lower_bound(0, 10) == 0.0 and upper_bound(10, 10) == 1.0
    # n successes of n: p^n = 1 - confidence
    assert lower_bound(100, 100) == pytest.approx((1 - CONFIDENCE) ** (1 / 100))


def test_labels_to_certify_is_the_zero_miss_sample_size() -> None:
    needed = labels_to_certify(0.995, positive_rate=0.5)
    positives = math.ceil(needed * 0.5)
    assert lower_bound(positives, positives) >= 0.995
    assert lower_bound(positives - 2, positives - 2) < 0.995


def test_certified_threshold_allows_only_the_misses_the_bound_permits() -> None:
    rng = np.random.default_rng(0)
    prob = rng.random(4000)
    positive = np.ones(4000, dtype=bool)
    threshold = certified_threshold(prob, positive, 0.99)
    assert threshold is not None
    caught = int((prob >= threshold).sum())
    assert lower_bound(caught, 4000) >= 0.99
    assert lower_bound(caught - 1, 4000) < 0.99  # one more miss would break the bound
    assert certified_threshold(prob[:100], positive[:100], 0.999) is None


def test_operating_point_refuses_what_it_cannot_certify() -> None:
    rng = np.random.default_rng(1)
    y = (rng.random(500) < 0.5).astype(np.uint8)
    prob = np.clip(0.6 * y + rng.normal(0.2, 0.1, 500), 0, 1)
    terms = y[:, None].copy()
    point = operating_point(prob, y, terms, ["arm0-env"], 0.999)
    assert point["threshold"] is None
    needed = labels_to_certify(0.999, float(y.mean()), bound_confidence(1))
    assert point["labels_to_certify"] == needed


def test_operating_point_also_holds_for_every_certifiable_term() -> None:
    rng = np.random.default_rng(2)
    n = 20_000
    terms = (rng.random((n, 2)) < [0.5, 0.3]).astype(np.uint8)
    y = terms.max(axis=1)
    # term 1 is harder: its collisions get lower scores
    prob = np.clip(0.3 + 0.5 * terms[:, 0] + 0.25 * terms[:, 1] + rng.normal(0, 0.12, n), 0, 1)
    point = operating_point(prob, y, terms, ["arm0-env", "arm1-env"], 0.995)
    assert point["threshold"] is not None
    for t in range(2):
        positive = terms[:, t] == 1
        caught = int((prob[positive] >= point["threshold"]).sum())
        assert lower_bound(caught, int(positive.sum())) >= point["term_target_tpr"]
    assert point["terms_too_rare_to_certify"] == []


def test_top_up_positives_certify_a_rare_term_without_touching_the_overall_bound() -> None:
    rng = np.random.default_rng(5)
    n = 20_000
    terms = np.zeros((n, 2), dtype=np.uint8)
    terms[:, 0] = rng.random(n) < 0.4
    terms[:40, 1] = 1  # 40 positives: too few to certify 0.99 (that takes 299 with no miss)
    y = terms.max(axis=1)
    prob = np.clip(0.3 + 0.6 * y + rng.normal(0, 0.05, n), 0, 1)
    names = ["arm0-env", "arm0-arm1"]
    alone = operating_point(prob, y, terms, names, 0.99)
    assert alone["terms_too_rare_to_certify"] == ["arm0-arm1"]
    # top-up rows: 600 more positives of the rare term, scored lower than the others
    extra_prob = np.clip(rng.normal(0.75, 0.05, 700), 0, 1)
    joins = np.zeros((700, 2), dtype=bool)
    joins[:600, 1] = True  # the last 100 rows join no term: they must not count
    overall = np.zeros(700, dtype=bool)  # none joins the overall bound: enough positives there
    point = operating_point(prob, y, terms, names, 0.99, extra=(extra_prob, joins, overall))
    assert point["terms_too_rare_to_certify"] == []
    assert point["positives"] == alone["positives"]  # the overall bound is the split's own
    rare = point["calibration"]["terms"]["arm0-arm1"]
    assert rare["positives"] == 640
    scores = np.concatenate([prob[:40], extra_prob[:600]])
    assert lower_bound(int((scores >= point["threshold"]).sum()), 640) >= 0.99
    assert point["threshold"] < alone["threshold"]  # the rare term's lower scores pull it down


def test_top_up_positives_that_join_the_overall_bound_certify_it() -> None:
    """A split whose unproven positives are too few for 0.995 (598 with no miss) certifies it
    with top-up rows that join the overall bound; top-up rows that join nothing do not count."""
    rng = np.random.default_rng(8)
    n = 20_000
    y = (rng.random(n) < 0.6).astype(np.uint8)
    proven = y == 1
    proven[np.flatnonzero(y)[:300]] = False  # 300 unproven positives
    prob = np.where(proven, 1.0, np.clip(0.3 + 0.5 * y + rng.normal(0, 0.1, n), 0, 1))
    terms = y[:, None].copy()
    assert operating_point(prob, y, terms, ["arm0-env"], 0.995, proven=proven)["threshold"] is None
    extra_prob = np.clip(0.8 + rng.normal(0, 0.1, 4_000), 0, 1)
    joins = np.zeros((4_000, 1), dtype=bool)
    overall = np.arange(4_000) < 3_000
    point = operating_point(
        prob, y, terms, ["arm0-env"], 0.995, extra=(extra_prob, joins, overall), proven=proven
    )
    assert point["positives"] == 3_300 and point["threshold"] is not None
    scores = np.concatenate([prob[(y == 1) & ~proven], extra_prob[:3_000]])
    assert lower_bound(int((scores >= point["threshold"]).sum()), 3_300) >= 0.995


def test_each_term_is_certified_for_the_term_target_not_the_overall_one() -> None:
    rng = np.random.default_rng(6)
    n = 20_000
    terms = np.zeros((n, 2), dtype=np.uint8)
    terms[:, 0] = rng.random(n) < 0.4
    terms[-1_000:, 1] = 1  # 1 000 positives of a harder term, scored lower
    y = terms.max(axis=1)
    prob = np.clip(0.3 + 0.6 * y + rng.normal(0, 0.05, n), 0, 1)
    prob[-1_000:] = np.clip(rng.normal(0.75, 0.1, 1_000), 0, 1)
    point = operating_point(prob, y, terms, ["arm0-env", "arm0-arm1"], 0.995)
    level = bound_confidence(2)
    hard = prob[terms[:, 1] == 1]
    at_term_target = certified_threshold(hard, np.ones(1_000, bool), TERM_TPR_TARGET, level)
    at_overall_target = certified_threshold(hard, np.ones(1_000, bool), 0.995, level)
    overall = certified_threshold(prob, y == 1, 0.995, level)
    assert at_term_target is not None and at_overall_target is not None and overall is not None
    assert point["term_target_tpr"] == TERM_TPR_TARGET < 0.995
    assert at_overall_target < at_term_target < overall  # the term binds, at its own target
    assert point["threshold"] == at_term_target
    assert point["calibration"]["terms"]["arm0-arm1"]["tpr_lower_bound"] >= TERM_TPR_TARGET
    assert operating_point(prob, y, terms, ["a", "b"], 0.9)["term_target_tpr"] == 0.9


def test_rows_proven_colliding_are_left_out_of_the_certification() -> None:
    """Two in three positives proved colliding (caught at every threshold), the rest near the
    boundary: certified among all positives, the misses pile up among the unproven ones and
    their TPR falls under the target; certified on those alone, it holds, and the band still
    sees every row."""
    rng = np.random.default_rng(7)
    n = 20_000
    y = (rng.random(n) < 0.6).astype(np.uint8)
    proven = (y == 1) & (rng.random(n) < 0.67)
    prob = np.where(proven, 1.0, np.clip(0.35 + 0.4 * y + rng.normal(0, 0.15, n), 0, 1))
    terms = y[:, None].copy()
    unproven = (y == 1) & ~proven
    everything = operating_point(prob, y, terms, ["arm0-env"], 0.995)
    point = operating_point(prob, y, terms, ["arm0-env"], 0.995, proven=proven)
    assert (point["positives"], point["proven_positives"]) == (unproven.sum(), proven.sum())
    caught = int((prob[unproven] >= point["threshold"]).sum())
    assert lower_bound(caught, int(unproven.sum())) >= 0.995
    assert point["calibration"]["unproven_tpr"] == caught / unproven.sum()
    assert point["calibration"]["tpr"] == float((prob[y == 1] >= point["threshold"]).mean())
    assert everything["threshold"] > point["threshold"]
    caught_before = int((prob[unproven] >= everything["threshold"]).sum())
    assert caught_before / unproven.sum() < 0.995
    result = calibrate((prob, y, terms), ["arm0-env"], (prob, y, terms), proven=(proven, proven))
    at = result["operating_points"][1]
    assert at["target_tpr"] == 0.995 and at["threshold"] == point["threshold"]
    assert at["test"]["unproven_tpr"] == caught / unproven.sum()
    band, alone = result["verification_band"], calibrate((prob, y, terms), ["arm0-env"], None)
    assert (band["lower"], band["upper"]) == (
        alone["verification_band"]["lower"],
        alone["verification_band"]["upper"],
    )


def test_band_is_narrowest_certified_band() -> None:
    rng = np.random.default_rng(3)
    n = 20_000
    y = (rng.random(n) < 0.5).astype(np.uint8)
    prob = np.clip(0.5 + (2 * y - 1.0) * rng.gamma(2.0, 0.12, n), 0, 1)
    lower, upper = certified_band(prob, y, target_agreement=0.9995) or (0.0, 1.0)
    outside = (prob < lower) | (prob > upper)
    wrong = int((outside & ((prob >= 0.5) != (y == 1))).sum())
    assert upper_bound(wrong, n) <= 0.0005
    assert certified_band(prob[:1000], y[:1000], target_agreement=0.9995) is None


def test_band_performance_counts_exact_answers() -> None:
    prob = np.array([0.2, 0.4, 0.6, 0.8])
    y = np.array([0, 1, 0, 1], dtype=np.uint8)
    assert band_performance(prob, y, 0.3, 0.7, 0.5) == {"agreement": 1.0, "fraction_verified": 0.5}
    assert band_performance(prob, y, 0.5, 0.5, 0.5)["agreement"] == 0.5


def test_calibrate_reports_test_once() -> None:
    rng = np.random.default_rng(4)
    y = rng.integers(0, 2, 30_000).astype(np.uint8)
    prob = np.clip(0.6 * y + rng.normal(0.2, 0.1, 30_000), 0, 1)
    terms = y[:, None]
    result = calibrate((prob[:20_000], y[:20_000], terms[:20_000]), ["arm0-env"], None)
    assert "test" not in result["operating_points"][0]
    result = calibrate(
        (prob[:20_000], y[:20_000], terms[:20_000]),
        ["arm0-env"],
        (prob[20_000:], y[20_000:], terms[20_000:]),
    )
    assert {"tpr", "tnr", "terms"} <= set(result["operating_points"][0]["test"])
    assert {"agreement", "fraction_verified"} <= set(result["verification_band"]["test"])


def test_certified_thresholds_hold_on_fresh_data_in_95_percent_of_draws() -> None:
    """The guarantee, tested statistically: over many calibration draws of one model's
    scores, the fraction whose threshold misses the target on fresh data is ≤ 5 % (+ slack).

    The scores of colliding configurations are a fixed distribution (a model's on a scene);
    the true TPR of a threshold is known exactly from that distribution."""
    rng = np.random.default_rng(5)
    target, draws, size = 0.995, 300, 3_000
    failures = 0
    for _ in range(draws):
        positives = rng.beta(5.0, 1.2, size)  # P(collision) of colliding calibration rows
        threshold = certified_threshold(positives, np.ones(size, dtype=bool), target)
        assert threshold is not None
        from_beta = 1.0 - float(beta.cdf(threshold, 5.0, 1.2))  # this threshold's true TPR
        failures += from_beta < target
    # binomial slack: with p = 0.05, 300 draws exceed 24 failures with probability < 1 %
    assert failures / draws <= 0.05 + 0.03


@pytest.mark.slow
def test_guarantee_holds_for_a_trained_model_on_a_real_scene(tiny_predictor: Predictor) -> None:
    """The issue's check: over 60 calibration draws of real PyBullet labels of a small scene,
    the share of certified thresholds whose TPR on fresh configurations falls below the
    target is at most 5 % (+ sampling slack). Fresh = 40 000 configurations of their own."""
    assert tiny_predictor.scene is not None
    rng = np.random.default_rng(6)
    with CollisionWorld(tiny_predictor.scene) as world:
        pool = rng.uniform(tiny_predictor.lower, tiny_predictor.upper, (80_000, tiny_predictor.dof))
        truth = world.label(pool).collision
    prob = tiny_predictor.predict_proba(pool)
    fresh_prob, fresh_y = prob[40_000:], truth[40_000:]
    target, failures, draws = 0.99, 0, 60
    for _ in range(draws):
        rows = rng.choice(40_000, 6_000, replace=False)
        threshold = certified_threshold(prob[rows], truth[rows] == 1, target)
        assert threshold is not None
        failures += float((fresh_prob[fresh_y == 1] >= threshold).mean()) < target
    assert failures / draws <= 0.05 + 0.05


def _three_terms(
    rng: np.random.Generator, n: int, hard: bool = False
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(prob, y, terms) of n rows with three OR-terms of known score laws: a row's score is
    the highest of its positive terms' (an OR), arm0-arm1 rare; `hard`: arm1-env rarer and
    scored so low that its own certification sets the threshold."""
    rate, law = ([0.3, 0.03, 0.01], (2, 1)) if hard else ([0.3, 0.2, 0.01], (6, 1))
    terms = (rng.random((n, 3)) < rate).astype(np.uint8)
    own = np.stack([rng.beta(8, 1, n), rng.beta(*law, n), rng.beta(3, 1, n)], axis=1)
    free = rng.beta(1.2, 5, n)
    prob = np.where(terms.any(axis=1), (own * terms).max(axis=1), free)
    return prob, terms.max(axis=1), terms


NAMES_3 = ["arm0-env", "arm1-env", "arm0-arm1"]


def test_a_level_states_one_joint_confidence_over_all_its_bounds() -> None:
    """Overall and per-term bounds each at 1 − 0.05/(1 + T), T the scene's terms, all of them
    (a term too rare to certify spends its share unused): jointly 95 %."""
    assert bound_confidence(0) == CONFIDENCE
    assert bound_confidence(6) == pytest.approx(1 - 0.05 / 7)
    prob, y, terms = _three_terms(np.random.default_rng(11), 20_000)
    point = operating_point(prob, y, terms, NAMES_3, 0.995)
    level = bound_confidence(3)
    assert (point["confidence"], point["bounds"]) == (CONFIDENCE, 4)
    assert point["bound_confidence"] == pytest.approx(level)
    thresholds = [certified_threshold(prob, y == 1, 0.995, level)]
    for t in range(2):
        positives = np.ones(int(terms[:, t].sum()), bool)
        thresholds.append(certified_threshold(prob[terms[:, t] == 1], positives, 0.99, level))
    assert None not in thresholds and point["threshold"] == min(thresholds)  # type: ignore[type-var]
    assert point["terms_too_rare_to_certify"] == ["arm0-arm1"]  # ~200 positives
    assert point["calibration"]["terms"]["arm0-arm1"]["tpr_lower_bound"] is None
    assert certified_threshold(prob, y == 1, 0.995) != thresholds[0]  # not the 95 % one


def test_every_stored_bound_holds_at_the_stored_threshold() -> None:
    """The stored threshold is the lowest of the overall and term thresholds; each stored
    bound is that of its own order statistic (reaching its target) and never above what the
    stored threshold's own count on those positives would give."""
    prob, y, terms = _three_terms(np.random.default_rng(12), 20_000, hard=True)
    point = operating_point(prob, y, terms, NAMES_3, 0.995)
    level, threshold = point["bound_confidence"], point["threshold"]
    overall = certified_threshold(prob, y == 1, 0.995, level)
    assert overall is not None and threshold < overall  # a term binds: the case that matters
    caught = int((prob[y == 1] >= threshold).sum())
    assert 0.995 <= point["tpr_lower_bound"] <= lower_bound(caught, int(y.sum()), level)
    for t, name in enumerate(NAMES_3[:2]):
        own = prob[terms[:, t] == 1]
        stored = point["calibration"]["terms"][name]["tpr_lower_bound"]
        caught = int((own >= threshold).sum())
        assert TERM_TPR_TARGET <= stored <= lower_bound(caught, len(own), level)


def test_the_joint_statement_holds_in_95_percent_of_draws() -> None:
    """Over 300 calibration draws from score laws whose TPRs are known (from 2 000 000 rows of
    their own), a draw fails when the TPR at its stored threshold falls below any bound it
    stored, overall or per term: at most 5 % of draws may (+ binomial slack)."""
    rng = np.random.default_rng(13)
    truth, truth_y, truth_terms = _three_terms(rng, 2_000_000)
    laws = [np.sort(truth[truth_y == 1])] + [
        np.sort(truth[truth_terms[:, t] == 1]) for t in range(3)
    ]

    def true_tpr(law: np.ndarray, threshold: float) -> float:
        return 1.0 - np.searchsorted(law, threshold, "left") / len(law)

    failures = 0
    draws = 300
    for _ in range(draws):
        prob, y, terms = _three_terms(rng, 8_000)
        point = operating_point(prob, y, terms, NAMES_3, 0.99)
        assert point["threshold"] is not None
        bounds = [point["tpr_lower_bound"]] + [
            point["calibration"]["terms"][name]["tpr_lower_bound"] for name in NAMES_3
        ]
        failures += any(
            bound is not None and true_tpr(law, point["threshold"]) < bound
            for law, bound in zip(laws, bounds, strict=True)
        )
    # binomial slack: with p = 0.05, 300 draws exceed 24 failures with probability < 1 %
    assert failures / draws <= 0.05 + 0.03


def test_a_threshold_chosen_elsewhere_is_bounded_on_planner_points_as_it_stands() -> None:
    """On planner-edge points no threshold is chosen: each bound is the Clopper–Pearson bound
    of the count the stored threshold catches, at the level of the scene's terms."""
    prob, y, terms = _three_terms(np.random.default_rng(14), 10_000)
    proven = (y == 1) & (prob > 0.99)
    bounds = planner_bounds(prob, y, terms, NAMES_3, 0.3, 0.995, proven)
    level = bound_confidence(3)
    unproven = (y == 1) & ~proven
    caught = int((prob[unproven] >= 0.3).sum())
    assert bounds["positives"] == unproven.sum() and bounds["bound_confidence"] == level
    assert bounds["tpr_lower_bound"] == lower_bound(caught, int(unproven.sum()), level)
    assert bounds["reaches_target"] == (bounds["tpr_lower_bound"] >= 0.995)
    for t, name in enumerate(NAMES_3):
        own = prob[(terms[:, t] == 1) & ~proven]
        term = bounds["terms"][name]
        assert term["tpr_lower_bound"] == lower_bound(int((own >= 0.3).sum()), len(own), level)
        assert (name in bounds["terms_below_target"]) == (term["tpr_lower_bound"] < 0.99)
    assert "arm0-arm1" in bounds["terms_below_target"]  # ~100 positives bound nothing at 99 %
