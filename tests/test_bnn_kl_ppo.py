"""Specifications of bnn_kl_ppo.py: the weight-space divergences, the mixture policy, the reduction to
PPO with every weight sigma at zero, the gradient paths, smoke trainings, saving/loading, bad input."""

import copy
import glob
import json
import math
from dataclasses import asdict

import gymnasium as gym
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
from torch.distributions import Normal, kl_divergence

import bnn_kl_ppo
import ppo
from fwvpo_utils import diagnostics
from fwvpo_utils.checkpoints import save_model

CARTPOLE_TINY = dict(num_steps=200, num_minibatches=2, update_epochs=2, total_timesteps=400, eval_episodes=0)
HOPPER_TINY = dict(num_steps=256, num_minibatches=4, update_epochs=2, total_timesteps=512, eval_episodes=0)
TINY = {"CartPole-v1": CARTPOLE_TINY, "Hopper-v4": HOPPER_TINY}


def scalar_tags(run_dir):
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


def spaces(env_id):
    env = gym.make(env_id)
    obs_dim, action_space = env.observation_space.shape[0], env.action_space
    env.close()
    return obs_dim, action_space


def bnn_agent(env_id, bnn_layers, sigma_init=1e-2):
    obs_dim, action_space = spaces(env_id)
    return bnn_kl_ppo.Agent(obs_dim, action_space, False, bnn_layers, sigma_init), obs_dim, action_space


def random_batch(obs_dim, action_space, n=64):
    obs = torch.randn(n, obs_dim)
    if isinstance(action_space, gym.spaces.Box):
        actions = torch.randn(n, action_space.shape[0])
    else:
        actions = torch.randint(0, action_space.n, (n,))
    # old log-probs spread around the current ones so that some ratios are clipped
    return obs, actions, torch.randn(n) * 0.3 - 1.0, torch.randn(n), torch.randn(n), torch.randn(n)


# ------------------------------------------------------------------------------------------------
# Closed-form divergences
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("prior_sigma", [0.3, 1.0, 2.5])
def test_gaussian_kl_matches_torch_distributions(prior_sigma):
    torch.manual_seed(0)
    mu, sigma = torch.randn(50, dtype=torch.float64) * 2, torch.rand(50, dtype=torch.float64) * 3 + 1e-3
    expected = kl_divergence(Normal(mu, sigma), Normal(torch.zeros_like(mu), prior_sigma))
    torch.testing.assert_close(bnn_kl_ppo.gaussian_kl(mu, sigma, prior_sigma), expected, rtol=1e-10, atol=1e-10)


@pytest.mark.parametrize("prior_sigma", [0.3, 1.0, 2.5])
def test_gaussian_w2_matches_the_quantile_integral_in_one_dimension(prior_sigma):
    # W2^2 between 1-D laws is the integral over u in (0, 1) of (F^-1(u) - G^-1(u))^2
    u = (torch.arange(200_000, dtype=torch.float64) + 0.5) / 200_000
    for mu, sigma in [(0.0, 1.0), (1.5, 0.2), (-2.0, 3.0), (0.7, prior_sigma)]:
        q = Normal(torch.tensor(mu, dtype=torch.float64), sigma).icdf(u)
        p = Normal(torch.tensor(0.0, dtype=torch.float64), prior_sigma).icdf(u)
        numeric = ((q - p) ** 2).mean()
        closed = bnn_kl_ppo.gaussian_w2(
            torch.tensor(mu, dtype=torch.float64), torch.tensor(sigma, dtype=torch.float64), prior_sigma
        )
        assert closed.item() == pytest.approx(numeric.item(), rel=2e-3)


