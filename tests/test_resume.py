"""Checkpoints and --resume: a run stopped after its checkpoint and resumed logs the same losses and
ends with the same weights as the run that was never stopped."""

import glob
import os

import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import bnn_kl_ppo
import fwvpo_continuous
import fwvpo_ppo
import ppo

TINY = dict(num_steps=128, num_minibatches=2, update_epochs=2, eval_episodes=0, checkpoint_every=2)
CASES = [
    (ppo, dict(env_id="CartPole-v1", obs_noise_var=(0.1,))),  # the noise wrapper's generator
    (ppo, dict(env_id="Hopper-v4", base="cleanrl")),  # MuJoCo's state, reward and observation statistics
    (ppo, dict(env_id="Hopper-v4")),  # the paper's scheduled action std
    (bnn_kl_ppo, dict(env_id="CartPole-v1", num_function_samples=3)),  # the paired ratio's q_old, sigma's group
    (fwvpo_ppo, dict(env_id="CartPole-v1", num_function_samples=3, measurement_size=8, pool_size=64, critic_steps=2)),
    (fwvpo_continuous, dict(env_id="Hopper-v4", num_function_samples=3, measurement_size=8, pool_size=64, critic_steps=2)),
]


def logged(run_dir):
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    tags = [t for t in acc.Tags()["scalars"] if t.startswith(("losses/", "charts/episodic", "grad_norm", "charts/mean"))]
    return {t: [(e.step, e.value) for e in acc.Scalars(t)] for t in tags}


@pytest.mark.parametrize(
    "script, flags", CASES, ids=[f"{s.__name__}-{f['env_id']}-{f.get('base', 'paper')}" for s, f in CASES]
)
def test_a_resumed_run_is_the_run_never_stopped(script, flags, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    steps = 4 * TINY["num_steps"]
    script.main(script.Args(exp_name="whole", total_timesteps=steps, **TINY, **flags))
    (whole,) = glob.glob("runs/*whole*")

    # The second run dies in its third iteration, after its rollout was logged, past the checkpoint
    # of its second: as a kill would stop it. Its resumed log must drop what came after the checkpoint.
    calls = {"n": 0}
    real = script.compute_mc_returns if flags.get("base", "paper") == "paper" else script.compute_gae
    name = real.__name__

    def dies_in_the_third_iteration(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            raise RuntimeError("killed")
        return real(*a, **k)

    monkeypatch.setattr(script, name, dies_in_the_third_iteration)
    with pytest.raises(RuntimeError, match="killed"):
        script.main(script.Args(exp_name="stopped", total_timesteps=steps, **TINY, **flags))
    monkeypatch.setattr(script, name, real)
    (stopped,) = glob.glob("runs/*stopped*")
    assert torch.load(os.path.join(stopped, "checkpoint.pt"), weights_only=False)["iteration"] == 2
    with pytest.raises(SystemExit, match="--resume goes on with the run's own flags; drop --seed"):
        script.main(script.Args(resume=stopped, seed=5))
    script.main(script.Args(resume=stopped))

    a, b = logged(whole), logged(stopped)
    assert a.keys() == b.keys() and len(a["losses/policy_loss"]) == 4
    for tag in a:
        assert a[tag] == b[tag], tag
    end_a = torch.load(os.path.join(whole, "checkpoint.pt"), weights_only=False)
    end_b = torch.load(os.path.join(stopped, "checkpoint.pt"), weights_only=False)
    assert end_a["global_step"] == end_b["global_step"] == steps
    for key, value in end_a["agent"].items():
        assert torch.equal(value, end_b["agent"][key]), key


def test_a_run_stopped_by_a_signal_checkpoints_its_last_whole_iteration(tmp_path, monkeypatch, capsys):
    """With no checkpoint due yet (--checkpoint-every 10), SIGTERM in the third iteration still leaves
    one, at the end of the second, and the stop line names its step; resumed, it is the run never stopped."""
    import fwvpo_utils.runs

    monkeypatch.chdir(tmp_path)
    flags = dict(TINY, checkpoint_every=10, env_id="CartPole-v1", total_timesteps=4 * TINY["num_steps"])
    ppo.main(ppo.Args(exp_name="whole", **flags))
    (whole,) = glob.glob("runs/*whole*")

    calls = {"n": 0}
    real = ppo.compute_mc_returns

    def signalled_in_the_third_iteration(*a, **k):
        calls["n"] += 1
        if calls["n"] == 3:
            fwvpo_utils.runs.stop_on_signal(15, None)
        return real(*a, **k)

    monkeypatch.setattr(fwvpo_utils.runs, "STOP_SIGNAL", [])
    monkeypatch.setattr(ppo, "compute_mc_returns", signalled_in_the_third_iteration)
    with pytest.raises(fwvpo_utils.runs.Stopped):
        ppo.main(ppo.Args(exp_name="stopped", **flags))
    monkeypatch.setattr(ppo, "compute_mc_returns", real)
    monkeypatch.setattr(fwvpo_utils.runs, "STOP_SIGNAL", [])
    (stopped,) = glob.glob("runs/*stopped*")
    out = capsys.readouterr().out
    assert f"stopped by SIGTERM at step 384: the logs are in {stopped}" in out
    assert f"--resume {stopped} goes on from step 256" in out
    assert torch.load(os.path.join(stopped, "checkpoint.pt"), weights_only=False)["global_step"] == 256
    ppo.main(ppo.Args(resume=stopped))
    a, b = logged(whole), logged(stopped)
    assert a == b and len(a["losses/policy_loss"]) == 4
    end_a = torch.load(os.path.join(whole, "checkpoint.pt"), weights_only=False)
    end_b = torch.load(os.path.join(stopped, "checkpoint.pt"), weights_only=False)
    for key, value in end_a["agent"].items():
        assert torch.equal(value, end_b["agent"][key]), key
