"""Statistics of a claim's runs, with rliable: IQM and mean with 95 % stratified bootstrap
intervals across seeds at fixed steps, the probability of improvement P(X > Y) with its interval,
and the verdict a comparison gives. Every std shown is a sample std (ddof = 1).

Scores: a run's score at step t is the mean return of its last `window` training episodes that
finished at or before t (NaN before its first episode); `final` is the score at the run's last
step, `auc` the mean of its scores over the step grid. A long run's course: the mean return of the
episodes ending in each window of steps, and the lowest running mean of consecutive episodes in a span.

A verdict reads two things of a comparison: rliable's interval of P(X > Y), and the exact permutation
test of the same statistic (`permutation_test`), whose p is what the seeds can say: with 3 seeds against
3 no relabelling test goes below p = 1/20 = 0.05.
"""

import itertools
import warnings
from typing import Dict, List, Sequence, Tuple

import numpy as np
import scipy.stats
from rliable import library as rly

MARGIN = 0.25  # `similar`: P(X > Y) within [0.25, 0.75]; `not_less`: P(X > Y) not below 0.25
ALPHA = 0.05  # a one-sided permutation p at or below it is evidence of a difference; the least 3 seeds against 3 give


def score_at(curve: Sequence[Sequence[float]], step: float, window: int) -> float:
    returns = [r for s, r in curve if s <= step]
    return float(np.mean(returns[-window:])) if returns else float("nan")


def step_grid(total_steps: int, points: int) -> np.ndarray:
    return np.linspace(total_steps / points, total_steps, points).round().astype(int)


def curve_scores(curves: List[Sequence[Sequence[float]]], grid: Sequence[int], window: int) -> np.ndarray:
    """(seeds x steps) matrix of scores."""
    return np.array([[score_at(c, t, window) for t in grid] for c in curves])


def sample_std(x: Sequence[float]) -> float:
    x = np.asarray(x, dtype=float)
    return float(x.std(ddof=1)) if x.size > 1 else float("nan")


def _rs(seed: int):
    return np.random.RandomState(seed)


def _estimates(score_dict, func, reps, seed):
    # rliable's stratified bootstraps draw their resamples from NumPy's global generator, whatever
    # random_state says: it is seeded for the call (and given back as it was), so that the same
    # results give the same intervals.
    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():  # arch's notice that RandomState is deprecated
            warnings.simplefilter("ignore", FutureWarning)
            return rly.get_interval_estimates(score_dict, func, reps=reps, random_state=_rs(seed))
    finally:
        np.random.set_state(saved)


def interquartile_mean(s: np.ndarray, axis=None):
    """The IQM of Agarwal et al. (2021), scipy.stats.trim_mean(s, 0.25, axis) (rliable's
    `aggregate_iqm` with axis None) written out with the same partition and mean, so the same
    floats, without scipy's per-call argument handling, which costs more than the mean itself
    inside a 10,000-fold bootstrap. Input holding NaN is left to scipy."""
    if np.isnan(s).any():
        return scipy.stats.trim_mean(s, 0.25, axis=axis)
    if axis is None:
        s, axis = s.ravel(), 0
    n = s.shape[axis]
    low = int(0.25 * n)
    kept = np.partition(s, (low, n - low - 1), axis=axis)
    return np.take(kept, np.arange(low, n - low), axis=axis).mean(axis=axis)


def iqm_mean(scores: np.ndarray, reps: int, seed: int = 0) -> Dict[str, Tuple[float, float, float]]:
    """IQM and mean over runs (rows) and tasks (columns) of one arm, each (point, low, high) with a
    95 % stratified bootstrap interval (runs resampled within each task)."""
    scores = np.asarray(scores, dtype=float).reshape(len(scores), -1)
    func = lambda s: np.array([interquartile_mean(s), s.mean()])  # noqa: E731
    point, ci = _estimates({"a": scores}, func, reps, seed)
    return {name: (float(point["a"][i]), float(ci["a"][0, i]), float(ci["a"][1, i])) for i, name in enumerate(("iqm", "mean"))}


def iqm_mean_over_steps(matrix: np.ndarray, reps: int, seed: int = 0) -> Dict[str, np.ndarray]:
    """IQM and mean with intervals at each step of a (seeds x steps) matrix: arrays (3, steps),
    rows point, low, high. Each step is a stratum, so its seeds are resampled on their own and
    each step's interval is that step's bootstrap. Steps where a seed has no episode yet are NaN."""
    matrix = np.asarray(matrix, dtype=float)
    out = {"iqm": np.full((3, matrix.shape[1]), np.nan), "mean": np.full((3, matrix.shape[1]), np.nan)}
    cols = ~np.isnan(matrix).any(axis=0)
    if not cols.any():
        return out
    n = int(cols.sum())
    func = lambda s: np.concatenate([interquartile_mean(s, axis=0), s.mean(axis=0)])  # noqa: E731
    point, ci = _estimates({"a": matrix[:, cols]}, func, reps, seed)
    for i, name in enumerate(("iqm", "mean")):
        out[name][0, cols] = point["a"][i * n : (i + 1) * n]
        out[name][1:, cols] = ci["a"][:, i * n : (i + 1) * n]
    return out


