"""The exact permutation test beside rliable's interval (benchmark/stats.py), on scores whose p is
counted by hand, and the verdict it gates."""

import numpy as np
import pytest

from benchmark import stats


def test_three_against_three_completely_separated_gives_one_twentieth():
    # of the 20 ways to label 3 of 6 seeds X, only the observed one puts all three highest in X
    assert stats.permutation_test(np.array([4.0, 5, 6]), np.array([1.0, 2, 3])) == (0.05, 1.0, 20)
    assert stats.permutation_test(np.array([1.0, 2, 3]), np.array([4.0, 5, 6])) == (1.0, 0.05, 20)


def test_identical_scores_give_one_both_ways():
    assert stats.permutation_test(np.full(3, 7.0), np.full(3, 7.0)) == (1.0, 1.0, 20)


def test_two_against_two_by_hand():
    # X = {1, 4}, Y = {2, 3}: U of X over Y is 2. The six labellings of {1, 2, 3, 4} give U 0 ({1, 2}),
    # 1 ({1, 3}), 2 ({1, 4}), 2 ({2, 3}), 3 ({2, 4}), 4 ({3, 4}): four at least 2, four at most 2.
    assert stats.permutation_test(np.array([1.0, 4]), np.array([2.0, 3])) == pytest.approx((4 / 6, 4 / 6, 6))


def test_a_tie_counts_a_half():
    # X = {0, 2, 2}, Y = {1, 1, 1}: with a tie a half, U is the midrank sum of X less 6 (ranks 0: 1,
    # the 1s: 3, the 2s: 5.5), observed 12 - 6. Labellings with a rank sum of at least 12: both 2s with
    # the 0 (12, one way) or with a 1 (14, three ways): 4 of 20. Counting a tie 1 would give 10 of 20.
    assert stats.permutation_test(np.array([0.0, 2, 2]), np.array([1.0, 1, 1]))[0] == pytest.approx(4 / 20)


def test_columns_are_averaged_as_the_probability_of_improvement_is():
    # two columns (an arm's two 500k windows), rows a (4, 1), b (5, 2) against c (1, 4), d (2, 5): the
    # statistic is the mean of the columns' U / 4, observed (1 + 0) / 2 = 0.5. Labellings: {a, b} 0.5,
    # {c, d} 0.5, {a, c} 0.25, {b, d} 0.75, {a, d} 0.5, {b, c} 0.5: five at least 0.5, five at most.
    x, y = np.array([[4.0, 1], [5, 2]]), np.array([[1.0, 4], [2, 5]])
    assert stats.pairwise_improvement(x, y) == 0.5
    assert stats.permutation_test(x, y) == pytest.approx((5 / 6, 5 / 6, 6))


def test_a_verdict_needs_the_interval_and_the_permutation_p():
    assert stats.verdict("greater", 0.6, 0.9, 0.05, 1.0) == "holds"
    assert stats.verdict("greater", 0.6, 0.9, 0.10, 1.0) == "inconclusive"  # the interval alone is not enough
    assert stats.verdict("greater", 0.1, 0.4, 1.0, 0.05) == "does not hold"
    assert stats.verdict("greater", 0.1, 0.4, 1.0, 0.10) == "inconclusive"
    assert stats.verdict("greater", 0.3, 0.9, 0.01, 0.5) == "inconclusive"
    assert stats.verdict("similar", 0.3, 0.7, 0.5, 0.5) == "holds"
    assert stats.verdict("similar", 0.55, 0.7, 0.04, 1.0) == "does not hold"
    assert stats.verdict("similar", 0.1, 0.9, 0.5, 0.5) == "inconclusive"
    assert stats.verdict("not_less", 0.3, 0.9, 0.5, 0.5) == "holds"
    assert stats.verdict("not_less", 0.0, 0.2, 1.0, 0.05) == "does not hold"
    assert stats.verdict("not_less", 0.0, 0.2, 1.0, 0.2) == "inconclusive"
