"""A change made for speed must not change a number the algorithm computes: each script trains a
few tiny iterations under each base, and its final weights and logged losses must equal those
recorded in tests/same_numbers.json, to a tolerance that holds on any x86-64 CPU.

Another CPU rounds in another order (ATen's vector kernels by ATEN_CPU_CAPABILITY, MKL's by the
CPU and MKL_ENABLE_INSTRUCTIONS, a reduction split over OMP threads), so the same seed is not the
same run bit for bit there. The tolerances below are about ten times the largest difference
measured between every pair of ATEN_CPU_CAPABILITY=default/avx2, MKL_ENABLE_INSTRUCTIONS=SSE4_2
or not, OMP_NUM_THREADS=1/2 (`python tests/test_same_numbers.py --spread A.pt B.pt ...` prints it
from files `--dump` wrote), and far below what a dropped term or a flipped sign moves. Each is
relative to its quantity's own scale: a weight's to its tensor's root mean square, a loss's to the
largest magnitude of its series, since diagnostics such as approx_kl are differences of nearly
equal numbers. Under `--base cleanrl` the tiny runs take 4 minibatches: Hopper's 32 minibatches of
4 samples, each with FWVPO's critic steps, turn a rounding difference into another run.

After a change that is meant to change the numbers, record them again and say so in the commit:

    OMP_NUM_THREADS=1 python tests/test_same_numbers.py --write

A refactor must leave the numbers identical, bit for bit, on the machine it runs on: there compare
the checkouts themselves, `python benchmark/cost/same_numbers.py --before ../before`.

And a speed-up a user with more cores reaches for, several envs (`--num-envs`), must keep working.
"""

import glob
import json
import math
import os
import sys
import tempfile
from contextlib import chdir
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
RECORD = Path(__file__).resolve().parent / "same_numbers.json"
TINY = dict(total_timesteps=256, num_steps=128, update_epochs=2, eval_episodes=0, checkpoint_every=0, save_model=True)
BNN_TINY = dict(num_function_samples=3)
FBNN_TINY = dict(num_function_samples=3, measurement_max=64)
# Every term of eq. (12) at a weight where dropping it moves the numbers far past the tolerances:
# fwvpo_ppo.py's defaults (fwvpo_continuous.py's have alpha-old 1 and a sigma learning rate of 0.01).
FWVPO_TINY = dict(
    num_function_samples=3,
    measurement_size=8,
    pool_size=64,
    critic_steps=2,
    alpha_old=0.1,
    alpha_prior=0.01,
    alpha_marginal=0.1,
    learning_rate_sigma=3e-3,
)
CLEANRL_TINY = dict(num_minibatches=4)
# Measured spread (the --spread of the configurations in the docstring) and the tolerances taken.
WEIGHT_TOL = 1e-4
LOSS_TOL = 1e-2
CASES = [
    (script, env_id, base)
    for script, envs in (
        ("ppo", ("CartPole-v1", "Hopper-v4")),
        ("bnn_kl_ppo", ("CartPole-v1", "Hopper-v4")),
        ("fbnn_kl_ppo", ("CartPole-v1", "Hopper-v4")),
        ("fwvpo_ppo", ("CartPole-v1",)),
        ("fwvpo_continuous", ("Hopper-v4",)),
    )
    for env_id in envs
    for base in ("paper", "cleanrl")
]
# The losses logged once an iteration; the learning rates, SPS and episode returns are left out.
LOGGED = ("losses/",)


def summary(script: str, env_id: str, base: str) -> dict:
    """Each final weight tensor as (sum, sum of squares, first values, size) and each logged loss series."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    sys.path.insert(0, str(ROOT))
    module = __import__(script)
    own = {"ppo": {}, "bnn_kl_ppo": BNN_TINY, "fbnn_kl_ppo": FBNN_TINY}.get(script, FWVPO_TINY)
    flags = dict(TINY, **own, **(CLEANRL_TINY if base == "cleanrl" else {}))
    with tempfile.TemporaryDirectory() as tmp, chdir(tmp):
        module.main(module.Args(env_id=env_id, base=base, exp_name="same", **flags))
        (model,) = glob.glob(f"runs/*/{script}.model")
        weights = torch.load(model, weights_only=True)["model"]
        acc = EventAccumulator(os.path.dirname(model), size_guidance={"scalars": 0})
        acc.Reload()
        losses = {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"] if tag.startswith(LOGGED)}
    tensors = {
        name: [t.double().sum().item(), t.double().square().sum().item(), t.flatten()[:4].double().tolist(), t.numel()]
        for name, t in weights.items()
        if t.is_floating_point()
    }
    return dict(weights=tensors, losses=losses)


def differences(now: dict, recorded: dict) -> dict:
    """Each compared quantity's difference from the recorded one, in units of its own scale."""
    assert now["weights"].keys() == recorded["weights"].keys()
    assert now["losses"].keys() == recorded["losses"].keys()
    out = {}
    for name, (s, sq, first, numel) in recorded["weights"].items():
        ns, nsq, nfirst, _ = now["weights"][name]
        norm = max(math.sqrt(sq), 1e-12)
        out[f"{name} sum"] = abs(ns - s) / norm
        out[f"{name} sum of squares"] = abs(nsq - sq) / norm**2
        out[f"{name} first values"] = max((abs(a - b) for a, b in zip(nfirst, first)), default=0.0) / (norm / math.sqrt(numel))
    for tag, values in recorded["losses"].items():
        assert len(now["losses"][tag]) == len(values), tag
        scale = max(max(map(abs, values)), 1e-12)
        out[tag] = max(abs(a - b) for a, b in zip(now["losses"][tag], values)) / scale
    return out