def pairwise_improvement(x: np.ndarray, y: np.ndarray) -> float:
    """rliable's `metrics.probability_of_improvement` (Agarwal et al., 2021): per task, the
    Mann-Whitney U of X over Y divided by |X| |Y|, 0.5 where the two columns are equal, averaged
    over tasks. U is counted pair by pair ([x > y] + [x = y] / 2) rather than by scipy's ranks: the
    same half-integer, so the same float, at a fraction of the cost inside a 10,000-fold bootstrap.
    A NaN gives NaN, as scipy's does."""
    per_task = []
    for a, b in zip(x.T, y.T):
        if np.array_equal(a, b):
            per_task.append(0.5)
        elif np.isnan(a).any() or np.isnan(b).any():
            per_task.append(np.nan)
        else:
            u = (a[:, None] > b[None, :]).sum() + 0.5 * (a[:, None] == b[None, :]).sum()
            per_task.append(float(u) / (len(a) * len(b)))
    return np.mean(per_task)


def probability_of_improvement(x: np.ndarray, y: np.ndarray, reps: int, seed: int = 0) -> Tuple[float, float, float]:
    """P(X > Y) (ties count a half; averaged over tasks, the columns) and its 95 % stratified
    bootstrap interval, X's and Y's runs resampled independently within each task."""
    x = np.asarray(x, dtype=float).reshape(len(x), -1)
    y = np.asarray(y, dtype=float).reshape(len(y), -1)
    func = lambda a, b: np.array([pairwise_improvement(a, b)])  # noqa: E731
    point, ci = _estimates({"xy": [x, y]}, func, reps, seed)
    return float(point["xy"][0]), float(ci["xy"][0, 0]), float(ci["xy"][1, 0])


def permutation_test(x: np.ndarray, y: np.ndarray) -> Tuple[float, float, int]:
    """The exact one-sided permutation test of P(X > Y): its statistic is `pairwise_improvement`'s
    (per column, the Mann-Whitney U of X over Y over |X| |Y|, a tie counting a half; averaged over
    columns), computed for every one of the C(n + m, n) ways to label n of the n + m seeds (rows) X.
    Returns (the share of labellings whose statistic is at least the observed one: p for X above Y;
    the share at most it: p for X below Y; the number of labellings). Complete separation of 3 seeds
    against 3 gives 1/20 = 0.05, the least p those seeds can give; identical scores give 1 both ways.
    A side with one value per seed and several columns (an arm against itself over two spans) is
    relabelled as if its seeds were independent of the other side's."""
    x = np.asarray(x, dtype=float).reshape(len(x), -1)
    y = np.asarray(y, dtype=float).reshape(len(y), -1)
    z = np.concatenate([x, y])
    n, total = len(x), len(x) + len(y)
    # wins[i, j]: row i's share over row j, averaged over columns, so a labelling's statistic is the
    # sum of wins over its X rows against its Y rows
    wins = ((z[:, None, :] > z[None, :, :]) + 0.5 * (z[:, None, :] == z[None, :, :])).mean(axis=2)
    splits = np.array(list(itertools.combinations(range(total), n)))
    inside = np.zeros((len(splits), total), dtype=bool)
    inside[np.arange(len(splits))[:, None], splits] = True
    u = np.einsum("ki,ij,kj->k", inside.astype(float), wins, (~inside).astype(float)) / (n * (total - n))
    observed = u[0]  # combinations() starts with rows 0..n-1: the labelling as it is
    tol = 1e-9  # the same statistic summed in another order
    return float((u >= observed - tol).mean()), float((u <= observed + tol).mean()), len(splits)


def verdict(kind: str, low: float, high: float, p_above: float, p_below: float) -> str:
    """What an interval [low, high] of P(X > Y) and the permutation test's one-sided p's (X above Y,
    X below Y) say of `X better than Y` (greater), `X and Y alike` (similar) or `X not worse than Y`
    (not_less). A difference is found when the interval lies on its side of 0.5 and its p is at most
    ALPHA; `similar` holds when the interval lies within [0.5 - MARGIN, 0.5 + MARGIN] and `not_less`
    when it does not go below 0.5 - MARGIN."""
    above = low > 0.5 and p_above <= ALPHA
    below = high < 0.5 and p_below <= ALPHA
    if kind == "greater":
        return "holds" if above else "does not hold" if below else "inconclusive"
    if kind == "similar":
        if above or below:
            return "does not hold"
        return "holds" if low >= 0.5 - MARGIN and high <= 0.5 + MARGIN else "inconclusive"
    if kind == "not_less":
        return "does not hold" if below else "holds" if low >= 0.5 - MARGIN else "inconclusive"
    raise ValueError(kind)


def combine(verdicts: List[str]) -> str:
    """A claim holds when every deciding comparison holds, does not hold when one does not."""
    if not verdicts:
        return "inconclusive"
    if "does not hold" in verdicts:
        return "does not hold"
    return "holds" if all(v == "holds" for v in verdicts) else "inconclusive"


def window_means(curve, start: int, end: int, window: int):
    """Mean return of the episodes ending in each [a, a + window) for a = start, start + window, ... below
    end; None where no episode ends in one."""
    steps, returns = np.asarray(curve, dtype=float).reshape(-1, 2).T
    means = []
    for a in range(start, end, window):
        inside = returns[(steps >= a) & (steps < a + window)]
        means.append(float(inside.mean()) if len(inside) else None)
    return means


def running_means(curve, episodes: int):
    """(the step each mean's last episode ended at, the mean of `episodes` consecutive episodes)."""
    steps, returns = np.asarray(curve, dtype=float).reshape(-1, 2).T
    if len(returns) < episodes:
        return steps[:0], returns[:0]
    return steps[episodes - 1 :], np.convolve(returns, np.ones(episodes) / episodes, mode="valid")


def lowest_run(curve, episodes: int, after: int, before=None):
    """The lowest mean of `episodes` consecutive episodes among those whose last ends at or after step
    `after` (and before step `before`, if given)."""
    ends, means = running_means(curve, episodes)
    late = means[(ends >= after) & (ends < (np.inf if before is None else before))]
    return float(late.min()) if len(late) else None