def test_gaussian_w2_summed_is_the_frechet_formula_of_appendix_g1():
    torch.manual_seed(1)
    mu, sigma, prior_sigma = torch.randn(6, dtype=torch.float64), torch.rand(6, dtype=torch.float64) + 0.1, 0.7
    cov_q, cov_p = torch.diag(sigma**2), torch.eye(6, dtype=torch.float64) * prior_sigma**2
    # tr((S_q^1/2 S_p S_q^1/2)^1/2) through an eigendecomposition, valid for any covariances
    root_q = torch.diag(sigma)
    eigenvalues = torch.linalg.eigvalsh(root_q @ cov_p @ root_q)
    frechet = (mu**2).sum() + torch.trace(cov_q + cov_p) - 2 * eigenvalues.clamp_min(0).sqrt().sum()
    torch.testing.assert_close(bnn_kl_ppo.gaussian_w2(mu, sigma, prior_sigma).sum(), frechet)


@pytest.mark.parametrize("kind", ["kl", "w2"])
def test_weight_divergence_is_in_elbo_units_with_a_per_layer_prior_and_zero_at_the_prior(kind):
    """Summed over every Bayesian weight and divided by the update's transitions; each layer's prior is
    N(0, prior_sigma^2 / fan-in). The first Bayesian layer here has fan-in 4, the second 64."""
    agent, obs_dim, action_space = bnn_agent("CartPole-v1", bnn_layers=2, sigma_init=0.05)
    per_weight = {"kl": bnn_kl_ppo.gaussian_kl, "w2": bnn_kl_ppo.gaussian_w2}[kind]
    layers = agent.actor.layers[1:]
    assert [layer.fan_in for layer in layers] == [64, 64]
    tensors = [(layer.weight_mu, layer.weight_rho, layer.fan_in) for layer in layers] + [
        (layer.bias_mu, layer.bias_rho, layer.fan_in) for layer in layers
    ]
    expected = torch.cat(
        [per_weight(mu, torch.nn.functional.softplus(rho), 0.8 / math.sqrt(n)).flatten() for mu, rho, n in tensors]
    )
    assert expected.numel() == 64 * 64 + 64 + 64 * 2 + 2  # the last two layers, weights and biases
    torch.testing.assert_close(bnn_kl_ppo.weight_divergence(agent.actor, kind, 0.8, 500), expected.sum() / 500)
    agent3, _, _ = bnn_agent("CartPole-v1", bnn_layers=3, sigma_init=0.05)
    with torch.no_grad():
        for layer in agent3.actor.bayesian_layers():
            for mu, rho in ((layer.weight_mu, layer.weight_rho), (layer.bias_mu, layer.bias_rho)):
                mu.zero_()
                rho.fill_(math.log(math.expm1(0.8 / math.sqrt(layer.fan_in))))
    assert [layer.fan_in for layer in agent3.actor.bayesian_layers()] == [4, 64, 64]
    assert abs(bnn_kl_ppo.weight_divergence(agent3.actor, kind, 0.8, 500).item()) < 1e-6


# ------------------------------------------------------------------------------------------------
# The mixture policy and the surrogate
# ------------------------------------------------------------------------------------------------
def test_sigma_init_is_a_fraction_of_each_layers_prior_scale_and_the_logged_sigma_scalars():
    agent, _, _ = bnn_agent("CartPole-v1", bnn_layers=3, sigma_init=0.4)
    assert sum(isinstance(layer, bnn_kl_ppo.BayesianLinear) for layer in agent.actor.layers) == 3
    for layer, fan_in in zip(agent.actor.bayesian_layers(), [4, 64, 64]):
        for _, sigma in layer.mu_sigma():
            torch.testing.assert_close(sigma, torch.full_like(sigma, 0.4 / math.sqrt(fan_in)))
    n = [4 * 64 + 64, 64 * 64 + 64, 64 * 2 + 2]
    expected = (n[0] * 0.4 / 2 + (n[1] + n[2]) * 0.4 / 8) / sum(n)
    assert diagnostics.mean_weight_sigma(agent.actor) == pytest.approx(expected, rel=1e-5)
    # every sigma of a layer equal: no spread of log sigma yet, though the layers differ
    assert diagnostics.log_sigma_std(agent.actor) < 1e-6
    with torch.no_grad():
        layer = agent.actor.bayesian_layers()[1]
        layer.weight_rho.copy_(torch.log(torch.expm1(torch.rand_like(layer.weight_rho) * 0.2 + 0.01)))
    assert diagnostics.log_sigma_std(agent.actor) > 0.1


