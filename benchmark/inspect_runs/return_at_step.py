"""Mean return of the last 20 training episodes up to a given step, for each run matching a pattern,
and mean ± sample std over the runs: compares runs at equal steps, including runs stopped early.

    python benchmark/inspect_runs/return_at_step.py --step 100000 'runs/CartPole-v1__learn_ppo_noise_*' 'runs/CartPole-v1__learn_fwvpo_ppo_noise_*'
"""

import argparse
import glob

import numpy as np

from benchmark.scalars import read_scalars


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("patterns", nargs="+", help="glob patterns of run folders, one group each")
    parser.add_argument("--step", type=int, required=True, help="count only episodes that ended by this step")
    parser.add_argument("--last", type=int, default=20)
    opts = parser.parse_args()
    if opts.step <= 0 or opts.last <= 0:
        raise SystemExit("error: --step and --last must be positive")
    for pattern in opts.patterns:
        runs = sorted(glob.glob(pattern))
        if not runs:
            raise SystemExit(f"error: no run folder matches {pattern}")
        lasts = []
        for run in runs:
            scalars = read_scalars(run)
            returns = [v for s, v in scalars["charts/episodic_return"] if s <= opts.step][-opts.last :]
            reached = scalars["charts/SPS"][-1][0]  # logged once an iteration
            if reached < opts.step:
                raise SystemExit(f"error: {run} ends at step {reached}, before {opts.step}")
            lasts.append(np.mean(returns))
            print(f"{run}: {lasts[-1]:.1f}")
        spread = f" ± {np.std(lasts, ddof=1):.1f} (sample std)" if len(lasts) > 1 else ""
        print(f"{pattern} at step {opts.step}: {np.mean(lasts):.1f}{spread} over {len(lasts)} runs\n")


if __name__ == "__main__":
    main()
