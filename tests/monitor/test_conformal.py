"""Split-conformal thresholds: the order statistic, the +∞ case, the Beta law of the rate."""

import json
import math

import numpy as np
import pytest
from scipy import stats

from monitor.conformal import conformal_rank, conformal_threshold, rate_law, windows_needed


def test_the_threshold_is_the_hand_computed_order_statistic():
    scores = [5.0, 1.0, 4.0, 2.0, 3.0]
    # n = 5, α = 0.2: k = ⌈6 · 0.8⌉ = ⌈4.8⌉ = 5, the largest
    c = conformal_threshold(scores, 0.2)
    assert (c.n, c.rank, c.threshold) == (5, 5, 5.0)
    assert c.expected_rate == pytest.approx(1 / 6)
    # α = 0.34: k = ⌈6 · 0.66⌉ = ⌈3.96⌉ = 4, the fourth smallest
    c = conformal_threshold(scores, 0.34)
    assert (c.rank, c.threshold) == (4, 4.0)
    assert c.expected_rate == pytest.approx(2 / 6)
    lo, hi = stats.beta(2, 4).interval(0.9)
    assert c.interval == pytest.approx((lo, hi))
    assert c.finite and c.reason == ""
    # exactly on the grid: (n+1)(1−α) = 4 for n = 4, α = 0.2 (no float round-up to 5)
    assert conformal_rank(4, 0.2) == 4
    assert conformal_threshold([1.0, 2.0, 3.0, 4.0], 0.2).threshold == 4.0


def test_too_few_scores_give_an_infinite_threshold_that_says_how_many_are_needed():
    c = conformal_threshold([0.1, 0.2, 0.3], 0.05)
    assert c.rank == 4 and c.threshold == math.inf and not c.finite
    assert "19" in c.reason and "3 clean windows" in c.reason
    assert math.isnan(c.expected_rate)
    d = c.to_dict()
    assert d["threshold"] is None and d["expected_rate"] is None and d["interval"] is None
    assert "19" in d["guarantee"]
    json.dumps(d, allow_nan=False)
    assert windows_needed(0.05) == 19
    assert conformal_rank(19, 0.05) == 19 and conformal_rank(18, 0.05) == 19
    assert windows_needed(0.1) == 9 and conformal_rank(9, 0.1) <= 9 and conformal_rank(8, 0.1) > 8
    assert conformal_threshold([0.1] * 19, 0.05).finite
    assert rate_law(3, 4) is None


def test_bad_input_is_a_clear_error():
    for alpha in (0.0, 1.0, -0.1, 1.5, float("nan")):
        with pytest.raises(ValueError, match="alpha"):
            conformal_threshold([1.0, 2.0], alpha)
    with pytest.raises(ValueError, match="no calibration scores"):
        conformal_threshold([], 0.1)
    with pytest.raises(ValueError, match="1 of 3 scores are NaN"):
        conformal_threshold([1.0, float("nan"), 2.0], 0.1)
    with pytest.raises(ValueError, match="confidence"):
        conformal_threshold([1.0], 0.5, confidence=1.0)


def test_an_infinite_score_is_allowed_and_counted_as_the_largest():
    c = conformal_threshold([0.1, math.inf, 0.3, 0.2], 0.4)  # k = ⌈5 · 0.6⌉ = 3
    assert c.threshold == 0.3


def test_the_realised_rate_follows_the_beta_law():
    """Monte Carlo (fixed seed): calibrate on n uniform scores, the realised false-alarm rate
    of the threshold is 1 − threshold; its mean is (n+1−k)/(n+1) ≤ α and the 90 % interval
    holds it 90 % of the time."""
    rng = np.random.default_rng(0)
    n, alpha, trials = 40, 0.1, 20_000
    c = conformal_threshold(rng.random(n), alpha)
    assert c.rank == 37 and c.expected_rate == pytest.approx(4 / 41)
    th = np.sort(rng.random((trials, n)), axis=1)[:, c.rank - 1]
    rate = 1.0 - th
    assert rate.mean() == pytest.approx(c.expected_rate, abs=0.002)
    assert rate.mean() <= alpha
    lo, hi = c.interval
    inside = np.mean((rate >= lo) & (rate <= hi))
    assert inside == pytest.approx(0.9, abs=0.01)
    # the marginal guarantee on new windows: P(new score > threshold) ≤ α
    new = rng.random(trials)
    assert np.mean(new > th) <= alpha + 0.005
