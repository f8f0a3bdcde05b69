"""Specifications of fbnn_kl_ppo.py: the spectral Stein gradient estimator, the functional-KL
surrogate's gradient, the measurement sets, the reduction to PPO, smoke trainings and input checks."""

import copy
import glob
import math
import os
import subprocess
import sys
import textwrap
from dataclasses import asdict

import gymnasium as gym
import numpy as np
import pytest
import torch
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import fbnn_kl_ppo
import ppo
from fwvpo_utils import diagnostics


def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
    return float((a * b).sum() / (a.norm() * b.norm()))


def gaussian_samples(d: int, n: int, seed: int):
    """n samples of a d-dimensional Gaussian with a random mean and covariance, and its exact score
    x -> -Sigma^-1 (x - mu)."""
    g = torch.Generator().manual_seed(seed)
    a = torch.randn(d, d, dtype=torch.float64, generator=g)
    cov = a @ a.T / d + 0.5 * torch.eye(d, dtype=torch.float64)
    mu = torch.randn(d, dtype=torch.float64, generator=g)
    chol = torch.linalg.cholesky(cov)
    x = mu + torch.randn(n, d, dtype=torch.float64, generator=g) @ chol.T
    return x, lambda y: -torch.cholesky_solve((y - mu).T, chol).T


# ----------------------------------------------------------------------------------------------
# SSGE
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("d, bound", [(1, 0.8), (5, 0.75), (20, 0.7)])
def test_ssge_estimates_the_score_of_a_gaussian(d, bound):
    """From 100 samples with the default 0.99 eigenvalue ratio, the estimate points where the true
    score does: mean cosine over five sample sets above the bound."""
    cosines = []
    for seed in range(5):
        x, score = gaussian_samples(d, 100, seed)
        estimate, num_kept = fbnn_kl_ppo.ssge_score(x)
        assert 1 <= int(num_kept) <= 100
        cosines.append(cosine(estimate, score(x)))
    assert np.mean(cosines) > bound, cosines


def test_ssge_with_the_operating_draw_count_has_the_scores_direction_and_magnitude_at_d64():
    """|S| = 64 points, --kl-function-samples draws (the default): mean cosine over five sample sets
    above 0.8, and the estimate's norm within 30 % of the exact score's."""
    n = fbnn_kl_ppo.Args().kl_function_samples
    cosines, ratios = [], []
    for seed in range(5):
        x, score = gaussian_samples(64, n, seed)
        estimate, _ = fbnn_kl_ppo.ssge_score(x)
        exact = score(x)
        cosines.append(cosine(estimate, exact))
        ratios.append(float(estimate.norm() / exact.norm()))
    assert np.mean(cosines) > 0.8, cosines
    assert 0.7 <= np.mean(ratios) <= 1.3, ratios
    # measured 1.02 at 256 draws: a bound this tight also fails an estimate scaled by 0.8 or 1.2
    assert 0.85 <= np.mean(ratios) <= 1.2, ratios


def test_ssge_keeps_the_largest_eigenpairs(monkeypatch):
    """With 10 eigenpairs kept of 100, the largest carry the score; a kernel that returned the smallest
    eigenpairs instead, so that those were kept, gives no estimate at all."""
    x, score = gaussian_samples(5, 100, seed=0)
    right, _ = fbnn_kl_ppo.ssge_score(x, num_eigs=10)
    assert cosine(right, score(x)) > 0.85

    def smallest_eigh(a, num_kept_of):
        values, vectors = torch.linalg.eigh(a)
        num_kept = num_kept_of(values)
        m = int(num_kept.max())
        return values[..., :m], vectors[..., :m], num_kept

    monkeypatch.setattr(fbnn_kl_ppo.kernels, "largest_eigh", smallest_eigh)
    wrong, _ = fbnn_kl_ppo.ssge_score(x, num_eigs=10)
    assert abs(cosine(wrong, score(x))) < 0.3


def test_ssge_eigenvalue_ratio_picks_how_many():
    x, _ = gaussian_samples(5, 50, seed=1)
    counts = [int(fbnn_kl_ppo.ssge_score(x, eig_ratio=r)[1]) for r in (1e-9, 0.5, 0.9, 0.99, 1.0)]
    assert counts[0] == 1 and counts[-1] == 50
    assert counts == sorted(counts) and counts[2] < counts[3]


