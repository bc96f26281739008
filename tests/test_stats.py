import math

import pytest

from coco_rl.evaluation.stats import format_difference, paired_difference, t_quantile_975


def test_paired_interval_by_hand():
    # d = 1, 2, 3: mean 2, sd 1, t_{0.975,2} = 4.303 (table): half-width 4.303 / sqrt(3)
    r = paired_difference([2, 4, 6], [1, 2, 3])
    half = 4.303 / math.sqrt(3)
    assert (r["mean"], r["sd"], r["n"]) == (2.0, 1.0, 3)
    assert r["low"] == pytest.approx(2 - half) and r["high"] == pytest.approx(2 + half)
    assert r["significant"] is False  # 2 - 2.484 < 0
    assert format_difference(r).endswith("(not significant)")
    five = paired_difference([1.1, 1.2, 1.0, 1.15, 1.05], [0.0] * 5)
    assert five["significant"] and "not" not in format_difference(five)


def test_t_quantiles_match_an_independent_implementation():
    stats = pytest.importorskip("scipy.stats")
    for df in (1, 2, 4, 9, 30, 31, 45, 120, 1000):
        assert t_quantile_975(df) == pytest.approx(stats.t.ppf(0.975, df), abs=2e-3)


def test_errors():
    with pytest.raises(ValueError, match="at least 2 seeds"):
        paired_difference([1.0], [0.0])
    with pytest.raises(ValueError, match="equal lengths"):
        paired_difference([1.0, 2.0], [0.0])
