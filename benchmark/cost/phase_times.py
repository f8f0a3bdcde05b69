"""Where a training run spends its time: trains for a few iterations with timers around the
script's phases and prints each one's seconds and share of the whole run (start-up excluded). The
seconds are the main thread's CPU time, so that other processes on a shared machine do not move
them (the scripts run one torch thread; tensorboard's writer thread is left out).

    python benchmark/cost/phase_times.py --script fwvpo_ppo.py --env-id CartPole-v1 --steps 4000
    python benchmark/cost/phase_times.py --script fwvpo_continuous.py --env-id Hopper-v4 --steps 4096
    python benchmark/cost/phase_times.py --script fbnn_kl_ppo.py --env-id CartPole-v1 --steps 4000
    python benchmark/cost/phase_times.py --script ppo.py --env-id Hopper-v4 --steps 8192 -- --base cleanrl

Phases nest: an indented phase runs inside the one above it, so its share is part of that one's.
`env` is every step of a vector env (its wrappers included); `observations` the running
statistics' update and the normalisation; `acting` the policy and value pass of each rollout step;
`backward` each `.backward()` and `optimizer` each Adam step not made inside another timed phase
(FWVPO's critics make theirs inside `train_critics`). The logging, the buffers and the Python loop
are the remainder. Training flags for the script go after `--`.
"""

import argparse
import collections
import os
import sys
import tempfile
import time
import warnings

import torch

from benchmark.runner import ROOT, load_script, script_args, split_at_dashes

# Each script's phases in the order main() reaches them, (depth, name): a module-level function of
# the script, or `acting` and `backward`; mixture_log_prob runs under `--ratio mixture` only.
FWVPO = [
    (0, "env"),
    (0, "observations"),
    (0, "acting"),
    (0, "mixture_log_prob"),
    (0, "draw_measurement_set"),
    (0, "ppo_loss"),
    (0, "functional_regulariser"),
    (1, "train_critics"),
    (1, "critic_samples"),
    (0, "backward"),
    (0, "optimizer"),
]
PHASES = {
    "ppo.py": [(0, "env"), (0, "observations"), (0, "acting"), (0, "ppo_loss"), (0, "backward"), (0, "optimizer")],
    "bnn_kl_ppo.py": [
        (0, "env"),
        (0, "observations"),
        (0, "acting"),
        (0, "mixture_log_prob"),
        (0, "ppo_loss"),
        (1, "weight_divergence"),
        (0, "backward"),
        (0, "optimizer"),
    ],
    # gp_prior_cholesky also serves the logged diagnostic, once an iteration
    "fbnn_kl_ppo.py": [
        (0, "env"),
        (0, "observations"),
        (0, "acting"),
        (0, "mixture_log_prob"),
        (0, "ppo_loss"),
        (1, "gp_prior_cholesky"),
        (1, "functional_kl_surrogate"),
        (0, "backward"),
        (0, "optimizer"),
        (0, "gaussian_kl_diagnostic"),
    ],
    "fwvpo_ppo.py": FWVPO,
    "fwvpo_continuous.py": FWVPO,
}


def main():
    # gymnasium warns at every make of an older env version; the scripts say it once, plainly
    warnings.filterwarnings("ignore", message=".*is out of date.*", category=DeprecationWarning)
    argv = sys.argv[1:]
    argv, extra = split_at_dashes(argv)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", default="fwvpo_ppo.py", choices=sorted(PHASES))
    parser.add_argument("--env-id", default="CartPole-v1")
    parser.add_argument("--steps", type=int, default=4000, help="training steps (a few iterations)")
    opts = parser.parse_args(argv)
    if opts.steps <= 0:
        raise SystemExit("error: --steps must be positive")
    module = load_script(os.path.join(ROOT, opts.script))

    seconds = collections.defaultdict(float)
    running = 0  # timed phases now running: a backward inside one is already counted there

    def timed(name, fn):
        def wrapper(*args, **kwargs):
            nonlocal running
            if name in ("backward", "optimizer") and running:  # inside a timed phase, already counted there
                return fn(*args, **kwargs)
            running += 1
            t = time.thread_time()
            try:
                return fn(*args, **kwargs)
            finally:
                seconds[name] += time.thread_time() - t
                running -= 1

        return wrapper

    # main() looks these names up when it calls them, so the wrappers take their place
    phases = PHASES[opts.script]
    for _, name in phases:
        if name == "acting":
            acting = "act" if hasattr(module.Agent, "act") else "get_action_and_value"
            setattr(module.Agent, acting, timed(name, getattr(module.Agent, acting)))
        elif name == "env":
            module.gym.vector.SyncVectorEnv.step = timed(name, module.gym.vector.SyncVectorEnv.step)
        elif name == "observations":
            module.ObsNormalizer.update = timed(name, module.ObsNormalizer.update)
            module.ObsNormalizer.forward = timed(name, module.ObsNormalizer.forward)
        elif name == "optimizer":
            torch.optim.Adam.step = timed(name, torch.optim.Adam.step)
        elif name == "backward":
            torch.Tensor.backward = timed(name, torch.Tensor.backward)
        else:
            setattr(module, name, timed(name, getattr(module, name)))
    torch.set_num_threads(1)
    os.chdir(tempfile.mkdtemp())  # the run's logs go to a scratch folder
    flags = ["--env-id", opts.env_id, "--total-timesteps", str(opts.steps), "--eval-episodes", "0", *extra]
    args = script_args(module, flags)
    # the optimiser's first construction imports torch._dynamo, seconds of start-up that are not training
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    start = time.thread_time()
    module.main(args)
    total = time.thread_time() - start
    print(f"\n{opts.script} on {opts.env_id}, {opts.steps} steps: {total:.1f} s")
    for depth, name in phases:
        print(f"  {'  ' * depth}{name:26s} {seconds[name]:6.1f} s  {100 * seconds[name] / total:3.0f} %")


if __name__ == "__main__":
    main()