def test_ssge_at_the_samples_is_its_nystrom_extension_there():
    """At the samples the estimate takes psi_j(x_n) = sqrt(N) u_nj (gram @ u_j = lambda_j u_j) instead of
    the Nystrom extension's product: the same estimate as the extension evaluated at the samples."""
    x, _ = gaussian_samples(20, 256, seed=3)
    x = torch.stack([x, 0.3 * x.flip(0)])  # batched, as the script calls it: [outputs, draws, |S|]
    for num_eigs in (None, 7):
        at_samples, kept = fbnn_kl_ppo.ssge_score(x, num_eigs=num_eigs)
        extended, kept_too = fbnn_kl_ppo.ssge_score(x, x, num_eigs=num_eigs)
        assert torch.equal(kept, kept_too)
        torch.testing.assert_close(at_samples, extended, rtol=1e-9, atol=1e-9 * float(extended.abs().max()))


def test_ssge_nystrom_extension_off_the_samples():
    """The Nystrom extension estimates the score at points that are not samples too."""
    samples, score = gaussian_samples(5, 140, seed=2)
    samples, points = samples[:100], samples[100:]
    estimate, _ = fbnn_kl_ppo.ssge_score(samples, points)
    assert cosine(estimate, score(points)) > 0.8


# ----------------------------------------------------------------------------------------------
# Functional KL
# ----------------------------------------------------------------------------------------------
def test_surrogate_gradient_is_the_kl_gradient_for_gaussians():
    """q = N(mu, diag(sigma^2)) reparameterised, p = N(0, K): the surrogate's gradient matches the
    analytic gradient of KL[q || p], dKL/dmu = K^-1 mu and dKL/dsigma = diag(K^-1) sigma - 1/sigma.
    The sigma part is where SSGE's score of q counts, so it is checked on its own too."""
    K = torch.tensor([[1.0, 0.5, 0.2], [0.5, 1.0, 0.3], [0.2, 0.3, 1.0]], dtype=torch.float64)
    k_inv = torch.linalg.inv(K)
    torch.manual_seed(0)
    mu = torch.tensor([1.0, -0.5, 0.3], requires_grad=True)
    sigma = torch.tensor([0.5, 0.8, 1.2], requires_grad=True)
    f = (mu + sigma * torch.randn(200, 3))[None]  # [out=1, N=200, |S|=3]
    surrogate, _ = fbnn_kl_ppo.functional_kl_surrogate(f, torch.linalg.cholesky(K), None, 0.99)
    surrogate.backward()
    mu64, sigma64 = mu.detach().double(), sigma.detach().double()
    exact_mu, exact_sigma = k_inv @ mu64, k_inv.diagonal() * sigma64 - 1 / sigma64
    assert cosine(torch.cat([mu.grad, sigma.grad]).double(), torch.cat([exact_mu, exact_sigma])) > 0.8
    assert cosine(sigma.grad.double(), exact_sigma) > 0.8


def test_gp_prior_cholesky_is_the_rbf_kernel():
    s = torch.randn(7, 3)
    chol = fbnn_kl_ppo.gp_prior_cholesky(s, lengthscale=0.7, variance=2.0, jitter=1e-3)
    assert chol.dtype == torch.float64
    d2 = ((s[:, None, :] - s[None, :, :]) ** 2).sum(-1).double()
    expected = 2.0 * torch.exp(-d2 / (2 * 0.7**2)) + 1e-3 * torch.eye(7, dtype=torch.float64)
    torch.testing.assert_close(chol @ chol.T, expected)


def test_gaussian_kl_diagnostic_is_the_closed_form_kl():
    """Without shrinkage and with more draws than points, the diagnostic is KL[N(m, C + jitter I) ||
    N(0, K)] of the draws' mean and covariance, summed over outputs."""
    torch.manual_seed(0)
    s = torch.randn(5, 2)
    chol = fbnn_kl_ppo.gp_prior_cholesky(s, 1.0, 1.0, 1e-3)
    f = 0.3 * torch.randn(2, 400, 5, dtype=torch.float64) + torch.linspace(-1, 1, 5, dtype=torch.float64)
    value = fbnn_kl_ppo.gaussian_kl_diagnostic(f, chol, jitter=1e-3, shrinkage=0.0)
    prior = torch.distributions.MultivariateNormal(torch.zeros(5, dtype=torch.float64), scale_tril=chol)
    expected = 0.0
    for out in range(2):
        cov = torch.cov(f[out].T) + 1e-3 * torch.eye(5, dtype=torch.float64)
        q = torch.distributions.MultivariateNormal(f[out].mean(0), cov)
        expected += float(torch.distributions.kl_divergence(q, prior))
    assert value == pytest.approx(expected, rel=1e-6)