@pytest.mark.parametrize("env_id, bnn_layers", [("CartPole-v1", 3), ("Hopper-v4", 2)])
@pytest.mark.parametrize("orthogonal_init", [True, False])  # cleanrl's initialisation and the paper's
def test_the_means_start_at_ppos_initialisation(env_id, bnn_layers, orthogonal_init):
    obs_dim, action_space = spaces(env_id)
    torch.manual_seed(5)
    reference = ppo.Agent(obs_dim, action_space, False, orthogonal_init=orthogonal_init)
    torch.manual_seed(5)
    agent = bnn_kl_ppo.Agent(obs_dim, action_space, False, bnn_layers, 1e-2, orthogonal_init=orthogonal_init)
    linears = [m for m in reference.actor if isinstance(m, torch.nn.Linear)]
    for source, target in zip(linears, agent.actor.layers):
        if isinstance(target, bnn_kl_ppo.BayesianLinear):
            assert torch.equal(target.weight_mu, source.weight.t()) and torch.equal(target.bias_mu, source.bias)
        else:
            assert torch.equal(target.weight, source.weight)


def test_discrete_mixture_probabilities_sum_to_one():
    torch.manual_seed(0)
    agent, obs_dim, action_space = bnn_agent("CartPole-v1", bnn_layers=3, sigma_init=1.0)
    obs = torch.randn(1, obs_dim).expand(action_space.n, obs_dim)
    # one batched pass: the same draws for every action of the state
    logp = bnn_kl_ppo.mixture_log_prob(agent, obs, torch.arange(action_space.n), num_draws=7)
    assert logp.exp().sum().item() == pytest.approx(1.0, abs=1e-5)
    # with sigma this large the draws disagree, so the mixture is not any single draw
    draws, _ = agent.draw_log_probs(obs, torch.arange(action_space.n), 7)
    assert draws.exp().std(0).max() > 1e-2


def test_continuous_mixture_density_integrates_to_one():
    torch.manual_seed(0)
    agent = bnn_kl_ppo.Agent(3, gym.spaces.Box(-1, 1, (1,)), False, 3, 0.3)
    grid = torch.linspace(-15, 15, 6001)
    obs = torch.randn(1, 3).expand(len(grid), 3)
    density = bnn_kl_ppo.mixture_log_prob(agent, obs, grid[:, None], num_draws=5).exp()
    assert (density.sum() * (grid[1] - grid[0])).item() == pytest.approx(1.0, abs=1e-4)


def test_surrogate_is_the_clipped_objective_averaged_over_draws_with_per_draw_ratios():
    agent, obs_dim, action_space = bnn_agent("CartPole-v1", bnn_layers=3, sigma_init=0.3)
    args = bnn_kl_ppo.resolve_args(
        bnn_kl_ppo.Args(env_id="CartPole-v1", divergence="none", num_function_samples=6, base="cleanrl", ratio="mixture")
    )
    obs, actions, logprobs, advantages, returns, values = random_batch(obs_dim, action_space)
    torch.manual_seed(3)
    _, terms, _ = bnn_kl_ppo.ppo_loss(agent, obs, actions, logprobs, advantages, returns, values, args)
    torch.manual_seed(3)
    draws, _ = agent.draw_log_probs(obs, actions, 6)
    ratio = (draws - logprobs).exp()  # [draws, batch]
    adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    per_draw = torch.max(-adv * ratio, -adv * ratio.clamp(0.8, 1.2)).mean(1)
    torch.testing.assert_close(terms["policy_loss"], per_draw.mean())
    # the ratio of the mixture would give a different surrogate: the test tells the two apart
    mixture_ratio = (torch.logsumexp(draws, 0) - math.log(6) - logprobs).exp()
    mixture = torch.max(-adv * mixture_ratio, -adv * mixture_ratio.clamp(0.8, 1.2)).mean()
    assert abs(mixture - per_draw.mean()) > 1e-4


