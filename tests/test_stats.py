"""Intervals over seeds and paired differences, on small made-up inputs."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from pcal.stats import mean_interval, paired_difference, t_cdf, t_quantile

# Student's t 97.5% quantiles from published tables.
T_975 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 10: 2.228, 30: 2.042}


@pytest.mark.parametrize("df,expected", sorted(T_975.items()))
def test_t_quantile_matches_the_tables(df, expected):
    assert t_quantile(0.975, df) == pytest.approx(expected, abs=2e-3)


def test_t_cdf_is_symmetric_and_tends_to_the_normal():
    assert t_cdf(0.0, 3) == 0.5
    assert t_cdf(-1.5, 4) == pytest.approx(1 - t_cdf(1.5, 4))
    assert t_cdf(1.96, 1000) == pytest.approx(0.975, abs=1e-3)


def test_mean_interval_of_three_seeds():
    iv = mean_interval([0.10, 0.12, 0.14])
    half = 4.303 * 0.02 / math.sqrt(3)
    assert iv.mean == pytest.approx(0.12)
    assert (iv.low, iv.high) == pytest.approx((0.12 - half, 0.12 + half), abs=1e-4)
    assert iv.n == 3 and iv.excludes_zero


def test_one_value_has_no_interval():
    iv = mean_interval([0.3])
    assert iv.mean == 0.3 and math.isnan(iv.low) and math.isnan(iv.high)
    assert iv.to_dict()["low"] is None and iv.to_dict()["high"] is None  # JSON has no NaN
    assert not iv.excludes_zero
    with pytest.raises(ValueError):
        mean_interval([])


def test_paired_difference_uses_common_seeds_only():
    vcd = {0: 0.20, 1: 0.25, 2: 0.22, 3: 0.9}
    random = {0: 0.15, 1: 0.21, 2: 0.18}
    diff = paired_difference(vcd, random)
    assert diff.n == 3 and diff.mean == pytest.approx(0.0433, abs=1e-4)
    assert diff.excludes_zero  # every seed favours vcd by 4-5 points
    unpaired = mean_interval(list(vcd.values())[:3])
    assert unpaired.high - unpaired.low > diff.high - diff.low  # pairing removes seed noise


def test_a_difference_that_changes_sign_does_not_exclude_zero():
    diff = paired_difference({0: 0.2, 1: 0.1, 2: 0.3}, {0: 0.1, 1: 0.2, 2: 0.25})
    assert diff.low < 0 < diff.high and not diff.excludes_zero
    with pytest.raises(ValueError, match="no seed in common"):
        paired_difference({0: 1.0}, {1: 1.0})


@settings(max_examples=40, deadline=None)
@given(st.lists(st.floats(-1, 1, allow_nan=False), min_size=2, max_size=8),
       st.floats(-1, 1, allow_nan=False))
def test_interval_holds_the_mean_and_shifts_with_the_data(values, shift):
    iv = mean_interval(values)
    assert iv.low <= iv.mean <= iv.high
    moved = mean_interval(np.asarray(values) + shift)
    assert moved.mean == pytest.approx(iv.mean + shift, abs=1e-9)
    assert moved.high - moved.low == pytest.approx(iv.high - iv.low, abs=1e-9)