def test_gaussian_kl_diagnostic_is_near_zero_for_draws_of_the_prior():
    """Draws of the GP prior itself, with or without shrinkage (towards the prior's covariance)."""
    torch.manual_seed(1)
    s = torch.randn(6, 2)
    chol = fbnn_kl_ppo.gp_prior_cholesky(s, 1.0, 1.0, 1e-2)
    f = torch.randn(3, 4000, 6, dtype=torch.float64) @ chol.T
    for shrinkage in (0.0, 0.5):
        assert abs(fbnn_kl_ppo.gaussian_kl_diagnostic(f, chol, jitter=1e-6, shrinkage=shrinkage)) < 0.05
    shifted = fbnn_kl_ppo.gaussian_kl_diagnostic(f + 1.0, chol, jitter=1e-6)
    assert shifted > 1.0


def test_measurement_sets_follow_the_shifted_capped_geometric():
    args = fbnn_kl_ppo.Args(measurement_geom_p=0.25, measurement_min=3, measurement_max=12)
    np.random.seed(0)
    sets = [
        fbnn_kl_ppo.draw_measurement_set(50, args.measurement_min, args.measurement_max, args.measurement_geom_p)
        for _ in range(4000)
    ]
    sizes = np.array([len(s) for s in sets])
    assert sizes.min() == 3 and sizes.max() == 12
    assert all(len(np.unique(s)) == len(s) and s.min() >= 0 and s.max() < 50 for s in sets)
    # P(|S| = 3) = p and P(|S| = 12) = P(G >= 10) = (1 - p)^9
    assert np.mean(sizes == 3) == pytest.approx(0.25, abs=0.03)
    assert np.mean(sizes == 12) == pytest.approx(0.75**9, abs=0.02)


# ----------------------------------------------------------------------------------------------
# Reduction to PPO
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("base", ["paper", "cleanrl"])
@pytest.mark.parametrize("env_id", ["CartPole-v1", "Hopper-v4"])
def test_zero_sigma_and_no_kl_is_ppo(env_id, base):
    """All weight sigmas at 0 and --kl-coef 0: the same loss, terms and gradients as ppo.py on the
    same batch and weights (BayesianLinear stores its weights transposed, [in, out])."""
    args = fbnn_kl_ppo.resolve_args(fbnn_kl_ppo.Args(env_id=env_id, kl_coef=0.0, base=base, ratio="mixture"))
    ppo_args = ppo.resolve_args(ppo.Args(env_id=env_id, base=base))
    env = gym.make(env_id)
    obs_dim, space = env.observation_space.shape[0], env.action_space
    env.close()
    torch.manual_seed(0)
    ref = ppo.Agent(obs_dim, space, ppo_args.norm_obs, **ppo.model_head(asdict(ppo_args)))
    agent = fbnn_kl_ppo.Agent(
        obs_dim, space, args.norm_obs, args.bnn_layers, args.sigma_init, **fbnn_kl_ppo.model_head(asdict(args))
    )
    agent.critic.load_state_dict(ref.critic.state_dict())
    if ref.continuous and not ref.fixed_action_std:
        agent.actor_logstd.data.copy_(ref.actor_logstd.data + 0.3)
        ref.actor_logstd.data.add_(0.3)
    linears = [m for m in ref.actor if isinstance(m, torch.nn.Linear)]
    for layer, linear in zip(agent.actor.layers, linears):
        if isinstance(layer, fbnn_kl_ppo.BayesianLinear):
            layer.weight_mu.data.copy_(linear.weight.data.t())
            layer.bias_mu.data.copy_(linear.bias.data)
            layer.weight_rho.data.fill_(-math.inf)  # softplus(-inf) = 0: sigma exactly 0
            layer.bias_rho.data.fill_(-math.inf)
        else:
            layer.load_state_dict(linear.state_dict())
    B = 64
    obs = torch.randn(B, obs_dim)
    with torch.no_grad():
        actions, logprobs, _, values = ref.get_action_and_value(obs)
    logprobs = logprobs + 0.1 * torch.randn(B)  # ratios away from 1, so clipping is exercised
    advantages, returns = torch.randn(B), torch.randn(B)
    values = values.flatten()
    loss_ref, terms_ref, _ = ppo.ppo_loss(ref, obs, actions, logprobs, advantages, returns, values, ppo_args)
    loss, terms, _ = fbnn_kl_ppo.ppo_loss(agent, obs, actions, logprobs, advantages, returns, values, args)
    torch.testing.assert_close(loss, loss_ref)
    for name in terms_ref:
        torch.testing.assert_close(terms[name], terms_ref[name])
    loss_ref.backward()
    loss.backward()
    assert len(agent.actor.bayesian_layers()) == args.bnn_layers
    for layer in agent.actor.bayesian_layers():
        linear = linears[list(agent.actor.layers).index(layer)]
        torch.testing.assert_close(layer.weight_mu.grad, linear.weight.grad.t())
        torch.testing.assert_close(layer.bias_mu.grad, linear.bias.grad)


