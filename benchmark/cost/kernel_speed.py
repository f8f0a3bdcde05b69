"""Each kernel of fwvpo_utils/kernels.py against the plain op it stands for, on the shapes of the updates it
serves: the median time of a call (forward, and forward with backward), one torch thread and glibc set as the
scripts' start-up sets it, and the minor page faults an epoch of fwvpo_ppo.py's update on CartPole-v1 with
glibc's defaults and with `keep_freed_memory` (each a fresh process, one iteration).

    python benchmark/cost/kernel_speed.py

The figures are this machine's at the moment: compare the ratios on one line, measured together.
"""

import os
import statistics
import subprocess
import sys
import time

import torch

from benchmark.runner import ROOT
from fwvpo_utils import kernels

N, B = 10, 2000  # CartPole's update: 10 weight draws of a 2,000-step rollout


def median_ms(fn, repeats=30) -> float:
    for _ in range(3):
        fn()
    times = []
    for _ in range(repeats):
        start = time.thread_time()
        fn()
        times.append(time.thread_time() - start)
    return 1000 * statistics.median(times)


def forward_backward(op, *inputs):
    leaves = [x.detach().clone().requires_grad_(True) for x in inputs]

    def run():
        out = op(*leaves)
        out.backward(torch.ones_like(out))

    return run


def gram_matrices(draws=256, points=64):
    """fbnn_kl_ppo.py's SSGE Gram matrices [2, draws, draws] of draws that lie near a few directions, as the
    function draws on a measurement set do (~20 eigenpairs reach 0.99 of the trace)."""
    x = torch.randn(2, draws, 4, dtype=torch.float64) @ torch.randn(4, points, dtype=torch.float64)
    sq = torch.cdist(x, x).square()
    return torch.exp(-sq / (2 * sq.flatten(1).median(-1).values[:, None, None]))


def top_99(eigvals):
    descending = eigvals.flip(-1)
    return (descending.cumsum(-1) / descending.sum(-1, keepdim=True) < 0.99).sum(-1) + 1


def rows():
    torch.manual_seed(0)
    hidden = torch.randn(N, B, 64)
    bias, weight = torch.randn(N, 1, 2), torch.randn(N, 64, 2)
    wide_bias, wide_weight = torch.randn(N, 1, 64), torch.randn(N, 64, 64) / 8
    first_weight = torch.randn(N, 4, 64) / 2
    kl_bias, kl_hidden, kl_weight = torch.randn(256, 1, 64), torch.randn(256, 64, 64), torch.randn(256, 64, 64) / 8
    logits = torch.randn(N, B, 2)
    cases = [
        ("tanh [10, 2000, 64]", (torch.tanh, kernels.tanh), (hidden,)),
        ("narrow baddbmm [10, 2000, 64] -> 2", (torch.baddbmm, kernels.baddbmm), (bias, hidden, weight)),
        ("hidden baddbmm [10, 2000, 64] -> 64", (torch.baddbmm, kernels.baddbmm), (wide_bias, hidden, wide_weight)),
        ("first baddbmm [10, 2000, 4] -> 64", (torch.baddbmm, kernels.baddbmm), (wide_bias, hidden[..., :4], first_weight)),
        ("KL baddbmm [256, 64, 64] -> 64", (torch.baddbmm, kernels.baddbmm), (kl_bias, kl_hidden, kl_weight)),
        ("log_softmax [10, 2000, 2]", (lambda x: x.log_softmax(-1), kernels.log_softmax), (logits,)),
    ]
    for name, (plain, kernel), inputs in cases:
        plain_f, kernel_f = median_ms(lambda: plain(*inputs)), median_ms(lambda: kernel(*inputs))
        plain_b, kernel_b = median_ms(forward_backward(plain, *inputs)), median_ms(forward_backward(kernel, *inputs))
        yield name, plain_f, kernel_f, plain_b, kernel_b
    gram = gram_matrices()  # no gradient: SSGE takes none
    eigh_ms = median_ms(lambda: torch.linalg.eigh(gram))
    yield "largest_eigh [2, 256, 256], 0.99", eigh_ms, median_ms(lambda: kernels.largest_eigh(gram, top_99)), None, None


FAULTS = """
import os, resource, statistics, sys, tempfile, warnings
warnings.filterwarnings("ignore")
import fwvpo_ppo  # from the working folder, the project's root
from fwvpo_utils import kernels
from fwvpo_utils.runs import parse_args
os.chdir(tempfile.mkdtemp())
if not {keep}:
    kernels.keep_freed_memory = lambda: False  # glibc's defaults
faults, loss = [], fwvpo_ppo.ppo_loss
def counted(*args, **kwargs):
    faults.append(resource.getrusage(resource.RUSAGE_SELF).ru_minflt)
    return loss(*args, **kwargs)
fwvpo_ppo.ppo_loss = counted
flags = ["--total-timesteps", "2000", "--eval-episodes", "0", "--checkpoint-every", "0"]
sys.stdout = open(os.devnull, "w")
fwvpo_ppo.main(parse_args(fwvpo_ppo.Args, flags))
sys.stdout = sys.__stdout__
print(statistics.median(b - a for a, b in zip(faults[10:], faults[11:])))
"""


def faults_per_epoch(keep: bool) -> float:
    """The median minor page faults an epoch of fwvpo_ppo.py's update on CartPole-v1 (one iteration, base paper)."""
    code = FAULTS.format(keep=keep)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT)
    return float(out.stdout.split()[-1])


def main():
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # scipy's, for largest_eigh, as a run's start-up sets it
    torch.set_num_threads(1)
    kernels.keep_freed_memory()  # as the scripts run
    print(f"{'op':<38}{'plain ms':>10}{'kernel ms':>11}{'ratio':>7}{'with backward':>15}{'kernel':>8}{'ratio':>7}")
    for name, plain_f, kernel_f, plain_b, kernel_b in rows():
        backward = f"{plain_b:>15.3f}{kernel_b:>8.3f}{plain_b / kernel_b:>7.2f}" if plain_b else f"{'-':>15}{'-':>8}{'-':>7}"
        print(f"{name:<38}{plain_f:>10.3f}{kernel_f:>11.3f}{plain_f / kernel_f:>7.2f}{backward}")
    default, kept = faults_per_epoch(False), faults_per_epoch(True)
    print(
        f"fwvpo_ppo.py on CartPole-v1, minor page faults an epoch: {default:.0f} with glibc's defaults, {kept:.0f} with keep_freed_memory"
    )


if __name__ == "__main__":
    main()
