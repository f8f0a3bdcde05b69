"""What an arm is: sigma's change from its initial value and each regulariser term's share of the actor's
gradient, as the scripts compute and log them, as benchmark/mechanism.py reads them, and its labels."""

import math
from types import SimpleNamespace

import numpy as np
import pytest
import torch
from torch.utils.tensorboard import SummaryWriter

import bnn_kl_ppo
import fbnn_kl_ppo
import fwvpo_continuous
import fwvpo_ppo
from benchmark import mechanism
from benchmark.scalars import read_scalars
from fwvpo_utils import diagnostics

BNN_SCRIPTS = [bnn_kl_ppo, fbnn_kl_ppo, fwvpo_ppo, fwvpo_continuous]
SIGMA_INIT = 0.5


def hand_sigma_change(actor, sigma_init=SIGMA_INIT):
    """Per Bayesian layer the mean |sigma / sigma_0 - 1|, sigma_0 = sigma_init / sqrt(fan-in), in float64."""
    changes = []
    for layer in actor.bayesian_layers():
        rho = np.concatenate([layer.weight_rho.detach().double().flatten().numpy(), layer.bias_rho.detach().double().numpy()])
        sigma = np.log1p(np.exp(rho))
        changes.append(np.abs(sigma / (sigma_init / math.sqrt(layer.weight_rho.shape[0])) - 1).mean())
    return float(np.mean(changes)), float(np.std(changes))


@pytest.mark.parametrize("script", BNN_SCRIPTS, ids=lambda m: m.__name__)
def test_sigma_change_is_zero_at_the_start_and_each_layers_mean_relative_move_after(script):
    actor = script.BNNActor(4, 2, 3, SIGMA_INIT)
    assert diagnostics.sigma_change(actor) == (0.0, 0.0)
    moves = [0.1, 0.3, 0.2]
    with torch.no_grad():
        for layer, c in zip(actor.bayesian_layers(), moves):
            sigma_0 = SIGMA_INIT / math.sqrt(layer.weight_rho.shape[0])
            rho = math.log(math.expm1(sigma_0 * (1 + c)))
            layer.weight_rho.fill_(rho)
            layer.bias_rho.fill_(rho)
            layer.weight_rho[0, 0] = math.log(math.expm1(sigma_0 * (1 - c)))  # a move down counts as much
    mean, spread = diagnostics.sigma_change(actor)
    assert mean == pytest.approx(np.mean(moves), abs=1e-5) and spread == pytest.approx(np.std(moves), abs=1e-5)
    assert (mean, spread) == pytest.approx(hand_sigma_change(actor), abs=1e-6)
    # the stored results' reader computes the same from a saved state dict
    assert mechanism.sigma_change_of_state(actor.state_dict(), SIGMA_INIT) == pytest.approx((mean, spread), abs=1e-7)


@pytest.mark.parametrize("script", BNN_SCRIPTS, ids=lambda m: m.__name__)
def test_a_terms_share_is_its_gradient_norm_over_the_surrogates_and_zero_when_its_coefficient_is(script):
    actor = script.BNNActor(4, 2, 2, SIGMA_INIT)
    agent = SimpleNamespace(actor=actor, actor_parameters=lambda: list(actor.parameters()))
    out = actor(torch.randn(5, 4), 3).square().mean()
    norms = diagnostics.actor_grad_norms(agent, dict(surrogate=out, w_old=3.0 * out, kl=0.0 * out))
    assert norms["grad_share/w_old"] == pytest.approx(3.0, rel=1e-5)
    assert norms["grad_share/kl"] == 0.0
    assert "grad_share/surrogate" not in norms


def logged(run_dir):
    return {tag: [v for _, v in values] for tag, values in read_scalars(str(run_dir)).items()}


FWVPO_TINY = dict(
    num_steps=128, num_minibatches=2, update_epochs=2, measurement_size=16, pool_size=200, pool_capacity=1000, critic_steps=2
)