def cartpole_agent(sigma_init=0.5):
    env = gym.make("CartPole-v1")
    obs_dim, space = env.observation_space.shape[0], env.action_space
    env.close()
    return fbnn_kl_ppo.Agent(obs_dim, space, False, 3, sigma_init), obs_dim


def random_batch(obs_dim, n=64):
    return (
        torch.randn(n, obs_dim),
        torch.randint(0, 2, (n,)),
        torch.randn(n) * 0.3 - 0.7,
        torch.randn(n),
        torch.randn(n),
        torch.randn(n),
    )


def actor_grads(agent, loss):
    return torch.cat([g.flatten() for g in torch.autograd.grad(loss, agent.actor_parameters(), retain_graph=True)])


@pytest.mark.parametrize("ratio", ["mixture", "paired"])
def test_the_loss_gradient_is_the_surrogates_plus_coefficient_times_the_functional_kls(ratio):
    """The same draws with --kl-coef 0 give the surrogate's gradient; the difference is kl_coef times
    the gradient of the functional-KL surrogate on --kl-function-samples draws of their own on S."""
    torch.manual_seed(0)
    agent, obs_dim = cartpole_agent()
    old = copy.deepcopy(agent)
    batch, ms = random_batch(obs_dim), torch.randn(40, obs_dim)
    args = fbnn_kl_ppo.resolve_args(fbnn_kl_ppo.Args(env_id="CartPole-v1", kl_coef=0.05, ratio=ratio, kl_function_samples=64))
    off = fbnn_kl_ppo.resolve_args(fbnn_kl_ppo.Args(env_id="CartPole-v1", kl_coef=0.0, ratio=ratio))
    torch.manual_seed(1)
    loss, _, stats = fbnn_kl_ppo.ppo_loss(agent, *batch, args, ms, old)
    torch.manual_seed(1)
    loss_off, _, _ = fbnn_kl_ppo.ppo_loss(agent, *batch, off, None, old)
    torch.manual_seed(1)
    agent.actor.draw_noise(args.num_function_samples)  # the surrogate's draws come first
    f = agent.actor(ms, 64)
    chol = fbnn_kl_ppo.gp_prior_cholesky(ms, args.gp_lengthscale, args.gp_variance, args.gp_jitter)
    kl_surrogate, _ = fbnn_kl_ppo.functional_kl_surrogate(f.permute(2, 0, 1), chol, None, args.ssge_eig_ratio)
    expected = 0.05 * actor_grads(agent, kl_surrogate)
    assert expected.norm() > 1e-3 * actor_grads(agent, loss_off).norm()
    torch.testing.assert_close(actor_grads(agent, loss) - actor_grads(agent, loss_off), expected, rtol=1e-4, atol=1e-7)
    torch.testing.assert_close(actor_grads(agent, stats["parts"]["functional_kl"]), expected, rtol=1e-4, atol=1e-7)


@pytest.mark.parametrize("ratio", ["mixture", "paired"])
def test_rho_gets_a_gradient_from_the_surrogate_alone(ratio):
    torch.manual_seed(0)
    agent, obs_dim = cartpole_agent()
    old = copy.deepcopy(agent)
    with torch.no_grad():
        for p in old.actor.parameters():
            p.add_(torch.randn_like(p) * 0.05)
    args = fbnn_kl_ppo.resolve_args(fbnn_kl_ppo.Args(env_id="CartPole-v1", kl_coef=0.0, ent_coef=0.0, ratio=ratio))
    _, terms, _ = fbnn_kl_ppo.ppo_loss(agent, *random_batch(obs_dim), args, None, old)
    for g in torch.autograd.grad(terms["policy_loss"], agent.actor.sigma_parameters()):
        assert torch.isfinite(g).all() and g.abs().mean() > 1e-7


