"""The statistics across seeds against SciPy's and against cases with a known answer."""

import math

import numpy as np
from scipy import stats as sps

from cortexwarp.stats import mean_interval, paired


def test_mean_interval_is_the_student_t_interval():
    x = np.array([1.0, 2.5, 2.0, 4.0, 3.5])
    mean, low, high = mean_interval(x)
    lo, hi = sps.t.interval(0.95, len(x) - 1, loc=x.mean(), scale=sps.sem(x))
    assert mean == x.mean() and math.isclose(low, lo, rel_tol=1e-12) and math.isclose(high, hi, rel_tol=1e-12)
    assert mean_interval([2.0, np.nan])[0] == 2.0 and math.isnan(mean_interval([2.0])[1])


def test_paired_matches_scipys_paired_t_test_and_brackets_the_mean():
    rng = np.random.default_rng(3)
    a = rng.normal(1.0, 0.3, 12)
    b = a - 0.2 + rng.normal(0.0, 0.1, 12)
    result = paired(a, b)
    assert result["n"] == 12 and math.isclose(result["mean_difference"], float(np.mean(a - b)), rel_tol=1e-12)
    assert math.isclose(result["p_value"], sps.ttest_rel(a, b).pvalue, rel_tol=1e-9)
    low, high = result["ci95"]
    assert low < result["mean_difference"] < high and low > 0  # a shift of 0.2 against a spread of 0.1
    # The bootstrap interval of a mean of 12 pairs is close to the t interval.
    t_low, t_high = mean_interval(a - b)[1:]
    assert abs(low - t_low) < 0.3 * (t_high - t_low) and abs(high - t_high) < 0.3 * (t_high - t_low)
    assert paired(a, b) == result  # seeded


def test_paired_degenerate_cases():
    assert paired([1.0, 2.0], [1.0, 2.0])["p_value"] == 1.0
    assert paired([2.0, 3.0], [1.0, 2.0])["p_value"] == 0.0
    one = paired([2.0], [1.0])
    assert one["n"] == 1 and one["p_value"] is None and one["ci95"] == [1.0, 1.0]
    assert paired([np.nan], [1.0])["n"] == 0