@pytest.mark.parametrize("script, env_id, base", CASES)
def test_weights_and_losses_are_the_recorded_ones(script, env_id, base):
    recorded = json.loads(RECORD.read_text())[f"{script} {env_id} {base}"]
    diff = differences(summary(script, env_id, base), recorded)
    off = {k: f"{v:.1e}" for k, v in diff.items() if v > (LOSS_TOL if k.startswith(LOGGED) else WEIGHT_TOL)}
    assert not off, f"differ from tests/same_numbers.json beyond the cross-CPU tolerance: {off}"


if __name__ == "__main__":
    if sys.argv[1:2] == ["--write"] and len(sys.argv) == 2:
        torch.set_num_threads(1)
        record = {f"{s} {e} {b}": summary(s, e, b) for s, e, b in CASES}
        RECORD.write_text(json.dumps(record, indent=1) + "\n")
        print(f"wrote {RECORD} ({len(record)} runs)")
    elif sys.argv[1:2] == ["--dump"] and len(sys.argv) == 3:
        record = {f"{s} {e} {b}": summary(s, e, b) for s, e, b in CASES}
        Path(sys.argv[2]).write_text(json.dumps(record) + "\n")
    elif sys.argv[1:2] == ["--spread"] and len(sys.argv) >= 4:
        dumps = [json.loads(Path(f).read_text()) for f in sys.argv[2:]]
        for case in dumps[0]:
            worst_w = worst_l = 0.0
            for i, a in enumerate(dumps):
                for b in dumps[i + 1 :]:
                    for k, v in differences(a[case], b[case]).items():
                        if k.startswith(LOGGED):
                            worst_l = max(worst_l, v)
                        else:
                            worst_w = max(worst_w, v)
            print(
                f"{case:40s} weights {worst_w:.1e} (tolerance {WEIGHT_TOL:.0e})  losses {worst_l:.1e} (tolerance {LOSS_TOL:.0e})"
            )
    else:
        raise SystemExit(__doc__)


@pytest.mark.parametrize(
    "script, env_id",
    [
        ("ppo", "Hopper-v4"),
        ("bnn_kl_ppo", "CartPole-v1"),
        ("fbnn_kl_ppo", "CartPole-v1"),
        ("fwvpo_ppo", "CartPole-v1"),
        ("fwvpo_continuous", "Hopper-v4"),
    ],
)
@pytest.mark.parametrize("base", ["paper", "cleanrl"])
def test_several_envs_train_in_every_script(script, env_id, base):
    """--num-envs > 1 (for a machine with more cores): the rollout, the returns and the update take
    [T, num_envs] buffers; every logged loss is finite and each env's episodes are logged."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    sys.path.insert(0, str(ROOT))
    module = __import__(script)
    own = {"ppo": {}, "bnn_kl_ppo": BNN_TINY, "fbnn_kl_ppo": FBNN_TINY}.get(script, FWVPO_TINY)
    flags = dict(TINY, **own, num_envs=3, num_steps=64, total_timesteps=3 * 64 * 2)
    with tempfile.TemporaryDirectory() as tmp, chdir(tmp):
        module.main(module.Args(env_id=env_id, base=base, exp_name="envs", **flags))
        (run_dir,) = glob.glob("runs/*")
        acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
        acc.Reload()
        tags = acc.Tags()["scalars"]
        losses = [e.value for tag in tags if tag.startswith(LOGGED) for e in acc.Scalars(tag)]
        assert losses and all(map(math.isfinite, losses))
        assert len(acc.Scalars("charts/episodic_return")) >= 3