def test_acting_draws_fresh_weights_every_call():
    torch.manual_seed(0)
    agent, obs_dim, _ = bnn_agent("Hopper-v4", bnn_layers=2, sigma_init=0.5)
    obs = torch.randn(4, obs_dim)
    first, second = agent.actor(obs, 1), agent.actor(obs, 1)
    assert not torch.allclose(first, second)
    assert diagnostics.function_spread(agent, obs, 10) > 0.1


@pytest.mark.parametrize("env_id, bnn_layers", [("CartPole-v1", 3), ("Hopper-v4", 2)])
def test_acting_weights_taken_once_give_the_action_a_fresh_draw_and_the_critic_give(env_id, bnn_layers):
    torch.manual_seed(0)
    agent, obs_dim, _ = bnn_agent(env_id, bnn_layers=bnn_layers, sigma_init=0.5)
    with torch.no_grad():
        for layer in agent.actor.bayesian_layers():  # sigma differing by weight, as after training
            layer.weight_rho.add_(torch.randn_like(layer.weight_rho))
        if agent.continuous:  # a std away from 1, so that a std mixed up with its log shows
            agent.actor_logstd.fill_(-0.7)
    obs = torch.randn(5, obs_dim)
    acting = agent.acting_weights()
    torch.manual_seed(1)
    function = agent.actor.forward(obs, 1, acting[0])  # what act draws its action from, before the sampling
    torch.manual_seed(1)
    assert torch.equal(function, agent.actor(obs, 1))
    torch.manual_seed(1)
    (action, value), (again, _) = agent.act(obs, acting), agent.act(obs, acting)  # its noise buffers drawn anew
    torch.manual_seed(1)
    with torch.no_grad():
        assert torch.equal(action, agent.distribution(obs, 1).sample()[0])
        assert torch.equal(again, agent.distribution(obs, 1).sample()[0])
        assert torch.equal(value, agent.critic(obs))
    # it holds sigma = softplus(rho) with no graph behind it, so the rollout keeps none alive
    posterior, _, _ = acting
    sigmas = [sigma for layer in posterior for _, sigma in layer]
    assert len(sigmas) == 2 * bnn_layers and not any(sigma.requires_grad for sigma in sigmas)
    first = agent.actor.bayesian_layers()[0]
    assert torch.equal(sigmas[0], torch.nn.functional.softplus(first.weight_rho))


