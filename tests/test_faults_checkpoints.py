"""Checkpoints and model files no run can go on from (issue 44, rows 12 and 13): a non-finite number
anywhere in their state, or a negative normaliser variance, is refused at load in one line, and "the last
good checkpoint" is never one of them."""

import os

import pytest
import torch
from test_utils import tiny_run

import ppo
from fwvpo_utils.checkpoints import last_good, load_model


def _resumable(run_dir, change):
    path = os.path.join(run_dir, "checkpoint.pt")
    ckpt = torch.load(path, weights_only=False)
    ckpt["iteration"] = 1  # as a run stopped after its first iteration left it
    change(ckpt)
    torch.save(ckpt, path)
    return path


@pytest.mark.parametrize(
    "change, what",
    [
        (lambda c: c["agent"]["obs_normalizer.mean"].fill_(float("nan")), "non-finite obs_normalizer.mean"),
        (lambda c: c["agent"]["actor.0.weight"][0, 0].fill_(float("inf")), "non-finite actor.0.weight"),
        (lambda c: c["optimizer"]["state"][0]["exp_avg_sq"].fill_(float("nan")), "non-finite optimizer.state.0.exp_avg_sq"),
        (lambda c: c["agent"]["obs_normalizer.var"].fill_(-1.0), "a negative variance, obs_normalizer.var"),
    ],
)
def test_a_checkpoint_no_run_can_go_on_from_is_refused_at_resume_and_is_not_the_last_good(tmp_path, monkeypatch, change, what):
    run_dir = tiny_run(tmp_path, monkeypatch, total_timesteps=512)
    path = _resumable(run_dir, change)
    files = {name: os.path.getmtime(os.path.join(run_dir, name)) for name in os.listdir(run_dir)}
    with pytest.raises(SystemExit) as e:
        ppo.main(ppo.Args(resume=run_dir))
    assert str(e.value.code) == f"error: {path} holds {what}; no run can go on from it: start the run anew"
    assert {name: os.path.getmtime(os.path.join(run_dir, name)) for name in os.listdir(run_dir)} == files
    assert last_good(path) == f"the checkpoint in {run_dir} (step 512) holds {what}: no run can go on from it"


@pytest.mark.parametrize(
    "change, what",
    [
        (lambda m: m["obs_normalizer.var"].fill_(-1.0), "a negative variance, obs_normalizer.var"),
        (lambda m: m["obs_normalizer.mean"].fill_(float("nan")), "non-finite weights: obs_normalizer.mean"),
    ],
)
def test_a_model_with_a_negative_variance_or_a_non_finite_buffer_is_refused_in_one_line(tmp_path, monkeypatch, change, what):
    run_dir = tiny_run(tmp_path, monkeypatch, save_model=True)
    path = os.path.join(run_dir, "ppo.model")
    model = torch.load(path, weights_only=True)
    change(model["model"])
    torch.save(model, path)
    args = ppo.Args(load_model=path)
    with pytest.raises(SystemExit) as e:
        load_model(path, ppo.resolve_args(args), torch.device("cpu"), "ppo", ppo.make_agent)
    assert str(e.value.code) == f"error: {path} holds {what}; it cannot be evaluated, retrain it"
