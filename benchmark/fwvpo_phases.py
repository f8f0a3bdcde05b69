"""Where an FWVPO run spends its time: trains for a few iterations with timers around the update's
phases and prints each one's seconds and share of the whole run (rollout and logging included).

    python benchmark/fwvpo_phases.py --env-id CartPole-v1 --steps 4000
    python benchmark/fwvpo_phases.py --script fwvpo_continuous.py --env-id Hopper-v4 --steps 4096

train_critics and critic_samples run inside functional_regulariser, so its share includes theirs.
The backward pass and the optimiser step are not wrapped: they are in the remainder.
"""

import argparse
import collections
import importlib.util
import os
import tempfile
import time

import torch

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PHASES = ["ppo_loss", "functional_regulariser", "train_critics", "critic_samples", "draw_measurement_set"]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", default="fwvpo_ppo.py", choices=["fwvpo_ppo.py", "fwvpo_continuous.py"])
    parser.add_argument("--env-id", default="CartPole-v1")
    parser.add_argument("--steps", type=int, default=4000, help="training steps (a few iterations)")
    opts = parser.parse_args()
    if opts.steps <= 0:
        raise SystemExit("error: --steps must be positive")
    spec = importlib.util.spec_from_file_location(opts.script[:-3], os.path.join(ROOT, opts.script))
    fwvpo = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(fwvpo)

    seconds = collections.defaultdict(float)

    def timed(name):
        fn = getattr(fwvpo, name)

        def wrapper(*args, **kwargs):
            t = time.perf_counter()
            out = fn(*args, **kwargs)
            seconds[name] += time.perf_counter() - t
            return out

        return wrapper

    # main() looks these names up in the module when it calls them, so the wrappers take their place
    for name in PHASES:
        setattr(fwvpo, name, timed(name))
    torch.set_num_threads(1)
    os.chdir(tempfile.mkdtemp())  # the run's logs go to a scratch folder
    start = time.perf_counter()
    fwvpo.main(fwvpo.Args(env_id=opts.env_id, total_timesteps=opts.steps, eval_episodes=0))
    total = time.perf_counter() - start
    print(f"\n{opts.script} on {opts.env_id}, {opts.steps} steps: {total:.1f} s")
    for name in PHASES:
        print(f"  {name:24s} {seconds[name]:6.1f} s  {100 * seconds[name] / total:3.0f} %")


if __name__ == "__main__":
    main()