# ------------------------------------------------------------------------------------------------
# Reduction to PPO: every sigma at zero, the divergence off
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("base", ["paper", "cleanrl"])
@pytest.mark.parametrize("env_id, bnn_layers", [("CartPole-v1", 3), ("Hopper-v4", 2)])
def test_with_every_sigma_zero_the_loss_is_ppos(env_id, bnn_layers, base):
    torch.manual_seed(0)
    obs_dim, action_space = spaces(env_id)
    ppo_args = ppo.resolve_args(ppo.Args(env_id=env_id, base=base))
    bnn_args = bnn_kl_ppo.resolve_args(bnn_kl_ppo.Args(env_id=env_id, divergence="none", base=base, ratio="mixture"))
    reference = ppo.Agent(obs_dim, action_space, False, **ppo.model_head(asdict(ppo_args)))
    agent = bnn_kl_ppo.Agent(obs_dim, action_space, False, bnn_layers, 1e-2, **bnn_kl_ppo.model_head(asdict(bnn_args)))
    with torch.no_grad():
        agent.critic.load_state_dict(reference.critic.state_dict())
        if reference.continuous and not reference.fixed_action_std:
            reference.actor_logstd.copy_(torch.randn_like(reference.actor_logstd) * 0.3)
            agent.actor_logstd.copy_(reference.actor_logstd)
        linears = [m for m in reference.actor if isinstance(m, torch.nn.Linear)]
        for source, target in zip(linears, agent.actor.layers):
            source.weight.normal_(0, 0.5)  # so that the last layer's outputs are not all near zero
            if isinstance(target, bnn_kl_ppo.BayesianLinear):
                target.weight_mu.copy_(source.weight.t())  # stored [in, out]
                target.bias_mu.copy_(source.bias)
                target.weight_rho.fill_(-math.inf)  # softplus(-inf) = 0 exactly
                target.bias_rho.fill_(-math.inf)
            else:
                target.load_state_dict(source.state_dict())
    assert diagnostics.mean_weight_sigma(agent.actor) == 0.0
    obs, actions, _, advantages, returns, values = random_batch(obs_dim, action_space)
    with torch.no_grad():
        _, ref_logprob, _, _ = reference.get_action_and_value(obs, actions)
    batch = (obs, actions, ref_logprob + 0.3 * torch.randn_like(ref_logprob), advantages, returns, values)
    loss_ref, terms_ref, stats_ref = ppo.ppo_loss(reference, *batch, ppo_args)
    loss, terms, stats = bnn_kl_ppo.ppo_loss(agent, *batch, bnn_args)
    assert stats_ref["clipfrac"] > 0  # the batch exercises the clipping
    assert abs(loss.item() - loss_ref.item()) < 1e-6
    for name in terms_ref:
        assert abs(terms[name].item() - terms_ref[name].item()) < 1e-6, name
    for name in stats_ref:
        assert abs(stats[name].item() - stats_ref[name].item()) < 1e-6, name
    # log pi_old of the mixture is then the deterministic policy's log-probability
    torch.testing.assert_close(bnn_kl_ppo.mixture_log_prob(agent, obs, actions, 10), ref_logprob)


# ------------------------------------------------------------------------------------------------
# Gradients
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id, divergence, ratio", [("CartPole-v1", "kl", "paired"), ("Hopper-v4", "w2", "mixture")])
def test_the_gradient_reaches_every_mu_and_rho(env_id, divergence, ratio):
    torch.manual_seed(0)
    agent, obs_dim, action_space = bnn_agent(env_id, bnn_layers=3)
    args = bnn_kl_ppo.resolve_args(bnn_kl_ppo.Args(env_id=env_id, divergence=divergence, ratio=ratio))
    loss, terms, _ = bnn_kl_ppo.ppo_loss(agent, *random_batch(obs_dim, action_space), args, copy.deepcopy(agent))
    assert terms["divergence"] > 0
    loss.backward()
    names = [name for name, _ in agent.actor.named_parameters()]
    assert sum(name.endswith("_mu") for name in names) == 6 and sum(name.endswith("_rho") for name in names) == 6
    for name, p in agent.actor.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and (p.grad != 0).any(), name


@pytest.mark.parametrize("kind", ["kl", "w2"])
def test_minimising_the_divergence_alone_shrinks_sigma_towards_a_small_prior_but_keeps_it_positive(kind):
    torch.manual_seed(0)
    agent, _, _ = bnn_agent("CartPole-v1", bnn_layers=2, sigma_init=0.5)
    prior_sigma = 1e-3  # far below the start: an unconstrained sigma would step through zero
    optimizer = torch.optim.Adam(agent.actor.parameters(), lr=0.05)
    start = bnn_kl_ppo.weight_divergence(agent.actor, kind, prior_sigma, 1).item()
    for _ in range(400):
        optimizer.zero_grad()
        bnn_kl_ppo.weight_divergence(agent.actor, kind, prior_sigma, 1).backward()
        optimizer.step()
        sigmas = [s for layer in agent.actor.bayesian_layers() for _, s in layer.mu_sigma()]
        assert all((s > 0).all() for s in sigmas)
    assert bnn_kl_ppo.weight_divergence(agent.actor, kind, prior_sigma, 1).item() < start
    assert diagnostics.mean_weight_sigma(agent.actor) < 0.01


