"""The seeds check of a change made for speed: the same learning before and after it. Reads two summaries
that benchmark/learning.py wrote for one script, env, budget and seeds (one made at the checkout before
the change, one after), and compares each seed's final return (the mean of its last 20 training
episodes) and its area under the curve (the mean of its scores over 50 steps of the budget) between the
two, as distributions over seeds: P(after > before) with its 95 % stratified bootstrap interval
(rliable's) and the exact permutation test's two one-sided p's. Seeds are not paired: a change that
moves floats within rounding makes another run of the same seed.

    python benchmark/cost/same_learning.py benchmark/results/fwvpo_ppo_CartPole-v1_speed_before.json \\
        benchmark/results/fwvpo_ppo_CartPole-v1_speed_after.json

`--seeds 1 2 3 4 5` compares those seeds of two summaries that hold more (the same seeds on both sides).
The learning is the same when both intervals contain 0.5; the command exits 1 when one does not, or
when the two summaries are not of the same experiment.
"""

import argparse
import json
import sys

import numpy as np

from benchmark import stats

GRID_POINTS = 50
WINDOW = 20


def read(path: str) -> dict:
    try:
        with open(path) as f:
            summary = json.load(f)
    except (OSError, ValueError) as e:
        raise SystemExit(f"error: {path} cannot be read as a learning.py summary ({e})")
    if not isinstance(summary, dict) or not isinstance(summary.get("seeds"), dict) or not summary["seeds"]:
        raise SystemExit(f"error: {path} is not a learning.py summary with seeds")
    return summary


def commit(summary: dict) -> str:
    return ", ".join(sorted({str(run.get("commit", "?"))[:7] for run in summary["seeds"].values()}))


def scores(summary: dict) -> dict:
    """Each seed's final return and area under the curve, by seed."""
    grid = stats.step_grid(summary["total_timesteps"], GRID_POINTS)
    out = {}
    for seed, run in sorted(summary["seeds"].items(), key=lambda kv: int(kv[0])):
        curve = run["curve"]
        final = stats.score_at(curve, summary["total_timesteps"], WINDOW)
        auc = float(np.nanmean(stats.curve_scores([curve], grid, WINDOW)[0]))
        out[seed] = dict(final=final, auc=auc)
    return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("before", help="the summary made at the checkout before the change")
    parser.add_argument("after", help="the summary made after it")
    parser.add_argument("--reps", type=int, default=10_000, help="bootstrap resamples")
    parser.add_argument("--seeds", type=int, nargs="+", help="compare these seeds of both summaries only (default: all)")
    opts = parser.parse_args(argv)
    before, after = read(opts.before), read(opts.after)
    if opts.seeds:
        for path, summary in ((opts.before, before), (opts.after, after)):
            missing = sorted({str(s) for s in opts.seeds} - set(summary["seeds"]), key=int)
            if missing:
                raise SystemExit(f"error: {path} holds no seed {', '.join(missing)}")
            summary["seeds"] = {seed: summary["seeds"][seed] for seed in map(str, opts.seeds)}
    for key in ("script", "env_id", "total_timesteps", "extra"):
        if before.get(key) != after.get(key):
            raise SystemExit(
                f"error: the summaries differ in {key} ({before.get(key)!r}, {after.get(key)!r}): not one experiment"
            )
    if sorted(before["seeds"]) != sorted(after["seeds"]):
        raise SystemExit(f"error: the summaries hold other seeds ({sorted(before['seeds'])}, {sorted(after['seeds'])})")
    b, a = scores(before), scores(after)
    print(
        f"{before['script']} on {before['env_id']}, {before['total_timesteps']} steps, flags {before['extra'] or 'none'}, "
        f"seeds {', '.join(sorted(b, key=int))}; before: commit {commit(before)}, after: commit {commit(after)}"
    )
    print(f"{'seed':>6}{'final before':>14}{'final after':>13}{'AUC before':>12}{'AUC after':>11}")
    for seed in sorted(b, key=int):
        print(f"{seed:>6}{b[seed]['final']:>14.1f}{a[seed]['final']:>13.1f}{b[seed]['auc']:>12.1f}{a[seed]['auc']:>11.1f}")
    same = True
    for metric in ("final", "auc"):
        x = np.array([a[s][metric] for s in sorted(a, key=int)])
        y = np.array([b[s][metric] for s in sorted(b, key=int)])
        p, low, high = stats.probability_of_improvement(x, y, opts.reps)
        p_above, p_below, labellings = stats.permutation_test(x, y)
        contains = low <= 0.5 <= high
        same &= contains
        print(
            f"{metric:>6}: mean {y.mean():.1f} ± {stats.sample_std(y):.1f} before, {x.mean():.1f} ± {stats.sample_std(x):.1f} "
            f"after; P(after > before) = {p:.2f} [{low:.2f}, {high:.2f}] ({len(x)} against {len(y)} seeds); exact "
            f"permutation p = {p_above:.3g} above, {p_below:.3g} below ({labellings} labellings); "
            + ("the interval contains 0.5" if contains else "the interval excludes 0.5")
        )
    print("same learning" if same else "not the same learning: an interval excludes 0.5")
    return 0 if same else 1


if __name__ == "__main__":
    sys.exit(main())
