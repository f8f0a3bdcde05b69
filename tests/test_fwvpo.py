"""Specifications of fwvpo_ppo.py and fwvpo_continuous.py: the critic-based W1 estimator, the GP
prior, W_Y, the reduction to ppo.py, where the regulariser's gradient goes and what alpha = 0 skips,
and short trainings of both scripts. Run from the repository root: python -m pytest tests/test_fwvpo.py
"""

import copy
import json
import math

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import fwvpo_continuous
import fwvpo_ppo
import ppo
from fwvpo_utils import diagnostics
from fwvpo_utils.envs import VARIANTS

SPACES = {fwvpo_ppo: gym.spaces.Discrete(2), fwvpo_continuous: gym.spaces.Box(-1, 1, (3,))}
OBS_DIM = 4


@pytest.fixture(autouse=True)
def seeded():
    torch.manual_seed(0)
    np.random.seed(0)


def fit_critic(fw, sample_x, sample_y, rounds, args):
    """A one-critic network warm-started over `rounds` of fresh samples, as the scripts train theirs."""
    critics, optimizer = fw.make_critics(["prior"], [sample_x(1).shape[-1]], args.critic_width, args.critic_lr)
    for _ in range(rounds):
        fw.train_critics(critics, optimizer, sample_x(128)[None], sample_y(128)[None], args.critic_steps)
    with torch.no_grad():
        return critics, fw.dual_gap(critics, sample_x(8192)[None], sample_y(8192)[None]).item()


def test_w1_estimator_recovers_shift_between_gaussians():
    fw, args = fwvpo_ppo, fwvpo_ppo.Args()
    shift = torch.tensor([1.0, -0.5, 0.5, 0.7])
    shift = 1.5 * shift / shift.norm()
    _, w = fit_critic(fw, lambda n: torch.randn(n, 4) + shift, lambda n: torch.randn(n, 4), 60, args)
    assert w == pytest.approx(1.5, rel=0.15)
    critics, w_same = fit_critic(fw, lambda n: torch.randn(n, 4), lambda n: torch.randn(n, 4), 60, args)
    assert abs(w_same) < 0.1
    x = torch.randn(1, 64, 4)
    assert fw.dual_gap(critics, x, x.clone()).item() == 0.0


def test_critic_ascent_gradients_are_autograds_double_backward():
    critics = fwvpo_ppo.LipschitzCritics(["old", "marginal"], [6, 3], 16)
    x, y = torch.randn(2, 5, 6), torch.randn(2, 5, 6) + 0.5
    x[1, :, 3:] = y[1, :, 3:] = 0  # the shorter critic's inputs are zero-padded
    eps = torch.rand(2, 5, 1)
    # the reference: WGAN-GP's loss by autograd, the input gradient kept in the graph
    x_hat = (eps * x + (1 - eps) * y).requires_grad_()
    (grad,) = torch.autograd.grad(critics(x_hat).sum(), x_hat, create_graph=True)
    penalty = ((grad.square().sum(-1) + 1e-12).sqrt() - 1).square().mean(1)
    gap = critics(x).mean(1) - critics(y).mean(1)
    critics.zero_grad()
    (10.0 * penalty - gap).sum().backward()
    expected = {name: p.grad.clone() for name, p in critics.named_parameters()}
    assert grad[1, :, 3:].abs().max() == 0  # the padded inputs of the shorter critic are ignored
    critics.zero_grad()
    rows = torch.cat([x, y, torch.full_like(y, float("nan"))], 1)  # the interpolates' third is written by the step
    dout = torch.cat([torch.full((5,), -1 / 5), torch.full((5,), 1 / 5), torch.zeros(5)])[None, :, None]
    got_penalty = critics.set_ascent_gradients(rows, dout, eps, 10.0)
    torch.testing.assert_close(rows[:, 10:], x_hat.detach())
    torch.testing.assert_close(got_penalty, penalty.detach())
    # the shorter critic's padded rows of w1 start at 0 and get an exact 0 gradient, so they stay 0 without a mask
    assert critics.w1[1, 3:].abs().max() == 0 and critics.w1.grad[1, 3:].abs().max() == 0
    assert penalty.min() > 0.01 and expected["w2"].abs().max() > 0.01  # the penalty's gradient matters
    for name, p in critics.named_parameters():
        torch.testing.assert_close(p.grad, expected[name], msg=name)