def actor_grads(agent, loss):
    return torch.cat([g.flatten() for g in torch.autograd.grad(loss, agent.actor_parameters(), retain_graph=True)])


@pytest.mark.parametrize("ratio", ["mixture", "paired"])
@pytest.mark.parametrize("divergence", ["kl", "w2"])
def test_the_loss_gradient_is_the_surrogates_plus_coefficient_times_the_divergences(divergence, ratio):
    """Term by term: the same draws with the divergence off give the surrogate's gradient, and the
    difference is div_coef times the gradient of the divergence computed on its own."""
    torch.manual_seed(0)
    agent, obs_dim, action_space = bnn_agent("CartPole-v1", bnn_layers=3, sigma_init=0.5)
    batch = random_batch(obs_dim, action_space)
    old = copy.deepcopy(agent)
    args = bnn_kl_ppo.resolve_args(bnn_kl_ppo.Args(env_id="CartPole-v1", divergence=divergence, div_coef=3.0, ratio=ratio))
    off = bnn_kl_ppo.resolve_args(bnn_kl_ppo.Args(env_id="CartPole-v1", divergence="none", ratio=ratio))
    torch.manual_seed(1)
    loss, _, stats = bnn_kl_ppo.ppo_loss(agent, *batch, args, old)
    torch.manual_seed(1)
    loss_off, _, _ = bnn_kl_ppo.ppo_loss(agent, *batch, off, old)
    divergence_alone = bnn_kl_ppo.weight_divergence(agent.actor, divergence, args.prior_sigma, args.num_envs * args.num_steps)
    expected = actor_grads(agent, divergence_alone) * 3.0
    assert expected.norm() > 1e-3 * actor_grads(agent, loss_off).norm()  # the term is not negligible here
    torch.testing.assert_close(actor_grads(agent, loss) - actor_grads(agent, loss_off), expected, rtol=1e-4, atol=1e-7)
    # the logged parts are the same terms
    torch.testing.assert_close(actor_grads(agent, stats["parts"][divergence]), expected, rtol=1e-5, atol=1e-8)
    norms = diagnostics.actor_grad_norms(agent, stats["parts"])
    assert norms[f"grad_norm/{divergence}"] == pytest.approx(expected.norm().item(), rel=1e-4)


@pytest.mark.parametrize("ratio", ["mixture", "paired"])
def test_rho_gets_a_gradient_from_the_surrogate_alone(ratio):
    """Every regulariser off, the entropy bonus too: the clipped surrogate itself reaches every rho."""
    torch.manual_seed(0)
    agent, obs_dim, action_space = bnn_agent("CartPole-v1", bnn_layers=3, sigma_init=0.5)
    args = bnn_kl_ppo.resolve_args(bnn_kl_ppo.Args(env_id="CartPole-v1", divergence="none", ent_coef=0.0, ratio=ratio))
    obs, actions, logprobs, advantages, returns, values = random_batch(obs_dim, action_space)
    old = copy.deepcopy(agent)
    with torch.no_grad():  # q_old a step away, so that the paired ratio is not 1 everywhere
        for p in old.actor.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    _, terms, _ = bnn_kl_ppo.ppo_loss(agent, obs, actions, logprobs, advantages, returns, values, args, old)
    grads = torch.autograd.grad(terms["policy_loss"], agent.actor.sigma_parameters())
    assert len(grads) == 6
    for g in grads:
        assert torch.isfinite(g).all() and g.abs().mean() > 1e-7


