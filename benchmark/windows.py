"""A learning curve's course, from `benchmark/learning.py`'s summaries: per seed, the mean return of
the episodes that end in each window of `--window` steps (the first, from 0, left out: it is the
learning itself), and the lowest mean of `--episodes` consecutive episodes after `--after` steps,
which shows a dip that a window's mean smooths over.

    python benchmark/windows.py benchmark/results/ppo_CartPole-v1_paper1m.json \\
        benchmark/results/fwvpo_ppo_CartPole-v1_paper1m.json

`--plot PATH` also draws every seed's running mean of `--episodes` episodes, a colour per summary.
"""

import argparse
import json

import numpy as np


def windows(curve, window: int, total: int):
    """Mean return of the episodes ending in [k * window, (k + 1) * window) for k = 1, 2, ...; None where
    no episode ends in a window."""
    steps, returns = np.asarray(curve, dtype=float).T
    means = []
    for start in range(window, total, window):
        inside = returns[(steps >= start) & (steps < start + window)]
        means.append(float(inside.mean()) if len(inside) else None)
    return means


def lowest_run(curve, episodes: int, after: int):
    """The lowest mean of `episodes` consecutive episodes among those ending after step `after`."""
    steps, returns = np.asarray(curve, dtype=float).T
    means = np.convolve(returns, np.ones(episodes) / episodes, mode="valid")
    late = means[steps[episodes - 1 :] >= after]
    return float(late.min()) if len(late) else None


def plot(summaries, episodes: int, path: str):
    """Every seed's running mean of `episodes` episodes against the step its last one ended at, one
    colour per summary, into a PNG at `path`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(8, 4))
    for k, summary in enumerate(summaries):
        for i, run in enumerate(summary["seeds"].values()):
            steps, returns = np.asarray(run["curve"], dtype=float).T
            means = np.convolve(returns, np.ones(episodes) / episodes, mode="valid")
            ax.plot(steps[episodes - 1 :], means, color=f"C{k}", linewidth=0.7, label=summary["script"] if i == 0 else None)
    ax.set_xlabel("time steps")
    ax.set_ylabel(f"mean return of {episodes} episodes")
    ax.set_title(f"{summaries[0]['env_id']}, every seed")
    ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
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