@pytest.mark.parametrize("gp_variance, direction", [(1.0, "up"), (1e-4, "down")])
def test_the_functional_kl_alone_moves_the_function_spread_towards_the_gp_priors(gp_variance, direction):
    """Surrogate off, the optimiser's settings of main (every rho in its own group), 128 draws on 32
    points: within 150 steps the spread of f on S (about 0.27 at the start) rises at least 1.5x
    towards a GP prior of std 1, or falls at least 1.5x towards one of std 0.01, and the mean sigma
    with it (measured: 0.27 -> 0.46 and 0.27 -> 0.17)."""
    torch.manual_seed(0)
    agent, obs_dim = cartpole_agent()
    args = fbnn_kl_ppo.resolve_args(fbnn_kl_ppo.Args(env_id="CartPole-v1", gp_variance=gp_variance, kl_function_samples=128))
    ms = torch.randn(32, obs_dim)
    chol = fbnn_kl_ppo.gp_prior_cholesky(ms, args.gp_lengthscale, args.gp_variance, args.gp_jitter)
    sigma_ids = {id(p) for p in agent.actor.sigma_parameters()}
    optimizer = torch.optim.Adam(
        [
            dict(params=[p for p in agent.actor_parameters() if id(p) not in sigma_ids], lr=args.learning_rate_actor),
            dict(params=agent.actor.sigma_parameters(), lr=args.learning_rate_sigma, eps=1e-8),
        ],
        eps=1e-5,
    )
    with torch.no_grad():
        start, start_sigma = diagnostics.function_spread(agent, ms, 200), diagnostics.mean_weight_sigma(agent.actor)
    for _ in range(150):
        f = agent.actor(ms, args.kl_function_samples)
        surrogate, _ = fbnn_kl_ppo.functional_kl_surrogate(f.permute(2, 0, 1), chol, None, args.ssge_eig_ratio)
        optimizer.zero_grad()
        (args.kl_coef * surrogate).backward()
        optimizer.step()
    with torch.no_grad():
        end, end_sigma = diagnostics.function_spread(agent, ms, 200), diagnostics.mean_weight_sigma(agent.actor)
    assert (end > 1.5 * start) if direction == "up" else (end < start / 1.5), (start, end)
    assert (end_sigma > start_sigma) if direction == "up" else (end_sigma < start_sigma), (start_sigma, end_sigma)