def test_the_paired_ratio_is_one_at_the_updates_start_and_pairs_each_draw_with_its_old_self():
    torch.manual_seed(0)
    agent, obs_dim, action_space = bnn_agent("CartPole-v1", bnn_layers=3, sigma_init=1.0)
    args = bnn_kl_ppo.resolve_args(
        bnn_kl_ppo.Args(env_id="CartPole-v1", divergence="none", num_function_samples=5, base="cleanrl")
    )
    assert args.ratio == "paired"
    obs, actions, logprobs, advantages, returns, values = random_batch(obs_dim, action_space)
    _, _, stats = bnn_kl_ppo.ppo_loss(agent, obs, actions, logprobs, advantages, returns, values, args, copy.deepcopy(agent))
    assert stats["clipfrac"] == 0 and abs(stats["approx_kl"]) < 1e-7
    old = copy.deepcopy(agent)
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    torch.manual_seed(4)
    _, terms, _ = bnn_kl_ppo.ppo_loss(agent, obs, actions, logprobs, advantages, returns, values, args, old)
    torch.manual_seed(4)
    noise = agent.actor.draw_noise(5)
    with torch.no_grad(), agent.actor.fixed_noise(noise):
        new, _ = agent.draw_log_probs(obs, actions, 5)
    with torch.no_grad(), old.actor.fixed_noise(noise):
        before, _ = old.draw_log_probs(obs, actions, 5)
    ratio = (new - before).exp()
    adv = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    expected = torch.max(-adv * ratio, -adv * ratio.clamp(0.8, 1.2)).mean()
    torch.testing.assert_close(terms["policy_loss"], expected)


def sigma_optimizer(agent, args):
    """The actor's part of the optimiser main builds: every rho in its own group."""
    sigma_ids = {id(p) for p in agent.actor.sigma_parameters()}
    return torch.optim.Adam(
        [
            dict(params=[p for p in agent.actor_parameters() if id(p) not in sigma_ids], lr=args.learning_rate_actor),
            dict(params=agent.actor.sigma_parameters(), lr=args.learning_rate_sigma, eps=1e-8),
        ],
        eps=1e-5,
    )


def layer_log_sigmas(actor):
    return torch.tensor(
        [torch.cat([s.flatten() for _, s in layer.mu_sigma()]).log().mean().item() for layer in actor.bayesian_layers()]
    )


@pytest.mark.parametrize("kind", ["kl", "w2"])
@pytest.mark.parametrize("prior_sigma", [2.0, 0.1])
def test_the_divergence_alone_moves_sigma_towards_a_wider_or_a_narrower_prior(kind, prior_sigma):
    """Surrogate off, the divergence in its ELBO units at the CartPole batch size, the default optimiser
    settings: within 600 steps each layer's log sigma closes at least half its gap to the prior's
    (sigma starts at 0.5 of the prior scale; the priors are 4x wider and 5x narrower than that)."""
    torch.manual_seed(0)
    agent, _, _ = bnn_agent("CartPole-v1", bnn_layers=3, sigma_init=0.5)
    args = bnn_kl_ppo.resolve_args(bnn_kl_ppo.Args(env_id="CartPole-v1", divergence=kind, prior_sigma=prior_sigma))
    target = torch.tensor([math.log(prior_sigma / math.sqrt(layer.fan_in)) for layer in agent.actor.bayesian_layers()])
    gap = target - layer_log_sigmas(agent.actor)
    optimizer = sigma_optimizer(agent, args)
    for _ in range(600):
        optimizer.zero_grad()
        (
            args.div_coef * bnn_kl_ppo.weight_divergence(agent.actor, kind, prior_sigma, args.num_envs * args.num_steps)
        ).backward()
        optimizer.step()
    moved = layer_log_sigmas(agent.actor) - (target - gap)
    assert (moved / gap > 0.5).all(), (moved, gap)


