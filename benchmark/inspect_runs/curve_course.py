"""A learning curve's course, from `benchmark/learning.py`'s summaries: per seed, the mean return of
the episodes that end in each window of `--window` steps (the first, from 0, left out: it is the
learning itself), and the lowest mean of `--episodes` consecutive episodes after `--after` steps,
which shows a dip that a window's mean smooths over.

    python benchmark/inspect_runs/curve_course.py benchmark/results/ppo_CartPole-v1_paper1m.json \\
        benchmark/results/fwvpo_ppo_CartPole-v1_paper1m.json

`--plot PATH` also draws every seed's running mean of `--episodes` episodes, a colour per summary.
"""

import argparse
import json

from benchmark.stats import lowest_run, window_means


def windows(curve, window: int, total: int):
    """Mean return of the episodes ending in [k * window, (k + 1) * window) for k = 1, 2, ...; None where
    no episode ends in a window."""
    return window_means(curve, window, total, window)


def plot(summaries, episodes: int, path: str):
    """Every seed's running mean of `episodes` episodes against the step its last one ended at, one
    colour per summary, into a PNG at `path`."""
    from benchmark import plots

    curves = {summary["script"]: [run["curve"] for run in summary["seeds"].values()] for summary in summaries}
    plots.seeds(path, None, [(f"{summaries[0]['env_id']}, every seed", curves)], episodes)
    print(f"wrote {path}")


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("summaries", nargs="+", help="learning.py's JSON summaries")
    parser.add_argument("--window", type=int, default=100_000, help="steps per window")
    parser.add_argument("--episodes", type=int, default=20, help="episodes in the running mean")
    parser.add_argument("--after", type=int, default=500_000, help="the step after which the lowest running mean is sought")
    parser.add_argument("--plot", metavar="PATH", help="also draw every seed's running mean into this PNG")
    opts = parser.parse_args()
    if opts.window <= 0 or opts.episodes <= 0 or opts.after < 0:
        raise SystemExit("error: --window and --episodes must be positive, --after >= 0")
    summaries = []
    for path in opts.summaries:
        summary = json.load(open(path))
        summaries.append(summary)
        print(f"{path}: {summary['script']} {summary['env_id']}, {summary['total_timesteps']} steps")
        for seed, run in sorted(summary["seeds"].items(), key=lambda item: int(item[0])):
            means = windows(run["curve"], opts.window, summary["total_timesteps"])
            shown = " ".join("-" if m is None else f"{m:.0f}" for m in means)
            low = lowest_run(run["curve"], opts.episodes, opts.after)
            print(
                f"  seed {seed}: windows of {opts.window} from {opts.window}: {shown}; lowest mean of {opts.episodes} "
                f"episodes after {opts.after}: {'-' if low is None else f'{low:.0f}'}"
            )
    if opts.plot:
        plot(summaries, opts.episodes, opts.plot)


if __name__ == "__main__":
    main()
