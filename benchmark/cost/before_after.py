"""A training script's cost before and after a change: the script of another checkout (`--before`,
e.g. `git worktree add ../before HEAD~1`) and this one's run in turn in one process, `--rounds`
times in alternating order, and each is timed in the main thread's CPU seconds, so that other
processes on a shared machine move neither. Prints the medians, their ratio and each round's ratio.

    git worktree add ../before HEAD~1
    python benchmark/cost/before_after.py --before ../before --script ppo.py --env-id Hopper-v4 --steps 10240
    python benchmark/cost/before_after.py --before ../before --script ppo.py --env-id Hopper-v4 --steps 8192 -- --base cleanrl

A change for speed must leave the numbers as they were: tests/test_same_numbers.py checks that.
Training flags for both go after `--`.
"""

import argparse
import contextlib
import copy
import io
import os
import statistics
import sys
import tempfile
import time
import warnings

import torch

from benchmark.runner import ROOT, load_script, script_args, split_at_dashes


def main():
    # gymnasium warns at every make of an older env version; the scripts say it once, plainly
    warnings.filterwarnings("ignore", message=".*is out of date.*", category=DeprecationWarning)
    argv = sys.argv[1:]
    argv, extra = split_at_dashes(argv)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--before", required=True, help="the other checkout's folder")
    parser.add_argument("--script", default="ppo.py")
    parser.add_argument("--env-id", default="Hopper-v4")
    parser.add_argument("--steps", type=int, default=10240, help="training steps per run")
    parser.add_argument("--rounds", type=int, default=3)
    opts = parser.parse_args(argv)
    if opts.steps <= 0 or opts.rounds <= 0:
        raise SystemExit("error: --steps and --rounds must be positive")
    for root in (opts.before, ROOT):
        if not os.path.isfile(os.path.join(root, opts.script)):
            raise SystemExit(f"error: no {opts.script} in {root}")
    torch.set_num_threads(1)
    flags = ["--env-id", opts.env_id, "--total-timesteps", str(opts.steps), "--eval-episodes", "0", "--checkpoint-every", "0"]
    modules = {}
    for name, root in (("before", os.path.abspath(opts.before)), ("after", ROOT)):
        module = load_script(os.path.join(root, opts.script), f"{name}_{opts.script[:-3]}")
        # parsed while its checkout's fwvpo_utils is the one imported: a parser may read that package's classes
        modules[name] = module, script_args(module, [*flags, "--exp-name", name, *extra])
    # the optimiser's first construction imports torch._dynamo, seconds of start-up that are not training
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    os.chdir(tempfile.mkdtemp())  # the runs' logs go to a scratch folder
    seconds = {name: [] for name in modules}
    for round_ in range(opts.rounds):
        # the order alternates, so that a drift of the machine's speed within a round favours neither
        for name in ("before", "after") if round_ % 2 == 0 else ("after", "before"):
            module, parsed = modules[name]
            args = copy.deepcopy(parsed)  # a run resolves its args in place: each starts from the command line's
            start = time.thread_time()
            with contextlib.redirect_stdout(io.StringIO()):
                module.main(args)
            seconds[name].append(time.thread_time() - start)
    before, after = (statistics.median(seconds[name]) for name in modules)
    ratios = [a / b for a, b in zip(seconds["after"], seconds["before"])]
    print(
        f"{opts.script} on {opts.env_id}, {opts.steps} steps, flags {extra or 'none'}, medians of {opts.rounds} rounds, "
        f"main-thread CPU: before {before:.2f} s ({opts.steps / before:.0f} SPS), after {after:.2f} s "
        f"({opts.steps / after:.0f} SPS); after / before {after / before:.3f}; each round's after / before "
        f"{', '.join(f'{r:.3f}' for r in ratios)} (median {statistics.median(ratios):.3f})"
    )


if __name__ == "__main__":
    main()
