"""A change made for speed must not change a number the algorithm computes: each script trains a
few tiny iterations under each base, and its final weights and logged losses must equal those
recorded in tests/same_numbers.json (to float32 rounding noise, so that a machine whose kernels
sum in another order still passes; a changed algorithm moves them by orders of magnitude more).

After a change that is meant to change the numbers, record them again and say so in the commit:

    OMP_NUM_THREADS=1 python tests/test_same_numbers.py --write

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
FWVPO_TINY = dict(num_function_samples=3, measurement_size=8, pool_size=64, critic_steps=2)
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
    """Each final weight tensor as (sum, sum of squares, first values) and each logged loss series."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    sys.path.insert(0, str(ROOT))
    module = __import__(script)
    own = {"ppo": {}, "bnn_kl_ppo": BNN_TINY, "fbnn_kl_ppo": FBNN_TINY}.get(script, FWVPO_TINY)
    flags = dict(TINY, **own)
    with tempfile.TemporaryDirectory() as tmp, chdir(tmp):
        module.main(module.Args(env_id=env_id, base=base, exp_name="same", **flags))
        (model,) = glob.glob(f"runs/*/{script}.model")
        weights = torch.load(model, weights_only=True)["model"]
        acc = EventAccumulator(os.path.dirname(model), size_guidance={"scalars": 0})
        acc.Reload()
        losses = {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"] if tag.startswith(LOGGED)}
    tensors = {
        name: [t.double().sum().item(), t.double().square().sum().item(), t.flatten()[:4].double().tolist()]
        for name, t in weights.items()
        if t.is_floating_point()
    }
    return dict(weights=tensors, losses=losses)


def _close(a, b):
    return abs(a - b) <= 1e-6 + 1e-5 * abs(b)


@pytest.mark.parametrize("script, env_id, base", CASES)
def test_weights_and_losses_are_the_recorded_ones(script, env_id, base):
    recorded = json.loads(RECORD.read_text())[f"{script} {env_id} {base}"]
    now = summary(script, env_id, base)
    assert now["weights"].keys() == recorded["weights"].keys()
    for name, (s, sq, first) in recorded["weights"].items():
        ns, nsq, nfirst = now["weights"][name]
        assert _close(ns, s) and _close(nsq, sq) and all(map(_close, nfirst, first)), name
    assert now["losses"].keys() == recorded["losses"].keys()
    for tag, values in recorded["losses"].items():
        assert len(now["losses"][tag]) == len(values) and all(map(_close, now["losses"][tag], values)), tag


if __name__ == "__main__":
    if sys.argv[1:] != ["--write"]:
        raise SystemExit(__doc__)
    torch.set_num_threads(1)
    record = {f"{s} {e} {b}": summary(s, e, b) for s, e, b in CASES}
    RECORD.write_text(json.dumps(record, indent=1) + "\n")
    print(f"wrote {RECORD} ({len(record)} runs)")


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