def test_gp_prior_draws_have_the_kernel_covariance():
    states = torch.randn(12, OBS_DIM)
    chol = fwvpo_ppo.gp_prior_cholesky(states, 1.3, 2.0, 1e-6)
    draws = fwvpo_ppo.gp_prior_draws(chol, 40_000).double()
    kernel = 2.0 * torch.exp(-(torch.cdist(states.double(), states.double()) ** 2) / (2 * 1.3**2))
    empirical = draws.T @ draws / len(draws)
    assert (empirical - kernel).abs().max() < 0.08
    # None takes the median distance between the states as the lengthscale
    d = torch.cdist(states.double(), states.double())
    median = d[torch.triu_indices(12, 12, 1).unbind()].median().item()
    by_median = fwvpo_ppo.gp_prior_cholesky(states, median, 2.0, 1e-6)
    torch.testing.assert_close(fwvpo_ppo.gp_prior_cholesky(states, None, 2.0, 1e-6), by_median)


def test_gp_cholesky_survives_duplicate_states():
    base = torch.randn(8, OBS_DIM)
    states = torch.cat([base, base, base + 1e-7, torch.zeros(4, OBS_DIM)])  # exact and near duplicates
    for lengthscale in (None, 1.0):
        chol = fwvpo_ppo.gp_prior_cholesky(states, lengthscale, 1.0, 1e-6)
        assert torch.isfinite(chol).all() and torch.isfinite(fwvpo_ppo.gp_prior_draws(chol, 10)).all()
    kernel = torch.exp(-(torch.cdist(states.double(), states.double()) ** 2) / 2)
    assert (chol @ chol.T - kernel - 1e-6 * torch.eye(len(states), dtype=torch.float64)).abs().max() < 1e-9


def make_agent(fw, bnn_layers=3, sigma_init=1e-2):
    return fw.Agent(OBS_DIM, SPACES[fw], False, bnn_layers, sigma_init)


