"""The two PPO bases: the paper's (Barhate's PPO-PyTorch, appendix G.1) and CleanRL's."""

import glob
from dataclasses import asdict

import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import bnn_kl_ppo
import fbnn_kl_ppo
import fwvpo_continuous
import fwvpo_ppo
import ppo
from fwvpo_utils.checkpoints import load_model

SCRIPTS = [ppo, bnn_kl_ppo, fbnn_kl_ppo, fwvpo_ppo, fwvpo_continuous]


def env_for(family):
    return "Hopper-v4" if family == "mujoco" else "CartPole-v1"


# ------------------------------------------------------------------------------------------------
# Monte-Carlo returns
# ------------------------------------------------------------------------------------------------
def test_mc_returns_match_a_hand_computed_buffer():
    g = 0.9
    # env 0: an episode ends (terminated) at t=1, the next is unfinished at the rollout's end;
    # env 1: a truncation at t=2, not bootstrapped (final value 0), then one more step.
    rewards = torch.tensor([[1.0, 2.0], [3.0, 4.0], [5.0, 6.0], [7.0, 8.0]])
    term = torch.tensor([[0.0, 0.0], [1.0, 0.0], [0.0, 0.0], [0.0, 0.0]])
    trunc = torch.tensor([[0.0, 0.0], [0.0, 0.0], [0.0, 1.0], [0.0, 0.0]])
    returns = ppo.compute_mc_returns(rewards, term, trunc, torch.zeros(4, 2), g, normalise=False)
    expected = torch.tensor(
        [
            [1 + g * 3, 2 + g * 4 + g**2 * 6],
            [3.0, 4 + g * 6],
            [5 + g * 7, 6.0],
            [7.0, 8.0],
        ]
    )
    torch.testing.assert_close(returns, expected)
    # a truncation bootstrapped with its final value (--bootstrap-truncation) adds gamma * V(s_final)
    final_values = torch.zeros(4, 2)
    final_values[2, 1] = 10.0
    boot = ppo.compute_mc_returns(rewards, term, trunc, final_values, g, normalise=False)
    torch.testing.assert_close(boot[2, 1], torch.tensor(6 + g * 10.0))
    torch.testing.assert_close(boot[0, 1], expected[0, 1] + g**3 * 10.0)
    # normalised by the batch's mean and sample std, as Barhate does
    normalised = ppo.compute_mc_returns(rewards, term, trunc, torch.zeros(4, 2), g, normalise=True)
    torch.testing.assert_close(normalised, (expected - expected.mean()) / (expected.std() + 1e-7))


def test_paper_base_loss_is_barhates_formula():
    """Barhate's loss, -min(r A, clip(r) A) + 0.5 MSE(V, R) - 0.01 H with A = R - V(s).detach() from the
    critic as it is at this epoch: the same value and the same gradients."""
    torch.manual_seed(0)
    args = ppo.resolve_args(ppo.Args(env_id="CartPole-v1"))
    agent = ppo.Agent(4, ppo.gym.spaces.Discrete(2), False, **ppo.model_head(asdict(args)))
    obs, actions = torch.randn(64, 4), torch.randint(0, 2, (64,))
    with torch.no_grad():
        logprobs = agent.distribution(obs).log_prob(actions) + 0.3 * torch.randn(64)
    returns = torch.randn(64)
    stale_advantages, stale_values = torch.randn(64), torch.randn(64)  # mc uses neither
    loss, terms, _ = ppo.ppo_loss(agent, obs, actions, logprobs, stale_advantages, returns, stale_values, args)
    agent.zero_grad()
    loss.backward()
    grads = [p.grad.clone() for p in agent.parameters()]

    dist = torch.distributions.Categorical(logits=agent.actor(obs))
    value = agent.critic(obs).view(-1)
    ratio = (dist.log_prob(actions) - logprobs).exp()
    adv = returns - value.detach()
    surrogate = torch.min(ratio * adv, ratio.clamp(0.8, 1.2) * adv)
    barhate = (-surrogate + 0.5 * ((value - returns) ** 2).mean() - 0.01 * dist.entropy()).mean()
    agent.zero_grad()
    barhate.backward()
    assert ((ratio - 1).abs() > 0.2).any()  # the batch clips
    torch.testing.assert_close(loss, barhate)
    torch.testing.assert_close(terms["policy_loss"], -surrogate.mean())
    for grad, p in zip(grads, agent.parameters()):
        torch.testing.assert_close(grad, p.grad)


def test_action_std_schedule():
    assert ppo.action_std_at(0) == 0.6
    assert ppo.action_std_at(249_999) == 0.6
    assert ppo.action_std_at(250_000) == 0.55
    assert ppo.action_std_at(2_250_000) == pytest.approx(0.15)
    assert ppo.action_std_at(3_000_000) == 0.1


