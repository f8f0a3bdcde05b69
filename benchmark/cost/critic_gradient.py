"""Does the critics' hand-written ascent gradient pay for itself? A whole FWVPO run with
LipschitzCritics.set_ascent_gradients as the scripts have it, against the same run with that step
computed by autograd's double backward (what tests/test_fwvpo.py holds it equal to), in turn, each in
a process of its own; the CPU seconds of each run and their ratio per round are printed.

    python benchmark/cost/critic_gradient.py --steps 10000 --rounds 3
    python benchmark/cost/critic_gradient.py --script fwvpo_continuous.py --env-id Hopper-v4 --steps 10240

The project keeps a hand-written gradient only where it saves at least 10 % of a whole run.
"""

import argparse
import os
import resource
import statistics
import subprocess
import sys
import tempfile

from benchmark.runner import ROOT, load_script


def autograd_ascent(self, rows, dout, eps, penalty_coef):
    """WGAN-GP's ascent step by autograd: the input gradient kept in the graph, then backward."""
    B = rows.shape[1] // 3
    x, y = rows[:, :B], rows[:, B : 2 * B]
    import torch

    with torch.enable_grad():
        x_hat = (eps * x + (1 - eps) * y).requires_grad_()
        (grad,) = torch.autograd.grad(self(x_hat).sum(), x_hat, create_graph=True)
        penalty = ((grad.square().sum(-1) + 1e-12).sqrt() - 1).square().mean(1)
        gap = self(x).mean(1) - self(y).mean(1)
        self.zero_grad()
        (penalty_coef * penalty - gap).sum().backward()
    return penalty.detach()


def train(script: str, env_id: str, steps: int, autograd: bool):
    """One whole run in this process (the child's side)."""
    module = load_script(os.path.join(ROOT, script))
    if autograd:
        module.LipschitzCritics.set_ascent_gradients = autograd_ascent
    with tempfile.TemporaryDirectory() as tmp:
        os.chdir(tmp)
        module.main(module.Args(env_id=env_id, total_timesteps=steps, eval_episodes=0, checkpoint_every=0))


def cpu_seconds(script: str, env_id: str, steps: int, autograd: bool) -> float:
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    cmd = [sys.executable, __file__, "--child", script, env_id, str(steps), str(int(autograd))]
    out = subprocess.run(cmd, capture_output=True, text=True, env=dict(os.environ, OMP_NUM_THREADS="1"))
    if out.returncode != 0:
        raise SystemExit(f"error: the run failed:\n{out.stderr[-2000:]}")
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    return (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", default="fwvpo_ppo.py", choices=["fwvpo_ppo.py", "fwvpo_continuous.py"])
    parser.add_argument("--env-id", default="CartPole-v1")
    parser.add_argument("--steps", type=int, default=10_000)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--child", nargs=4, help=argparse.SUPPRESS)
    opts = parser.parse_args()
    if opts.child:
        script, env_id, steps, autograd = opts.child
        train(script, env_id, int(steps), autograd == "1")
        return
    if opts.steps <= 0 or opts.rounds <= 0:
        raise SystemExit("error: --steps and --rounds must be positive")
    ratios = []
    for r in range(opts.rounds):
        # the order alternates, so that a machine whose speed drifts favours neither
        order = [False, True] if r % 2 == 0 else [True, False]
        seconds = {autograd: cpu_seconds(opts.script, opts.env_id, opts.steps, autograd) for autograd in order}
        ratios.append(seconds[False] / seconds[True])
        print(
            f"round {r + 1}: hand-written {seconds[False]:.1f} s, autograd {seconds[True]:.1f} s of CPU; "
            f"hand-written / autograd {ratios[-1]:.3f}",
            flush=True,
        )
    print(
        f"{opts.script} {opts.env_id} {opts.steps} steps: hand-written / autograd, median of {opts.rounds} rounds "
        f"{statistics.median(ratios):.3f} (each {', '.join(f'{x:.3f}' for x in ratios)})"
    )


if __name__ == "__main__":
    main()