def measurement_set(fw, num_states=32):
    states = torch.randn(num_states, OBS_DIM)
    half = torch.randperm(num_states)[: num_states // 2]
    return fw.MeasurementSet(states, half, fw.gp_prior_cholesky(states, None, 1.0, 1e-6))


def regulariser_setup(fw, agent, num_states, **alphas):
    args = fw.Args(**{f"alpha_{k}": alphas.get(k, 0.0) for k in ("old", "prior", "marginal")})
    names = fw.active_critics(args)
    in_dims = [num_states // 2 if n == "marginal" else num_states for n in names]
    critics, optimizer = fw.make_critics(names, in_dims, args.critic_width, args.critic_lr) if names else (None, None)
    old_actor = copy.deepcopy(agent.actor) if "old" in names else None
    return args, critics, optimizer, old_actor


def test_w_marginal_is_zero_when_both_groups_come_from_q():
    fw = fwvpo_ppo
    agent = make_agent(fw, sigma_init=0.3)
    ms = measurement_set(fw)
    args, critics, optimizer, old_actor = regulariser_setup(fw, agent, 32, prior=1.0, marginal=1.0)
    args.num_function_samples = 50
    w_prior, w_marginal = [], []
    for _ in range(40):  # q stays as it is: both of W_Y's groups are draws of one q
        _, terms = fw.functional_regulariser(agent, old_actor, critics, optimizer, ms, **fw.regulariser_flags(args))
        w_prior.append(terms["w_prior"].item())
        w_marginal.append(terms["w_marginal"].item())
    # the same critics and draws tell q from the prior, but not q on (Y, U) restricted to Y from q on Y
    assert np.mean(w_prior[-20:]) > 0.3
    assert abs(np.mean(w_marginal[-20:])) < 0.1


def copy_ppo_weights_into_mu(fw, ppo_agent, agent):
    """ppo's nn.Linear stores weights [out, in]; BayesianLinear's mu is [in, out]. Every rho to -inf: sigma 0."""
    agent.critic.load_state_dict(ppo_agent.critic.state_dict())
    for src, dst in zip([m for m in ppo_agent.actor if isinstance(m, torch.nn.Linear)], agent.actor.layers):
        with torch.no_grad():
            if isinstance(dst, fw.BayesianLinear):
                dst.weight_mu.copy_(src.weight.T)
                dst.bias_mu.copy_(src.bias)
                dst.weight_rho.fill_(-math.inf)
                dst.bias_rho.fill_(-math.inf)
            else:
                dst.load_state_dict(src.state_dict())
    if ppo_agent.continuous:
        with torch.no_grad():
            agent.actor_logstd.copy_(ppo_agent.actor_logstd + 0.3)
            ppo_agent.actor_logstd.add_(0.3)


@pytest.mark.parametrize("base", ["paper", "cleanrl"])
@pytest.mark.parametrize("fw,bnn_layers", [(fwvpo_ppo, 3), (fwvpo_continuous, 2)])
def test_sigma_zero_and_alphas_zero_give_ppo_loss(fw, bnn_layers, base):
    ppo_agent = ppo.Agent(OBS_DIM, SPACES[fw], False)
    agent = make_agent(fw, bnn_layers)
    copy_ppo_weights_into_mu(fw, ppo_agent, agent)
    n = 64
    obs = torch.randn(n, OBS_DIM)
    with torch.no_grad():
        actions, ppo_logprobs, _, _ = ppo_agent.get_action_and_value(obs)
        logprobs = fw.mixture_log_prob(agent, obs, actions, 10)
    torch.testing.assert_close(logprobs, ppo_logprobs)
    logprobs = logprobs - 0.1 * torch.rand(n)  # a ratio away from 1, so that clipping matters
    advantages, returns, values = torch.randn(n), torch.randn(n), torch.randn(n)
    env_id = "CartPole-v1" if fw is fwvpo_ppo else "Hopper-v4"
    ppo_args = ppo.resolve_args(ppo.Args(env_id=env_id, base=base))
    expected, _, _ = ppo.ppo_loss(ppo_agent, obs, actions, logprobs, advantages, returns, values, ppo_args)
    args, critics, optimizer, old_actor = regulariser_setup(fw, agent, 32)
    # a new Args, not dataclasses.replace, which names (gives) every flag: the base's preset would then set none
    args = fw.resolve_args(
        fw.Args(alpha_old=0.0, alpha_prior=0.0, alpha_marginal=0.0, env_id=env_id, base=base, ratio="mixture")
    )
    assert critics is None and old_actor is None
    loss, _, _ = fw.ppo_loss(agent, obs, actions, logprobs, advantages, returns, values, args)
    w, terms = fw.functional_regulariser(
        agent, old_actor, critics, optimizer, measurement_set(fw), **fw.regulariser_flags(args)
    )
    assert terms == {}
    torch.testing.assert_close(fw.eq12_loss(loss, w, args)[0], expected)


@pytest.mark.parametrize("fw,bnn_layers", [(fwvpo_ppo, 3), (fwvpo_continuous, 2)])
def test_regulariser_sends_gradient_to_every_mu_and_rho(fw, bnn_layers):
    agent = make_agent(fw, bnn_layers, sigma_init=0.05)
    args, critics, optimizer, old_actor = regulariser_setup(fw, agent, 32, old=1.0, prior=1.0, marginal=1.0)
    with torch.no_grad():  # q moves away from q_old, as it does during an update
        for p in agent.actor.parameters():
            p.add_(0.2 * torch.randn_like(p))
    ms = measurement_set(fw)
    for _ in range(5):
        w, terms = fw.functional_regulariser(agent, old_actor, critics, optimizer, ms, **fw.regulariser_flags(args))
    reg, _ = fw.eq12_loss(torch.zeros(()), w, args)
    assert terms["w_prior"] > 0 and terms["w_old"] > 0
    agent.zero_grad()
    reg.backward()
    for name, p in agent.actor.named_parameters():
        assert p.grad is not None and torch.isfinite(p.grad).all() and p.grad.abs().sum() > 0, name
    assert all(p.grad is None for p in old_actor.parameters())


def fixed_critics(fw, monkeypatch):
    """train_critics made a no-op: the critics stay as they are, so a test can redo the regulariser's draws."""
    monkeypatch.setattr(fw, "train_critics", lambda critics, opt, x, y, steps: torch.zeros(x.shape[0]))


def actor_grads(agent, loss):
    grads = torch.autograd.grad(loss, agent.actor_parameters(), retain_graph=True, allow_unused=True)
    return torch.cat([(torch.zeros_like(p) if g is None else g).flatten() for p, g in zip(agent.actor_parameters(), grads)])


@pytest.mark.parametrize("fw", [fwvpo_ppo, fwvpo_continuous])
def test_the_regulariser_gradient_is_each_alpha_times_its_ws_term_by_term(fw, monkeypatch):
    """alpha1 max(W_old, 0)^2 + alpha2 max(W_prior, 0)^2 + alpha3 W_Y on the same draws, each term's
    gradient on its own; W_Y is negative here and still has its gradient (it is not clamped)."""
    agent = make_agent(fw, 3 if fw is fwvpo_ppo else 2, sigma_init=0.5)
    args, critics, optimizer, old_actor = regulariser_setup(fw, agent, 32, old=0.7, prior=0.3, marginal=2.0)
    with torch.no_grad():
        for p in agent.actor.parameters():
            p.add_(0.1 * torch.randn_like(p))
    ms = measurement_set(fw)
    for _ in range(10):  # critics trained as in main, then held fixed
        fw.functional_regulariser(agent, old_actor, critics, optimizer, ms, **fw.regulariser_flags(args))
    fixed_critics(fw, monkeypatch)
    num, width = args.num_function_samples, critics.mask.shape[1]
    for seed in range(20):  # the first seed whose W_Y estimate is negative
        torch.manual_seed(seed)
        estimates, terms = fw.functional_regulariser(agent, old_actor, critics, optimizer, ms, **fw.regulariser_flags(args))
        reg, parts = fw.eq12_loss(torch.zeros(()), estimates, args)
        torch.manual_seed(seed)
        f = agent.actor(ms.states, num)
        with torch.no_grad():
            fw.critic_samples(agent.actor(ms.states, num), agent, old_actor, ms, critics.names, width)
        w = dict(zip(critics.names, fw.dual_gap(critics, *fw.critic_samples(f, agent, old_actor, ms, critics.names, width))))
        if w["marginal"] < 0:
            break
    assert w["marginal"] < 0 and w["old"] > 0 and w["prior"] > 0, w
    expected = {
        "w_old": 0.7 * actor_grads(agent, w["old"] ** 2),
        "w_prior": 0.3 * actor_grads(agent, w["prior"] ** 2),
        "w_marginal": 2.0 * actor_grads(agent, w["marginal"]),
    }
    for name, grad in expected.items():
        assert grad.norm() > 0, name
        torch.testing.assert_close(actor_grads(agent, parts[name]), grad, rtol=1e-4, atol=1e-8)
    torch.testing.assert_close(actor_grads(agent, reg), sum(expected.values()), rtol=1e-4, atol=1e-8)


@pytest.mark.parametrize("ratio", ["mixture", "paired"])
@pytest.mark.parametrize("fw", [fwvpo_ppo, fwvpo_continuous])
def test_rho_gets_a_gradient_from_the_surrogate_alone(fw, ratio):
    agent = make_agent(fw, 3 if fw is fwvpo_ppo else 2, sigma_init=0.5)
    old = copy.deepcopy(agent)
    with torch.no_grad():
        for p in old.actor.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    env_id = "CartPole-v1" if fw is fwvpo_ppo else "Hopper-v4"
    args = fw.resolve_args(fw.Args(env_id=env_id, ent_coef=0.0, ratio=ratio))
    n = 64
    obs = torch.randn(n, OBS_DIM)
    with torch.no_grad():
        actions = agent.act(obs, agent.acting_weights())[0]
        logprobs = fw.mixture_log_prob(agent, obs, actions, 10) - 0.1 * torch.rand(n)
    _, terms, _ = fw.ppo_loss(agent, obs, actions, logprobs, torch.randn(n), torch.randn(n), torch.randn(n), args, old)
    for g in torch.autograd.grad(terms["policy_loss"], agent.actor.sigma_parameters()):
        assert torch.isfinite(g).all() and g.abs().mean() > 1e-7


@pytest.mark.parametrize("gp_variance, direction", [(1.0, "up"), (1e-4, "down")])
def test_w_to_the_gp_prior_alone_moves_the_function_spread_towards_the_priors(gp_variance, direction):
    """Surrogate off, alpha2 W[q || p0]^2 alone with its critic trained as in main, every rho in its own
    Adam group as main builds it: within 300 actor steps the spread on S (about 0.27 at the start)
    rises at least 1.5x towards a GP prior of std 1, or falls at least 10 % towards one of std 0.01
    (measured: 0.27 -> 0.47 and 0.27 -> 0.22; it goes on falling, 0.17 after 600 steps)."""
    fw = fwvpo_ppo
    agent = make_agent(fw, 3, sigma_init=0.5)
    args, critics, critic_optimizer, old_actor = regulariser_setup(fw, agent, 32, prior=1.0)
    states = torch.randn(32, OBS_DIM)
    ms = fw.MeasurementSet(states, torch.arange(16), fw.gp_prior_cholesky(states, None, gp_variance, 1e-6))
    sigma_ids = {id(p) for p in agent.actor.sigma_parameters()}
    optimizer = torch.optim.Adam(
        [
            dict(params=[p for p in agent.actor_parameters() if id(p) not in sigma_ids], lr=args.learning_rate_actor),
            dict(params=agent.actor.sigma_parameters(), lr=args.learning_rate_sigma, eps=1e-8),
        ],
        eps=1e-5,
    )
    with torch.no_grad():
        start = diagnostics.function_spread(agent, states, 200)
    for _ in range(300):
        w, _ = fw.functional_regulariser(agent, old_actor, critics, critic_optimizer, ms, **fw.regulariser_flags(args))
        reg, _ = fw.eq12_loss(torch.zeros(()), w, args)
        optimizer.zero_grad()
        reg.backward()
        optimizer.step()
    with torch.no_grad():
        end = diagnostics.function_spread(agent, states, 200)
    assert (end > 1.5 * start) if direction == "up" else (end < 0.9 * start), (start, end)


class Untouchable(torch.nn.Module):
    def forward(self, *_):
        raise AssertionError("q_old was evaluated although alpha_old = 0")


@pytest.mark.parametrize("off", ["old", "prior", "marginal"])
def test_alpha_zero_removes_its_critic_and_its_work(off):
    fw = fwvpo_ppo
    agent = make_agent(fw)
    alphas = {k: 0.0 if k == off else 1.0 for k in ("old", "prior", "marginal")}
    args, critics, optimizer, old_actor = regulariser_setup(fw, agent, 32, **alphas)
    assert off not in critics.names and len(critics.names) == 2
    assert critics.w1.shape[0] == 2 and len(optimizer.param_groups[0]["params"]) == 6
    if off == "old":
        old_actor = Untouchable()
    ms = measurement_set(fw)
    calls = []
    if off == "prior":
        ms.prior_chol = None  # a prior draw would fail on it
    actor_forward = agent.actor.forward
    agent.actor.forward = lambda x, n: calls.append(len(x)) or actor_forward(x, n)
    _, terms = fw.functional_regulariser(agent, old_actor, critics, optimizer, ms, **fw.regulariser_flags(args))
    assert f"w_{off}" not in terms and f"gradient_penalty_{off}" not in terms
    assert all(f"w_{k}" in terms and f"gradient_penalty_{k}" in terms for k in critics.names)
    # q on Y alone is drawn (for the critics' steps, then for the actor's) only for W_Y
    assert calls.count(len(ms.half)) == (0 if off == "marginal" else 2)


def test_pool_keeps_raw_states_and_measurement_sets_normalise_them():
    fw = fwvpo_continuous
    pool = fw.StatePool(1000, 1, "cpu")
    pool.add(torch.arange(10_000.0)[:, None])
    assert pool.size == 1000 and pool.seen == 10_000
    assert abs(pool.states.mean().item() - 5000) < 400  # a uniform sample of all the states added
    agent = fw.Agent(1, SPACES[fw], True, 2, 1e-2)
    agent.obs_normalizer.update(torch.randn(500, 1) * 3000 + 5000)
    args = fw.Args(measurement_size=16)
    rollout = torch.full((100, 1), 7000.0)
    ms = fw.draw_measurement_set(pool, rollout, agent, args.measurement_size, fw.gp_prior_flags(args))
    assert ms.states.shape == (32, 1) and ms.half.shape == (16,) and len(set(ms.half.tolist())) == 16
    raw = ms.states * torch.sqrt(agent.obs_normalizer.var + 1e-8).float() + agent.obs_normalizer.mean.float()
    assert torch.isin(raw[:16].round(), pool.states).all()
    torch.testing.assert_close(raw[16:], rollout[:16], rtol=0, atol=1e-2)


def scalars(run_dir):
    acc = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


SMOKE = dict(
    num_steps=128,
    num_minibatches=2,
    update_epochs=2,
    measurement_size=16,
    pool_size=200,
    pool_capacity=1000,
    critic_steps=2,
    eval_episodes=1,
)


@pytest.mark.parametrize("fw,env_id", [(fwvpo_ppo, "CartPole-v1"), (fwvpo_continuous, "Hopper-v4")])
def test_smoke_training_logs_w_and_penalties(fw, env_id, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    fw.main(fw.Args(env_id=env_id, total_timesteps=256, **SMOKE))
    (run_dir,) = (tmp_path / "runs").iterdir()
    logged = scalars(run_dir)
    for name in ("old", "prior", "marginal"):
        for tag in (f"losses/w_{name}", f"losses/gradient_penalty_{name}"):
            assert len(logged[tag]) == 2 and np.isfinite(logged[tag]).all(), tag
    for tag in ("charts/function_spread", "charts/mean_weight_sigma", "charts/log_sigma_std", "losses/policy_loss"):
        assert len(logged[tag]) == 2 and np.isfinite(logged[tag]).all(), tag
    for name in ("surrogate", "w_old", "w_prior", "w_marginal"):
        for tag in (f"grad_norm/{name}", f"grad_norm_sigma/{name}"):
            assert len(logged[tag]) == 2 and np.isfinite(logged[tag]).all(), tag
    # a squared W's estimate below 0 is clamped, and then sends no gradient; W_Y and the surrogate always do
    for name in ("surrogate", "w_marginal"):
        assert all(v > 0 for v in logged[f"grad_norm/{name}"]), name


def test_regularise_every_spaces_the_regularised_steps_and_all_alphas_zero_skip_them(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    calls = []
    regulariser = fwvpo_ppo.functional_regulariser
    monkeypatch.setattr(fwvpo_ppo, "functional_regulariser", lambda *a, **k: calls.append(1) or regulariser(*a, **k))
    # 2 iterations of 2 epochs of 2 minibatches: updates 0-3 of each iteration, regularised at 0 and 3
    fwvpo_ppo.main(fwvpo_ppo.Args(env_id="CartPole-v1", total_timesteps=256, regularise_every=3, **SMOKE))
    assert len(calls) == 4
    calls.clear()
    monkeypatch.setattr(fwvpo_ppo, "random_policy_states", None)  # no pool is collected either
    off = dict(alpha_old=0.0, alpha_prior=0.0, alpha_marginal=0.0)
    fwvpo_ppo.main(fwvpo_ppo.Args(env_id="CartPole-v1", total_timesteps=256, **off, **SMOKE))
    assert calls == []


@pytest.mark.parametrize(
    "fw,env_id,other", [(fwvpo_ppo, "Hopper-v4", "fwvpo_continuous.py"), (fwvpo_continuous, "CartPole-v1", "fwvpo_ppo.py")]
)
def test_each_script_refuses_the_other_action_space(fw, env_id, other):
    with pytest.raises(SystemExit) as err:
        fw.resolve_args(fw.Args(env_id=env_id))
    message = str(err.value)
    assert message.startswith("error: ") and other in message and "\n" not in message


@pytest.mark.parametrize(
    "flags,needle",
    [
        (dict(alpha_prior=-0.1), "--alpha-prior"),
        (dict(alpha_old=math.inf), "--alpha-old"),
        (dict(critic_lr=0.0), "--critic-lr"),
        (dict(gp_lengthscale=-1.0), "--gp-lengthscale"),
        (dict(measurement_size=64, pool_size=32), "pool-size"),
        (dict(num_steps=32, num_minibatches=1, measurement_size=64), "--measurement-size"),
        (dict(entropy_hinge_coef=1.0, num_function_samples=1), "--num-function-samples"),
    ],
)
def test_bad_fwvpo_flags_give_a_one_line_error(flags, needle):
    with pytest.raises(SystemExit) as err:
        fwvpo_ppo.resolve_args(fwvpo_ppo.Args(env_id="CartPole-v1", **flags))
    message = str(err.value)
    assert message.startswith("error: ") and needle in message and "\n" not in message


def test_noisy_training_saves_a_model_that_evaluates_on_the_variants(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = fwvpo_ppo.Args(
        env_id="CartPole-v1", total_timesteps=256, paper_obs_noise=True, save_model=True, **{**SMOKE, "eval_episodes": 0}
    )
    fwvpo_ppo.main(args)
    (model,) = (tmp_path / "runs").glob("*/fwvpo_ppo.model")
    fwvpo_ppo.main(fwvpo_ppo.Args(env_id="CartPole-v1", load_model=str(model), eval_episodes=1, eval_variants=True))
    (result,) = (tmp_path / "runs").glob("*/eval.json")
    assert len(json.loads(result.read_text())) == 1 + len(VARIANTS["CartPole"])