# ------------------------------------------------------------------------------------------------
# Smoke trainings, saving and loading
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id", ["CartPole-v1", "Hopper-v4"])
@pytest.mark.parametrize("divergence", ["none", "kl", "w2"])
def test_smoke_training_logs_the_bnn_scalars(env_id, divergence, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    bnn_kl_ppo.main(bnn_kl_ppo.Args(env_id=env_id, divergence=divergence, num_function_samples=4, **TINY[env_id]))
    (run_dir,) = glob.glob("runs/*")
    logged = scalar_tags(run_dir)
    assert len(logged["charts/episodic_return"]) > 0
    tags = (
        "losses/policy_loss",
        "losses/approx_kl",
        "charts/mean_weight_sigma",
        "charts/log_sigma_std",
        "charts/function_spread",
        "grad_norm/surrogate",
        "grad_norm_sigma/surrogate",
    )
    for tag in tags:
        assert len(logged[tag]) == 2, tag
    assert all(v > 0 for v in logged["charts/mean_weight_sigma"] + logged["charts/function_spread"])
    assert all(v > 0 for v in logged["grad_norm/surrogate"] + logged["grad_norm_sigma/surrogate"])
    if divergence == "none":
        assert "losses/divergence" not in logged and not any(t.endswith(("/kl", "/w2")) for t in logged)
    else:
        assert len(logged["losses/divergence"]) == 2 and all(v > 0 for v in logged["losses/divergence"])
        assert all(v > 0 for v in logged[f"grad_norm/{divergence}"] + logged[f"grad_norm_sigma/{divergence}"])


def test_a_saved_model_loads_and_evaluates_and_a_ppo_model_is_refused(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    trained = bnn_kl_ppo.main(bnn_kl_ppo.Args(env_id="CartPole-v1", bnn_layers=1, save_model=True, **CARTPOLE_TINY))
    (path,) = glob.glob("runs/*/bnn_kl_ppo.model")
    # the model's own architecture, not the family default (3 Bayesian layers), is rebuilt
    loaded = bnn_kl_ppo.main(bnn_kl_ppo.Args(env_id="CartPole-v1", load_model=path, eval_episodes=2, exp_name="load"))
    assert len(loaded.actor.bayesian_layers()) == 1
    for (name, a), b in zip(trained.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name
    (eval_json,) = glob.glob("runs/*load*/eval.json")
    with open(eval_json) as f:
        assert len(json.load(f)["original"]["returns"]) == 2

    obs_dim, action_space = spaces("CartPole-v1")
    ppo_args = ppo.resolve_args(ppo.Args())
    save_model("ppo.model", "ppo", ppo.Agent(obs_dim, action_space, False), ppo_args, 0, finished=True)
    with pytest.raises(SystemExit) as e:
        bnn_kl_ppo.main(bnn_kl_ppo.Args(env_id="CartPole-v1", load_model="ppo.model"))
    message = str(e.value)
    assert message.startswith("error:") and "\n" not in message
    assert "ppo.py" in message and "bnn_kl_ppo.py" in message


# ------------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "flags, flag_name",
    [
        (dict(bnn_layers=0), "--bnn-layers"),
        (dict(bnn_layers=4), "--bnn-layers"),
        (dict(num_function_samples=0), "--num-function-samples"),
        (dict(div_coef=-1e-3), "--div-coef"),
        (dict(sigma_init=0.0), "--sigma-init"),
        (dict(prior_sigma=-1.0), "--prior-sigma"),
    ],
)
def test_bad_bnn_flags_give_a_one_line_error_before_training(flags, flag_name, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit) as e:
        bnn_kl_ppo.main(bnn_kl_ppo.Args(env_id="CartPole-v1", **flags))
    message = str(e.value)
    assert message.startswith("error:") and flag_name in message and "\n" not in message
    assert not glob.glob("runs/*")


def test_the_divergence_coefficient_defaults_by_divergence_and_a_given_one_is_kept():
    coef = {d: bnn_kl_ppo.resolve_args(bnn_kl_ppo.Args(divergence=d)).div_coef for d in ("none", "kl", "w2")}
    assert coef == {"none": 0.0, "kl": 0.1, "w2": 1.0}
    assert bnn_kl_ppo.resolve_args(bnn_kl_ppo.Args(divergence="w2", div_coef=0.3)).div_coef == 0.3