# ----------------------------------------------------------------------------------------------
# Smoke trainings
# ----------------------------------------------------------------------------------------------
def scalars(tmp_path):
    run = glob.glob(str(tmp_path / "runs" / "*"))[0]
    acc = EventAccumulator(run, size_guidance={"scalars": 0})
    acc.Reload()
    return {tag: [e.value for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}


@pytest.mark.parametrize(
    "env_id, extra",
    [
        ("CartPole-v1", dict(paper_obs_noise=True)),
        ("Hopper-v4", dict(num_minibatches=4)),
    ],
)
def test_smoke_training_logs_the_functional_kl_diagnostics(env_id, extra, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    args = fbnn_kl_ppo.Args(
        env_id=env_id,
        total_timesteps=512,
        num_steps=256,
        update_epochs=2,
        eval_episodes=1,
        measurement_min=8,
        measurement_max=32,
        **{"num_minibatches": 2, **extra},
    )
    fbnn_kl_ppo.main(args)
    logged = scalars(tmp_path)
    for tag in ("losses/gaussian_kl_diagnostic", "charts/ssge_num_eigs", "charts/function_spread", "charts/mean_weight_sigma"):
        assert len(logged[tag]) == 2, tag  # once an iteration
        assert all(math.isfinite(v) for v in logged[tag]), tag
    assert all(1 <= v <= args.kl_function_samples for v in logged["charts/ssge_num_eigs"])
    for tag in ("charts/log_sigma_std", "grad_norm/surrogate", "grad_norm/functional_kl", "grad_norm_sigma/functional_kl"):
        assert len(logged[tag]) == 2 and all(math.isfinite(v) for v in logged[tag]), tag
    assert all(v > 0 for v in logged["grad_norm/functional_kl"])
    assert all(v > 0 for v in logged["charts/function_spread"] + logged["charts/mean_weight_sigma"])
    assert all(v >= 0 for v in logged["losses/gaussian_kl_diagnostic"])


def test_a_saved_model_loads_with_its_own_architecture(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    tiny = dict(
        total_timesteps=200,
        num_steps=200,
        num_minibatches=2,
        update_epochs=1,
        eval_episodes=0,
        measurement_min=8,
        measurement_max=32,
    )
    trained = fbnn_kl_ppo.main(fbnn_kl_ppo.Args(env_id="CartPole-v1", bnn_layers=1, save_model=True, **tiny))
    (path,) = glob.glob("runs/*/fbnn_kl_ppo.model")
    loaded = fbnn_kl_ppo.main(fbnn_kl_ppo.Args(env_id="CartPole-v1", load_model=path, eval_episodes=1, exp_name="load"))
    assert len(loaded.actor.bayesian_layers()) == 1
    for (name, a), b in zip(trained.state_dict().items(), loaded.state_dict().values()):
        assert torch.equal(a, b), name


# ----------------------------------------------------------------------------------------------
# Input checks
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "flags, message",
    [
        (dict(measurement_geom_p=0.0), "--measurement-geom-p"),
        (dict(measurement_geom_p=1.5), "--measurement-geom-p"),
        (dict(measurement_geom_p=math.nan), "--measurement-geom-p"),
        (dict(measurement_min=64, measurement_max=32), "--measurement-min"),
        (dict(measurement_min=0), "--measurement-min"),
        (dict(measurement_max=4000), "the batch size (2000)"),
        (dict(kl_coef=-1.0), "--kl-coef"),
        (dict(gp_lengthscale=0.0), "--gp-lengthscale"),
        (dict(gp_variance=-1.0), "--gp-variance"),
        (dict(gp_jitter=0.0), "--gp-jitter"),
        (dict(ssge_eig_ratio=0.0), "--ssge-eig-ratio"),
        (dict(ssge_eig_ratio=1.5), "--ssge-eig-ratio"),
        (dict(ssge_num_eigs=0), "--ssge-num-eigs"),
        (dict(ssge_num_eigs=257), "--ssge-num-eigs"),
        (dict(kl_function_samples=1), "--kl-function-samples >= 2"),
        (dict(learning_rate_sigma=0.0), "--learning-rate-sigma"),
    ],
)
def test_bad_flags_give_one_line_errors(flags, message):
    with pytest.raises(SystemExit) as e:
        fbnn_kl_ppo.resolve_args(fbnn_kl_ppo.Args(env_id="CartPole-v1", **flags))
    text = str(e.value)
    assert text.startswith("error: ") and "\n" not in text and message in text, text


def test_one_function_draw_is_fine_for_the_surrogate_the_kl_has_its_own():
    args = fbnn_kl_ppo.resolve_args(fbnn_kl_ppo.Args(env_id="CartPole-v1", num_function_samples=1))
    assert args.num_function_samples == 1 and args.kl_function_samples >= 2


def test_a_run_gives_scipys_openblas_its_torch_threads(tmp_path):
    """kernels.largest_eigh's LAPACK is scipy's OpenBLAS, which by default starts a thread a core, whose spinning
    at one torch thread doubled the kernel's CPU time: a run gives it --num-threads before it loads. In a fresh
    process, where no scipy is loaded, with neither OMP_NUM_THREADS nor OPENBLAS_NUM_THREADS set."""
    if (os.cpu_count() or 1) < 2:
        pytest.skip("one core: OpenBLAS takes one thread anyway")
    code = textwrap.dedent(
        """
        import ctypes
        import fbnn_kl_ppo
        tiny = dict(total_timesteps=128, num_steps=128, update_epochs=1, measurement_min=8, measurement_max=16)
        fbnn_kl_ppo.main(fbnn_kl_ppo.Args(env_id="CartPole-v1", eval_episodes=0, checkpoint_every=0, **tiny))
        (lib,) = {line.split()[-1] for line in open("/proc/self/maps") if "libscipy_openblas" in line and "scipy.libs" in line}
        print(ctypes.CDLL(lib).scipy_openblas_get_num_threads())
        """
    )
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS")}
    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    done = subprocess.run(
        [sys.executable, "-c", code], cwd=tmp_path, env=dict(env, PYTHONPATH=root), capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.split()[-1] == "1"