def test_fwvpo_logs_sigmas_change_as_a_hand_computation_of_its_weights_and_exactly_zero_when_frozen(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = dict(env_id="CartPole-v1", total_timesteps=256, eval_episodes=0, sigma_init=SIGMA_INIT, **FWVPO_TINY)
    agent = fwvpo_ppo.main(fwvpo_ppo.Args(exp_name="learned", **args))
    (run_dir,) = (tmp_path / "runs").glob("*learned*")
    scalars = logged(run_dir)
    assert len(scalars["charts/sigma_change"]) == 2
    assert scalars["charts/sigma_change"][-1] > 0
    hand = hand_sigma_change(agent.actor)
    assert (scalars["charts/sigma_change"][-1], scalars["charts/sigma_change_spread"][-1]) == pytest.approx(hand, abs=1e-6)
    for term in ("w_old", "w_prior", "w_marginal"):
        assert len(scalars[f"grad_share/{term}"]) == 2
    assert all(v > 0 for v in scalars["grad_share/w_marginal"])  # W_Y is never clamped: it always pulls
    read = mechanism.of_run_dir(str(run_dir))
    assert read["source"] == "logged" and read["sigma_change"][-1][1] == pytest.approx(hand[0], abs=1e-6)

    fwvpo_ppo.main(fwvpo_ppo.Args(exp_name="frozen", learning_rate_sigma=0.0, **args))
    (run_dir,) = (tmp_path / "runs").glob("*frozen*")
    scalars = logged(run_dir)
    assert scalars["charts/sigma_change"] == [0.0, 0.0] and scalars["charts/sigma_change_spread"] == [0.0, 0.0]
    assert all(v > 0 for v in scalars["grad_share/w_marginal"])  # the terms still act on mu


def test_a_divergence_with_coefficient_zero_logs_share_zero(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tiny = dict(num_steps=200, num_minibatches=2, update_epochs=2, total_timesteps=400, eval_episodes=0)
    bnn_kl_ppo.main(bnn_kl_ppo.Args(env_id="CartPole-v1", divergence="kl", div_coef=0.0, **tiny))
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert logged(run_dir)["grad_share/kl"] == [0.0, 0.0]


def test_a_run_logged_before_the_scalars_is_read_from_its_gradient_norms_and_saved_weights(tmp_path):
    actor = fwvpo_ppo.BNNActor(4, 2, 2, SIGMA_INIT)
    with torch.no_grad():
        actor.bayesian_layers()[0].weight_rho.add_(0.5)
    writer = SummaryWriter(str(tmp_path))
    for step, (surrogate, old) in enumerate([(2.0, 0.5), (4.0, 0.0)]):
        writer.add_scalar("grad_norm/surrogate", surrogate, step)
        writer.add_scalar("grad_norm/w_old", old, step)
        writer.add_scalar("grad_norm_sigma/w_old", old, step)
    writer.close()
    torch.save(dict(model=actor.state_dict(), global_step=7, args=dict(sigma_init=SIGMA_INIT)), tmp_path / "fwvpo_ppo.model")
    read = mechanism.of_run_dir(str(tmp_path))
    assert read["share"] == {"w_old": [[0, 0.25], [1, 0.0]]}
    (step, mean, spread), *_ = read["sigma_change"]
    assert step == 7 and (mean, spread) == pytest.approx(hand_sigma_change(actor), abs=1e-6)


def test_a_ppo_run_has_no_numbers_to_read(tmp_path, monkeypatch):
    import ppo

    monkeypatch.chdir(tmp_path)
    ppo.main(ppo.Args(env_id="CartPole-v1", total_timesteps=256, num_steps=128, eval_episodes=0, save_model=True))
    (run_dir,) = (tmp_path / "runs").iterdir()
    assert mechanism.of_run_dir(str(run_dir)) is None


def stored(sigma_change, shares, script="fwvpo_ppo.py"):
    return dict(
        spec=dict(script=script),
        mechanism=dict(
            source="logged",
            sigma_change=[[0, 0.0, 0.0], [100, sigma_change, 0.0]],
            share={name: [[0, v], [100, v]] for name, v in shares.items()},
        ),
    )


def test_an_arm_with_sigma_frozen_and_no_share_is_labelled_ppo_with_fixed_weight_noise_and_one_with_sigma_moving_is_not():
    frozen = mechanism.arm_row([stored(0.0, {"w_old": 0.0}), stored(0.0, {"w_old": 0.0})])
    assert frozen["label"] == "PPO with fixed weight noise" and frozen["measured"] == 2
    moving = mechanism.arm_row([stored(0.4, {"w_old": 0.0})])
    assert moving["label"] == "a learned posterior, its terms negligible" and moving["sigma_change"][0] == pytest.approx(0.4)
    no_term = mechanism.arm_row([stored(1.19, {}), stored(0.92, {})])
    assert no_term["label"] == "a learned posterior, no regulariser" and no_term["sigma_change"][0] == pytest.approx(1.055)
    acting = mechanism.arm_row([stored(0.0, {"w_old": 0.01}), stored(0.3, {"w_old": 0.2})])
    assert acting["label"] is None and acting["shares"] == {"w_old": 0.2}
    frozen_acting = mechanism.arm_row([stored(0.001, {"w_prior": 0.13, "w_old": 0.0})])
    assert frozen_acting["label"] == "its terms on fixed weight noise (sigma moved < 5 %)"
    unmeasured = mechanism.arm_row([dict(spec=dict(script="fwvpo_ppo.py"))])
    assert unmeasured["measured"] == 0 and unmeasured["sigma_change"] is None and unmeasured["label"] is None


def test_a_stored_result_gets_the_numbers_of_a_run_only_when_its_curve_is_that_runs(tmp_path):
    import json

    run_dir = tmp_path / "run"
    writer = SummaryWriter(str(run_dir))
    for step, ret in ((10, 12.0), (25, 14.5)):
        writer.add_scalar("charts/episodic_return", ret, step)
    writer.add_scalar("charts/sigma_change", 0.2, 25)
    writer.add_scalar("charts/sigma_change_spread", 0.01, 25)
    writer.add_scalar("grad_share/w_old", 0.3, 25)
    writer.close()
    same, other = tmp_path / "same.json", tmp_path / "other.json"
    same.write_text(json.dumps(dict(curve=[[10, 12.0], [25, 14.5]])))
    other.write_text(json.dumps(dict(curve=[[10, 12.0], [25, 14.501]])))
    with pytest.raises(SystemExit, match="not attached"):
        mechanism.attach(str(other), str(run_dir))
    assert "mechanism" not in json.loads(other.read_text())
    mechanism.attach(str(same), str(run_dir))
    row = mechanism.arm_row([json.loads(same.read_text())])
    assert (
        row["measured"] == 1
        and row["sigma_change"] == pytest.approx((0.2, 0.01))
        and row["shares"]["w_old"] == pytest.approx(0.3)
    )


def test_a_change_is_a_percentage_with_two_digits_below_100_and_whole_past_it():
    from benchmark.reproduce import _percent

    assert (_percent(0.00013), _percent(0.5), _percent(1.19), _percent(0.0)) == ("0.013%", "50%", "119%", "0%")