def test_paper_continuous_head_is_a_tanh_mean_with_the_fixed_std():
    args = ppo.resolve_args(ppo.Args(env_id="Hopper-v4"))
    agent = ppo.Agent(11, ppo.gym.spaces.Box(-1, 1, (3,)), False, **ppo.model_head(asdict(args)))
    assert "actor_logstd" not in dict(agent.named_parameters())
    agent.action_std.fill_(ppo.action_std_at(500_000))
    obs = 100 * torch.randn(32, 11)
    dist = agent.distribution(obs)
    torch.testing.assert_close(dist.mean, torch.tanh(agent.actor(obs)))
    assert dist.mean.abs().max() <= 1
    torch.testing.assert_close(dist.stddev, torch.full_like(dist.mean, 0.5))


# ------------------------------------------------------------------------------------------------
# What each base sets
# ------------------------------------------------------------------------------------------------
# The resolved hyperparameters of every script before the bases existed: `--base cleanrl` must be them.
CLEANRL_BEFORE = {
    "classic": dict(
        num_steps=2000,
        learning_rate_critic=1e-3,
        anneal_lr=True,
        adam_eps=1e-5,
        advantage="gae",
        bootstrap_truncation=True,
        num_minibatches=4,
        update_epochs=80,
        norm_adv=True,
        clip_vloss=True,
        ent_coef=0.01,
        vf_coef=0.5,
        max_grad_norm=0.5,
        orthogonal_init=True,
        norm_obs=False,
        norm_reward=False,
        total_timesteps=500_000,
        gae_lambda=0.95,
        clip_coef=0.2,
        gamma=0.99,
        learning_rate_actor=3e-4,
    ),
    "mujoco": dict(
        num_steps=2048,
        learning_rate_critic=3e-4,
        anneal_lr=True,
        adam_eps=1e-5,
        advantage="gae",
        bootstrap_truncation=True,
        num_minibatches=32,
        update_epochs=10,
        norm_adv=True,
        clip_vloss=True,
        ent_coef=0.0,
        vf_coef=0.5,
        max_grad_norm=0.5,
        orthogonal_init=True,
        norm_obs=True,
        norm_reward=True,
        clip_action=True,
        tanh_mean=False,
        fixed_action_std=False,
        total_timesteps=1_000_000,
        gae_lambda=0.95,
        clip_coef=0.2,
        gamma=0.99,
        learning_rate_actor=3e-4,
    ),
}
PAPER = {
    "classic": dict(
        num_steps=2000,
        learning_rate_critic=1e-3,
        update_epochs=80,
        num_minibatches=1,
        advantage="mc",
        norm_returns=True,
        bootstrap_truncation=False,
        norm_adv=False,
        clip_vloss=False,
        anneal_lr=False,
        max_grad_norm=0.0,
        adam_eps=1e-8,
        orthogonal_init=False,
        ent_coef=0.01,
        vf_coef=1.0,
        norm_obs=False,
        norm_reward=False,
        clip_coef=0.2,
        gamma=0.99,
        learning_rate_actor=3e-4,
    ),
    "mujoco": dict(
        num_steps=10240,
        learning_rate_critic=3e-4,
        update_epochs=10,
        num_minibatches=1,
        advantage="mc",
        norm_returns=True,
        bootstrap_truncation=False,
        norm_adv=False,
        clip_vloss=False,
        anneal_lr=False,
        max_grad_norm=0.0,
        adam_eps=1e-8,
        orthogonal_init=False,
        ent_coef=0.01,
        vf_coef=1.0,
        norm_obs=False,
        norm_reward=False,
        clip_action=False,
        tanh_mean=True,
        fixed_action_std=True,
        learning_rate_actor=3e-4,
    ),
}


def scripts_for(family):
    return [s for s in SCRIPTS if s not in ({fwvpo_ppo} if family == "mujoco" else {fwvpo_continuous})]


@pytest.mark.parametrize("family", ["classic", "mujoco"])
@pytest.mark.parametrize("base, expected", [("cleanrl", CLEANRL_BEFORE), ("paper", PAPER)])
def test_each_base_resolves_to_its_hyperparameters_in_every_script(base, expected, family):
    for script in scripts_for(family):
        args = script.resolve_args(script.Args(env_id=env_for(family), base=base))
        resolved = {k: getattr(args, k) for k in expected[family]}
        assert resolved == expected[family], script.__name__
        assert args.base == base and args.family == family


