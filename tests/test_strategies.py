"""Scoring strategies and top-k selection: properties (hypothesis) and hand-checked values."""

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from pcal.select.strategies import (
    STRATEGIES,
    entropy_scores,
    margin_scores,
    point_entropy,
    select_top_k,
    vcd_scores,
)
from pcal.voxel import voxelize


@st.composite
def scans(draw, max_points=80, classes=(2, 6)):
    """Points on a small grid (a few voxels) with random probabilities (zeros included)."""
    n = draw(st.integers(1, max_points))
    c = draw(st.integers(*classes))
    cells = draw(arrays(np.int64, (n, 3), elements=st.integers(0, 2)))
    xyz = (cells + 0.5) * 0.25
    raw = draw(arrays(np.float64, (n, c), elements=st.floats(0, 1)))
    raw[raw < 0.1] = 0.0  # exact zeros, as underflowed probabilities are
    raw[:, 0] += 1e-3
    return xyz, (raw / raw.sum(1, keepdims=True)).astype(np.float32)


def loop_scores(xyz, probs, how):
    """A straightforward per-voxel loop, the reference."""
    vm = voxelize(xyz, 0.25)
    out = []
    for v in range(vm.num_voxels):
        rows = probs[vm.inverse == v].astype(np.float64)
        if how == "entropy":
            values = [-sum(p * math.log(p) for p in row if p > 0) for row in rows]
        else:
            values = [sorted(row)[-1] - sorted(row)[-2] for row in rows]
        out.append(max(values))
    return np.array(out)


@settings(max_examples=60, deadline=None)
@given(scan=scans(), seed=st.integers(0, 100))
def test_scores_do_not_depend_on_point_order(scan, seed):
    xyz, probs = scan
    perm = np.random.default_rng(seed).permutation(len(xyz))
    for name in ("entropy", "margin", "vcd"):
        for reduce in ("max", "mean"):
            a = STRATEGIES[name](voxelize(xyz, 0.25), probs, None, None, reduce)
            b = STRATEGIES[name](voxelize(xyz[perm], 0.25), probs[perm], None, None, reduce)
            assert np.allclose(a, b, atol=1e-9), (name, reduce)


@settings(max_examples=60, deadline=None)
@given(scan=scans(max_points=30))
def test_entropy_and_margin_equal_a_per_voxel_loop(scan):
    xyz, probs = scan
    vm = voxelize(xyz, 0.25)
    assert np.allclose(entropy_scores(vm, probs, None, None), loop_scores(xyz, probs, "entropy"),
                       atol=1e-5)
    assert np.allclose(-margin_scores(vm, probs, None, None), loop_scores(xyz, probs, "margin"),
                       atol=1e-6)
    assert np.isfinite(entropy_scores(vm, probs, None, None)).all()


@settings(max_examples=40, deadline=None)
@given(k=st.integers(1, 6), per_class=st.integers(1, 5), classes=st.integers(6, 9))
def test_vcd_is_zero_for_one_class_and_log_k_for_k_equal_classes(k, per_class, classes):
    n = k * per_class
    xyz = np.full((n + 3, 3), 0.1)
    xyz[n:] = 1.1  # a second voxel whose points all predict class 0
    probs = np.full((n + 3, classes), 0.01, dtype=np.float32)
    probs[np.arange(n), np.repeat(np.arange(k), per_class)] = 0.9
    probs[n:, 0] = 0.9
    scores = vcd_scores(voxelize(xyz, 0.25), probs, None, None)
    assert scores[0] == pytest.approx(math.log(k))
    assert scores[1] == 0.0


def test_entropy_is_safe_for_underflowed_probabilities():
    probs = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [1e-45, 1 - 1e-7, 1e-7]],
                     dtype=np.float32)
    h = point_entropy(probs)
    assert np.isfinite(h).all() and h[0] == 0.0 and h[1] == 0.0


@settings(max_examples=60, deadline=None)
@given(scores=arrays(np.float64, st.integers(1, 40), elements=st.floats(-1, 1)),
       k=st.integers(0, 10), seed=st.integers(0, 50), data=st.data())
def test_top_k_never_exceeds_k_and_picks_only_candidates(scores, k, seed, data):
    candidates = data.draw(arrays(bool, len(scores)))
    chosen = select_top_k(scores, candidates, k, np.random.default_rng(seed))
    assert len(chosen) == min(k, candidates.sum()) and len(set(chosen.tolist())) == len(chosen)
    assert candidates[chosen].all()
    if len(chosen):  # nothing left out scores higher than what was chosen
        rest = np.setdiff1d(np.flatnonzero(candidates), chosen)
        assert not len(rest) or scores[rest].max() <= scores[chosen].min()


def test_ties_break_by_the_seed():
    scores, candidates = np.zeros(50), np.ones(50, bool)
    a = select_top_k(scores, candidates, 3, np.random.default_rng(1))
    b = select_top_k(scores, candidates, 3, np.random.default_rng(1))
    c = select_top_k(scores, candidates, 3, np.random.default_rng(2))
    assert a.tolist() == b.tolist() != c.tolist()


def test_only_strategies_that_reduce_name_the_reduction():
    from pcal.select.strategies import strategy_label

    assert strategy_label("entropy", "mean") == "entropy (mean)"
    assert strategy_label("vcd", "max") == "vcd" and strategy_label("random", "max") == "random"