def test_paper_is_the_default_base_and_every_flag_overrides_it():
    args = ppo.resolve_args(ppo.Args(env_id="Hopper-v4"))
    assert args.base == "paper" and args.num_steps == 10240
    flags = dict(
        num_steps=512,
        num_minibatches=4,
        advantage="gae",
        norm_returns=False,
        anneal_lr=True,
        adam_eps=1e-5,
        max_grad_norm=0.5,
        orthogonal_init=True,
        norm_obs=True,
        norm_reward=True,
        clip_action=True,
        tanh_mean=False,
        fixed_action_std=False,
        vf_coef=0.5,
        ent_coef=0.0,
        norm_adv=True,
        clip_vloss=True,
        bootstrap_truncation=True,
    )
    args = ppo.resolve_args(ppo.Args(env_id="Hopper-v4", **flags))
    assert {k: getattr(args, k) for k in flags} == flags


@pytest.mark.parametrize("command_line", [False, True])
def test_a_given_flag_wins_over_the_preset_even_at_args_own_value(command_line):
    """--base cleanrl anneals, a MuJoCo env takes 10,240 steps: a flag given at Args' own value (no annealing,
    2,000 steps) is still given, from code and from a command line alike."""
    from fwvpo_utils.runs import parse_args

    for script in scripts_for("mujoco"):
        given = dict(anneal_lr=False, update_epochs=script.Args().update_epochs, fixed_action_std=True)
        if command_line:
            argv = ["--env-id", "Hopper-v4", "--base", "cleanrl", "--no-anneal-lr", "--fixed-action-std"]
            args = parse_args(script.Args, argv + ["--update-epochs", str(given["update_epochs"])])
        else:
            args = script.Args(env_id="Hopper-v4", base="cleanrl", **given)
        args = script.resolve_args(args)
        assert {k: getattr(args, k) for k in given} == given, script.__name__
        assert args.num_steps == 2048 and args.adam_eps == 1e-5, script.__name__  # the preset, where no flag is given


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(env_id="CartPole-v1", tanh_mean=True), "--tanh-mean applies to continuous actions"),
        (dict(env_id="CartPole-v1", fixed_action_std=False), "--fixed-action-std applies to continuous actions"),
        (dict(env_id="CartPole-v1", advantage="gae", norm_returns=True), "--norm-returns needs --advantage mc"),
        (dict(env_id="CartPole-v1", adam_eps=0.0), "--adam-eps must be in (0, 1)"),
        (dict(env_id="CartPole-v1", vf_coef=float("nan")), "--vf-coef must be >= 0"),
        (dict(env_id="CartPole-v1", max_grad_norm=-1.0), "--max-grad-norm must be >= 0"),
        (dict(env_id="CartPole-v1", ent_coef=-0.01), "--ent-coef must be >= 0"),
    ],
)
def test_base_flags_that_cannot_apply_get_a_one_line_error(kwargs, message):
    continuous_flag = {"clip_action", "tanh_mean", "fixed_action_std"} & set(kwargs)
    for script in [s for s in scripts_for("classic") if not (continuous_flag and s is fwvpo_ppo)]:  # it has no such flag
        with pytest.raises(SystemExit, match=message.replace("(", r"\(").replace(")", r"\)")):
            script.resolve_args(script.Args(**kwargs))


# ------------------------------------------------------------------------------------------------
# Runs
# ------------------------------------------------------------------------------------------------
def test_a_loaded_model_is_built_and_evaluated_with_its_own_base(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tiny = dict(total_timesteps=256, num_steps=128, num_minibatches=2, update_epochs=1, eval_episodes=0)
    ppo.main(ppo.Args(env_id="Hopper-v4", base="cleanrl", save_model=True, **tiny))
    (model,) = glob.glob("runs/*/ppo.model")
    args = ppo.resolve_args(ppo.Args(env_id="Hopper-v4"))  # the default base is the paper's
    agent = load_model(model, args, torch.device("cpu"), "ppo", ppo.make_agent)
    assert args.base == "cleanrl" and args.clip_action and args.norm_obs and not args.tanh_mean
    assert "actor_logstd" in dict(agent.named_parameters()) and not agent.tanh_mean
    assert agent.obs_normalizer.enabled


def test_paper_base_learns_cartpole(tmp_path, monkeypatch):
    """Barhate's PPO solves CartPole quickly: a learning signal, not a smoke run."""
    monkeypatch.chdir(tmp_path)
    ppo.main(ppo.Args(env_id="CartPole-v1", total_timesteps=20_000, eval_episodes=0))
    (run_dir,) = glob.glob("runs/*")
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    returns = [e.value for e in acc.Scalars("charts/episodic_return")]
    assert np.mean(returns[:20]) < 50 and np.mean(returns[-20:]) > 150, (np.mean(returns[:20]), np.mean(returns[-20:]))
