"""Functional Wasserstein Variational Policy Optimization (FWVPO, paper Section 3, Algorithm 1), discrete actions.

The actor is bnn_kl_ppo.py's BNN (mean-field Gaussian weights, w = mu + softplus(rho) * eps), its
policy the mixture pi(a|s) = E_q[varpi(a|s; theta)], its surrogate PPO's clipped objective averaged
over reparameterised draws (eq. 18). It is regularised in function space instead, on a measurement
set S of states (eq. 12):
  loss = -E_q[J^PPO] + alpha1 W[q_old || q]^2 + alpha2 W[q || p0]^2 + alpha3 W_Y[q_m(f(Y)), q_j(f(Y))]
where q(f) is the distribution of the BNN's functions (logits), q_old that of the iteration's start,
p0 a zero-mean RBF Gaussian-process prior, and each 1-Wasserstein distance W the dual of eq. (7),
estimated with a Lipschitz critic trained with a gradient penalty. The same algorithm for continuous
actions is fwvpo_continuous.py.

    python fwvpo_ppo.py --env-id CartPole-v1
    python fwvpo_ppo.py --env-id Acrobot-v1 --alpha-marginal 0 --save-model --eval-variants
"""

import contextlib
import copy
import math
from dataclasses import asdict, dataclass
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F
import torch.optim as optim
from torch.distributions.categorical import Categorical

from fwvpo_utils import flags, kernels
from fwvpo_utils.diagnostics import actor_grad_norms, posterior_diagnostics
from fwvpo_utils.envs import FiniteObservations, GaussianObsNoise, ObsNormalizer, make_base_env
from fwvpo_utils.fastpath import NormalBuffers, draw_categorical, linear_layers, mlp_forward
from fwvpo_utils.flags import obs_noise_variances
from fwvpo_utils.runs import RunArgs, check_stop, cli, episode_returns, start_run

SCRIPT = "fwvpo_ppo"
# The env family this script trains (discrete actions); the other one has its own script.
FAMILY, OTHER_SCRIPT = "classic", "fwvpo_continuous"


@dataclass
class Args(RunArgs):
    # Environment and budget
    env_id: str = "CartPole-v1"
    """the id of the environment"""
    total_timesteps: int = 500_000
    """total timesteps of training (the paper gives none; its curves run to millions)"""
    num_envs: int = 1
    """the number of parallel environments"""
    paper_obs_noise: bool = False
    """if toggled, add the paper's Gaussian observation noise for this env (appendix G.2)"""
    obs_noise_var: Optional[tuple[float, ...]] = None
    """explicit per-dimension variances of Gaussian observation noise (one value applies to all; None: no noise unless --paper-obs-noise)"""

    # Bayesian actor
    bnn_layers: int = 3
    """how many of the actor's last linear layers are Bayesian, 1 to 3 (three: the paper's appendix H)"""
    num_function_samples: int = 10
    """weight draws per minibatch for the surrogate and for log pi_old"""
    sigma_init: float = 0.5
    """initial standard deviation of each Bayesian weight as a fraction of its layer's prior scale: sigma_init / sqrt(fan-in)"""
    learning_rate_sigma: float = 3e-3
    """the learning rate of every rho (sigma = softplus(rho)), in its own Adam group with eps 1e-8 (not annealed; 0 freezes sigma at its initial value)"""
    ratio: Literal["mixture", "paired"] = "paired"
    """the surrogate's ratio: varpi(a|s; theta_i) / pi_old(a|s) (mixture) or / varpi(a|s; theta_old,i), theta_i and theta_old,i from one eps_i (paired)"""

    # FWVPO, eq. (12)
    alpha_old: float = 0.1
    """alpha1, the coefficient of W[q_old || q]^2 (0: off, with its critic)"""
    alpha_prior: float = 0.01
    """alpha2, the coefficient of W[q || p0]^2 (0: off, with its critic)"""
    alpha_marginal: float = 0.1
    """alpha3, the coefficient of W_Y, eq. (11) (0: off, with its critic)"""
    entropy_hinge_coef: float = 0.0
    """coefficient of a hinge proxy for the entropy condition of eq. (12) (0: off)"""
    entropy_rho: float = 1.0
    """rho of the entropy condition H(q) - H(p0) - 1/(2 rho) >= 0"""
    critic_steps: int = 10
    """steps of each Lipschitz critic before every regularised actor step (Algorithm 1, lines 10-12)"""
    critic_lr: float = 0.01
    """the Lipschitz critics' learning rate"""
    critic_width: int = 32
    """hidden units in each of the two hidden layers of a Lipschitz critic"""
    regularise_every: int = 1
    """train the critics and add the regulariser on every k-th minibatch only (1: every one, as the paper)"""

    # GP prior and measurement sets
    gp_lengthscale: Optional[float] = None
    """the RBF kernel's lengthscale (None: the median distance between the states of each measurement set)"""
    gp_variance: float = 1.0
    """the RBF kernel's variance, the prior variance of every output of f"""
    gp_jitter: float = 1e-4
    """added to the kernel's diagonal before its Cholesky factorisation"""
    measurement_size: int = 64
    """states drawn from the pool for each measurement set, joined by as many from the rollout"""
    pool_size: int = 10_000
    """states a random policy collects into the pool before training (appendix G.1)"""
    pool_capacity: int = 100_000
    """the most states the pool keeps; past it, a uniform sample of all states added"""

    # PPO: the paper's base, Barhate's PPO-PyTorch (appendix G.1) with the paper's Table 2; what --base cleanrl
    # changes is CLEANRL (below Args)
    base: Literal["paper", "cleanrl"] = "paper"
    """the PPO base: `paper` is Barhate's PPO-PyTorch as the paper used it (appendix G.1), `cleanrl` is CleanRL's PPO (PRESETS)"""
    num_steps: int = 2000
    """steps per env per rollout"""
    learning_rate_actor: float = 3e-4
    """the actor's learning rate"""
    learning_rate_critic: float = 1e-3
    """the critic's learning rate"""
    anneal_lr: bool = False
    """anneal both learning rates linearly to zero"""
    adam_eps: float = 1e-8
    """Adam's epsilon"""
    gamma: float = 0.99
    """the discount factor"""
    advantage: Literal["mc", "gae"] = "mc"
    """`mc`: the Monte-Carlo return less the critic's current value, at every epoch (Barhate); `gae`: generalised advantage estimation"""
    gae_lambda: float = 0.95
    """the lambda of generalised advantage estimation (with --advantage gae)"""
    norm_returns: bool = True
    """normalise the Monte-Carlo returns by the batch's mean and std (needs --advantage mc)"""
    bootstrap_truncation: bool = False
    """bootstrap a time-limit truncation with the value of its final observation; off: it ends the episode like a termination"""
    num_minibatches: int = 1
    """minibatches per epoch (1: the full batch)"""
    update_epochs: int = 80
    """epochs per update"""
    norm_adv: bool = False
    """normalise advantages per minibatch"""
    clip_coef: float = 0.2
    """the surrogate clipping coefficient"""
    clip_vloss: bool = False
    """clip the value loss as the surrogate is clipped"""
    ent_coef: float = 0.01
    """the entropy coefficient"""
    vf_coef: float = 1.0
    """the coefficient of the value loss 0.5 * MSE"""
    max_grad_norm: float = 0.0
    """the maximum norm for gradient clipping (0: none)"""
    target_kl: Optional[float] = None
    """stop an update's epochs early once the approximate KL exceeds this (None: never)"""
    orthogonal_init: bool = False
    """orthogonal layer initialisation; off: PyTorch's default"""
    norm_obs: bool = False
    """normalise observations with running statistics"""
    norm_reward: bool = False
    """scale rewards by a running std of the discounted return and clip them to [-10, 10]"""

    # Run: the rest of the run's flags (evaluation, logging, checkpoints, models) are RunArgs'
    exp_name: str = SCRIPT
    """the name of this experiment, part of the run folder's name"""
    seed: int = 1
    """seed of the experiment"""


# What --base cleanrl changes: CleanRL's ppo.py on classic control.
# fmt: off
CLEANRL = dict(
    anneal_lr=True, adam_eps=1e-5, advantage="gae", norm_returns=False, bootstrap_truncation=True, num_minibatches=4,
    norm_adv=True, clip_vloss=True, vf_coef=0.5, max_grad_norm=0.5, orthogonal_init=True,
)
# fmt: on

# The values --base and the env's family change from Args' own, which are the paper's base on classic control.
PRESETS = {("cleanrl", "classic"): CLEANRL}


# Environments -------------------------------------------------------------------------------------
def make_env(args: Args, idx: int, run_name: str, noise_var, seed: int, variant=None, train=True):
    def thunk():
        if args.capture_video and train and idx == 0:
            env = make_base_env(args.env_id, variant, render_mode="rgb_array")
            env = gym.wrappers.RecordVideo(env, f"videos/{run_name}")
        else:
            env = make_base_env(args.env_id, variant)
        env = FiniteObservations(env)
        if noise_var is not None:
            env = GaussianObsNoise(env, noise_var, seed)
        env = gym.wrappers.RecordEpisodeStatistics(env)
        if args.norm_reward and train:
            env = gym.wrappers.NormalizeReward(env, gamma=args.gamma)
            env = gym.wrappers.TransformReward(env, lambda reward: np.clip(reward, -10, 10))
        env.action_space.seed(seed)
        return env

    return thunk


def make_vec_env(args: Args, run_name: str, seed: int, num_envs: int, variant=None, train=True):
    noise_var = obs_noise_variances(args, gym.make(args.env_id).observation_space.shape[0])
    envs = [make_env(args, i, run_name, noise_var, seed + i, variant, train) for i in range(num_envs)]
    return gym.vector.SyncVectorEnv(envs, autoreset_mode=gym.vector.AutoresetMode.SAME_STEP)


# Networks -----------------------------------------------------------------------------------------
def layer_init(layer, std=np.sqrt(2), bias_const=0.0, orthogonal=True):
    """CleanRL's orthogonal initialisation; `orthogonal` off keeps PyTorch's default, as Barhate's code does."""
    if orthogonal:
        torch.nn.init.orthogonal_(layer.weight, std)
        torch.nn.init.constant_(layer.bias, bias_const)
    return layer


class BayesianLinear(nn.Module):
    """Mean-field Gaussian linear layer, w = mu + softplus(rho) * eps (Blundell et al. 2015), applied
    to N weight draws at once: weights [N, in, out], one batched matrix product, no Python loop.
    Scaled per layer by fan-in: every sigma starts at sigma_init / sqrt(in_features), the same fraction
    of each layer's prior scale 1 / sqrt(fan-in). While `noise` is set (see BNNActor.fixed_noise), the
    draws use it instead of fresh standard-normal noise."""

    def __init__(self, in_features: int, out_features: int, std: float, sigma_init: float, orthogonal: bool = True):
        super().__init__()
        init = layer_init(nn.Linear(in_features, out_features), std, orthogonal=orthogonal)
        self.fan_in = in_features
        self.weight_mu = nn.Parameter(init.weight.detach().t().clone())
        self.bias_mu = nn.Parameter(init.bias.detach().clone())
        rho = math.log(math.expm1(sigma_init / math.sqrt(in_features)))  # softplus(rho) = sigma_init / sqrt(fan-in)
        self.weight_rho = nn.Parameter(torch.full_like(self.weight_mu, rho))
        self.bias_rho = nn.Parameter(torch.full_like(self.bias_mu, rho))
        self.rho_init = rho  # sigma_change's reference: sigma as this layer began
        self.noise = None

    def mu_sigma(self):
        """(mu, sigma) of the weight and of the bias, sigma = softplus(rho)."""
        return [(self.weight_mu, F.softplus(self.weight_rho)), (self.bias_mu, F.softplus(self.bias_rho))]

    def noise_shapes(self, num_draws: int) -> list:
        """The shapes of `num_draws` draws' noise: the weight's [N, in, out] and the bias' [N, 1, out]."""
        return [(num_draws,) + self.weight_mu.shape, (num_draws, 1) + self.bias_mu.shape]

    def forward(self, x: torch.Tensor, num_draws: int, mu_sigma=None) -> torch.Tensor:
        """x: [B, in] (shared by all draws) or [N, B, in]; returns [N, B, out].
        `mu_sigma`: `mu_sigma()` computed beforehand (see BNNActor.posterior)."""
        (weight_mu, weight_sigma), (bias_mu, bias_sigma) = self.mu_sigma() if mu_sigma is None else mu_sigma
        weight_eps, bias_eps = self.noise or [torch.randn(shape, device=x.device) for shape in self.noise_shapes(num_draws)]
        weight = torch.addcmul(weight_mu, weight_sigma, weight_eps)
        bias = torch.addcmul(bias_mu, bias_sigma, bias_eps)
        if x.dim() == 2:
            x = x.expand(num_draws, *x.shape)
        return kernels.baddbmm(bias, x, weight)


class BNNActor(nn.Module):
    """The 64-64 tanh actor whose last `bnn_layers` linear layers are Bayesian. One function
    f ~ q(f) is one draw of all Bayesian weights; f(s) gives logits or action means."""

    def __init__(self, obs_dim: int, out_dim: int, bnn_layers: int, sigma_init: float, orthogonal: bool = True):
        super().__init__()
        shapes = [(obs_dim, 64, np.sqrt(2)), (64, 64, np.sqrt(2)), (64, out_dim, 0.01)]
        self.layers = nn.ModuleList(
            BayesianLinear(i, o, std, sigma_init, orthogonal)
            if k >= len(shapes) - bnn_layers
            else layer_init(nn.Linear(i, o), std, orthogonal=orthogonal)
            for k, (i, o, std) in enumerate(shapes)
        )

    def forward(self, x: torch.Tensor, num_draws: int, posterior=None) -> torch.Tensor:
        """f(x) for `num_draws` functions f ~ q(f): [num_draws, B, out]. `posterior`: `posterior()` computed
        beforehand, for passes that take no gradient while the weights stay as they are."""
        mu_sigmas = iter(posterior or [])
        for k, layer in enumerate(self.layers):
            # `.forward`, not the call: no hooks are set, and nn.Module's per-call dispatch costs a
            # rollout step, on one observation, as much as the arithmetic
            bayesian, hidden = isinstance(layer, BayesianLinear), k < len(self.layers) - 1
            x = layer.forward(x, num_draws, next(mu_sigmas, None)) if bayesian else layer.forward(x)
            x = kernels.tanh(x) if hidden else x
        return x

    def bayesian_layers(self):
        return [layer for layer in self.layers if isinstance(layer, BayesianLinear)]

    @torch.no_grad()
    def posterior(self):
        """Each Bayesian layer's `mu_sigma()`. sigma = softplus(rho) changes only at an update, so a rollout
        computes it once instead of at every step, for the same numbers."""
        return [layer.mu_sigma() for layer in self.bayesian_layers()]

    def sigma_parameters(self):
        """Every rho (sigma = softplus(rho)): the optimiser gives them their own group."""
        return [p for layer in self.bayesian_layers() for p in (layer.weight_rho, layer.bias_rho)]

    def draw_noise(self, num_draws: int, device=None):
        """The noise of `num_draws` functions, each Bayesian layer's weight's then bias', layer by layer."""
        return [
            torch.randn(shape, device=device) for layer in self.bayesian_layers() for shape in layer.noise_shapes(num_draws)
        ]

    @contextlib.contextmanager
    def fixed_noise(self, noise):
        """Within the block every pass draws its functions from `noise` (from `draw_noise`), so that
        two actors given the same noise make paired functions theta_i and theta_old,i from one eps_i."""
        layers = self.bayesian_layers()
        for layer, weight_eps, bias_eps in zip(layers, noise[::2], noise[1::2]):
            layer.noise = weight_eps, bias_eps
        try:
            yield
        finally:
            for layer in layers:
                layer.noise = None


class Agent(nn.Module):
    def __init__(self, obs_dim, action_space, norm_obs, bnn_layers, sigma_init, *, orthogonal_init=True):
        super().__init__()
        act_dim = action_space.n
        self.obs_normalizer = ObsNormalizer(obs_dim, norm_obs)
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64), orthogonal=orthogonal_init),
            kernels.Tanh(),
            layer_init(nn.Linear(64, 64), orthogonal=orthogonal_init),
            kernels.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0, orthogonal=orthogonal_init),
        )
        self.actor = BNNActor(obs_dim, act_dim, bnn_layers, sigma_init, orthogonal_init)

    def actor_parameters(self):
        return [p for name, p in self.named_parameters() if name.startswith("actor")]

    def critic_parameters(self):
        return list(self.critic.parameters())

    def get_value(self, x):
        """x: observations already normalised."""
        return self.critic(x)

    def distribution(self, x, num_draws=1):
        """varpi(a|s; theta_i) for `num_draws` weight draws theta_i ~ q, batch shape [num_draws, B]."""
        return Categorical(logits=self.actor(x, num_draws))

    @torch.no_grad()
    def acting_weights(self):
        """What `act` reads, taken once a rollout: the actor's `posterior()`, one function's noise in buffers each step draws
        anew (NormalBuffers: the numbers of `actor.draw_noise(1)`) and the critic's `linear_layers`."""
        noise = NormalBuffers([shape for layer in self.actor.bayesian_layers() for shape in layer.noise_shapes(1)])
        return self.actor.posterior(), noise, linear_layers(self.critic)

    @torch.no_grad()
    def act(self, x, weights):
        """A rollout step's action from the mixture policy, theta ~ q then a ~ varpi(.|s; theta), and V(s). One draw serves the
        batch; each row's action is still a draw from pi(.|s) (`mixture_log_prob` estimates the mixture's log-probability,
        not the drawn varpi's). The action is `distribution(x).sample()[0]`'s, from the same random stream, without a
        distribution object, which costs more than the network at every step. `weights`: `acting_weights()`."""
        posterior, noise, critic = weights
        with self.actor.fixed_noise(noise.draw()):
            out = self.actor.forward(x, 1, posterior)[0]  # `.forward`: see BNNActor.forward
        probs = (out - out.logsumexp(-1, keepdim=True)).softmax(-1)
        return draw_categorical(probs).view(-1), mlp_forward(critic, x)

    def draw_log_probs(self, x, action, num_draws):
        """log varpi(a|s; theta_i) and the entropy of varpi(.|s; theta_i), each [num_draws, B], from the
        normalised logits directly: what `distribution`'s Categorical gives, without its softmax over a
        few actions, which costs more than the actor's last layer."""
        log_p = kernels.log_softmax(self.actor(x, num_draws))
        log_prob = log_p.gather(-1, action.long().expand(num_draws, -1).unsqueeze(-1)).squeeze(-1)
        return log_prob, -(log_p.exp() * log_p).sum(-1)


class LipschitzCritics(nn.Module):
    """The Lipschitz critics of Algorithm 1 (phi~ for q_old, phi' for the prior, phi^ for W_Y) as one batched network:
    critic k is a two-hidden-layer softplus MLP, as Tran et al. (2022) use, with weights [K, in, width] so that one
    baddbmm a layer runs all K. A critic reads one function draw's values on the measurement set for one output
    dimension (shared across dimensions, as Tran et al.); one with fewer inputs (W_Y's, on Y) reads the first
    `in_dims[k]` of zero-padded inputs: the rows of its first layer past them start at 0 and stay 0 (their gradient is
    exactly 0, as their inputs are)."""

    def __init__(self, names: list[str], in_dims: list[int], width: int):
        super().__init__()
        self.names = tuple(names)
        num, n = len(in_dims), max(in_dims)
        fan_in = torch.tensor(in_dims, dtype=torch.float32)[:, None, None]
        self.register_buffer("mask", (torch.arange(n)[None, :, None] < fan_in).float())
        # Xavier-normal weights and standard-normal biases, Tran et al.'s initialisation.
        self.w1 = nn.Parameter(torch.randn(num, n, width) * torch.sqrt(2 / (fan_in + width)) * self.mask)
        self.w2 = nn.Parameter(torch.randn(num, width, width) * math.sqrt(1 / width))
        self.w3 = nn.Parameter(torch.randn(num, width, 1) * math.sqrt(2 / (width + 1)))
        self.b1 = nn.Parameter(torch.randn(num, 1, width))
        self.b2 = nn.Parameter(torch.randn(num, 1, width))
        self.b3 = nn.Parameter(torch.randn(num, 1, 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """phi_k(x) for x [K, B, in]: [K, B]."""
        a1 = torch.baddbmm(self.b1, x, self.w1)
        a2 = torch.baddbmm(self.b2, F.softplus(a1), self.w2)
        return torch.baddbmm(self.b3, F.softplus(a2), self.w3).squeeze(-1)

    @torch.no_grad()
    def set_ascent_gradients(self, rows: torch.Tensor, dout: torch.Tensor, eps: torch.Tensor, penalty_coef: float):
        """Sets each weight's .grad to the gradient of penalty_coef * P_k - G_k summed over critics, where G_k = E[phi_k(x)] -
        E[phi_k(y)] is the dual gap (eq. 7) and P_k = E[(|grad_x phi_k(x_hat)| - 1)^2] the WGAN-GP penalty (Gulrajani et al.
        2017) at x_hat = eps x + (1 - eps) y, written into the last third of `rows` (rows, dout: as train_critics makes them;
        eps: [K, B, 1]). The penalty's input gradient and both terms' weight gradients are the chain rule written out
        (softplus' = sigmoid, sigmoid' = sigmoid (1 - sigmoid)): the same numbers as autograd's double backward (a test
        checks), without its per-operation cost, which dominates on these few rows. Returns P, [K] (`dual_gap` computes G)."""
        B = rows.shape[1] // 3
        torch.add(eps * rows[:, :B], (1 - eps) * rows[:, B : 2 * B], out=rows[:, 2 * B :])  # x_hat: one forward pass for all
        w2t, w3t = self.w2.transpose(1, 2), self.w3.transpose(1, 2)
        a1 = torch.baddbmm(self.b1, rows, self.w1)
        s1, h1 = torch.sigmoid(a1), F.softplus(a1)
        a2 = torch.baddbmm(self.b2, h1, self.w2)
        s2, h2 = torch.sigmoid(a2), F.softplus(a2)
        # grad_x phi at the interpolates, g = ((s2 * w3^T) w2^T * s1) w1^T, and the penalty on its norm
        s1h, s2h = s1[:, 2 * B :], s2[:, 2 * B :]
        u = s2h * w3t
        v = torch.bmm(u, w2t)
        z = v * s1h
        g = torch.bmm(z, self.w1.transpose(1, 2))
        norm = (g.square().sum(-1, keepdim=True) + 1e-12).sqrt()
        off = norm - 1
        penalty = off.square().mean((1, 2))
        # backward: the penalty through g, then both terms through the forward pass
        dg = (2 * penalty_coef / B) * off / norm * g
        dz = torch.bmm(dg, self.w1)
        dv = dz * s1h
        du = torch.bmm(dv, self.w2)
        da2 = dout * w3t * s2
        da2[:, 2 * B :] += du * w3t * s2h * (1 - s2h)
        da1 = torch.bmm(da2, w2t) * s1
        da1[:, 2 * B :] += dz * v * s1h * (1 - s1h)
        self.w1.grad = torch.bmm(rows.transpose(1, 2), da1) + torch.bmm(dg.transpose(1, 2), z)
        self.b1.grad = da1.sum(1, keepdim=True)
        self.w2.grad = torch.bmm(h1.transpose(1, 2), da2) + torch.bmm(dv.transpose(1, 2), u)
        self.b2.grad = da2.sum(1, keepdim=True)
        self.w3.grad = torch.bmm(h2.transpose(1, 2), dout.expand(rows.shape[0], -1, -1)) + (du * s2h).sum(1)[..., None]
        self.b3.grad = torch.zeros_like(self.b3)  # a constant cancels in the gap and has no input gradient
        return penalty


# Algorithm ----------------------------------------------------------------------------------------
def compute_mc_returns(rewards, terminations, truncations, final_values, gamma, normalise):
    """Barhate's Monte-Carlo returns over a rollout of shape [T, num_envs]: the discounted sum of rewards
    to the end of each episode; an episode unfinished at the rollout's end is summed to the rollout's end
    with no bootstrap. A truncation adds gamma * `final_values[t]` (zero unless --bootstrap-truncation).
    `normalise`: by the batch's mean and (sample) std, as Barhate does."""
    dones = torch.maximum(terminations, truncations)
    rewards = rewards + gamma * truncations * (1 - terminations) * final_values
    returns = torch.zeros_like(rewards)
    running = torch.zeros_like(rewards[0])
    for t in reversed(range(rewards.shape[0])):
        running = rewards[t] + gamma * (1 - dones[t]) * running
        returns[t] = running
    if normalise:
        returns = (returns - returns.mean()) / (returns.std() + 1e-7)
    return returns


def compute_gae(rewards, values, terminations, truncations, final_values, next_value, gamma, gae_lambda):
    """Generalised advantage estimation (Schulman et al. 2016) over a rollout of shape [T, num_envs].

    Step t's transition ends an episode if terminated or truncated. A truncation (time limit) is
    bootstrapped with the value of the true final observation, `final_values[t]`; a termination
    is not. `next_value` is the value of the observation after the rollout's last step."""
    dones = torch.maximum(terminations, truncations)
    rewards = rewards + gamma * truncations * (1 - terminations) * final_values
    advantages = torch.zeros_like(rewards)
    lastgaelam = 0
    num_steps = rewards.shape[0]
    for t in reversed(range(num_steps)):
        nextvalues = next_value if t == num_steps - 1 else values[t + 1]
        nextnonterminal = 1.0 - dones[t]
        delta = rewards[t] + gamma * nextvalues * nextnonterminal - values[t]
        advantages[t] = lastgaelam = delta + gamma * gae_lambda * nextnonterminal * lastgaelam
    return advantages, advantages + values


def advantages_and_returns(agent, args, rewards, terminations, truncations, values, final_values, next_obs_raw):
    """A rollout's advantages and returns: generalised advantage estimation's (--advantage gae), or Barhate's
    Monte-Carlo returns, against which ppo_loss takes the advantage anew at every epoch (--advantage mc)."""
    with torch.no_grad():
        term, trunc = (torch.tensor(x, device=values.device) for x in (terminations, truncations))
        if args.advantage == "gae":
            next_value = agent.get_value(agent.obs_normalizer(next_obs_raw)).reshape(1, -1)
            return compute_gae(rewards, values, term, trunc, final_values, next_value, args.gamma, args.gae_lambda)
        returns = compute_mc_returns(rewards, term, trunc, final_values, args.gamma, args.norm_returns)
        return returns - values, returns


@torch.no_grad()
def mixture_log_prob(agent, obs, actions, num_draws):
    """log pi(a|s) = log E_q[varpi(a|s; theta)] (paper eq. 16), a log-mean-exp over `num_draws` draws: the ratio's constant."""
    logp, _ = agent.draw_log_probs(obs, actions, num_draws)
    return torch.logsumexp(logp, 0) - math.log(num_draws)


# The critics of Algorithm 1, by the term of eq. (12) each one estimates.
CRITICS = ("old", "prior", "marginal")
# lambda of the WGAN-GP gradient penalty (Gulrajani et al. 2017), as Tran et al. (2022) use it.
GRADIENT_PENALTY = 10.0


def active_critics(args) -> list[str]:
    """The critics whose term of eq. (12) is on: an alpha of 0 (--alpha-old, --alpha-prior, --alpha-marginal)
    drops its critic and all of its work."""
    return [name for name in CRITICS if getattr(args, f"alpha_{name}") > 0]


def make_critics(names: list[str], in_dims: list[int], width: int, lr: float, device=None):
    """The named critics as one batched network, and its optimiser: Adam at `lr` (the paper gives
    only the rate) with betas (0.5, 0.9), a short memory of past gradients as WGAN critics commonly
    use, since these chase a q that moves at every actor step."""
    critics = LipschitzCritics(names, in_dims, width).to(device)
    return critics, optim.Adam(critics.parameters(), lr=lr, betas=(0.5, 0.9), fused=True)


class StatePool:
    """The global pool of raw (unnormalised) states that measurement sets are drawn from (Algorithm 1,
    line 5): a random policy's states, then every visited state. Past `capacity` it keeps a uniform
    sample of all the states added (reservoir sampling, Vitter 1985), so its memory stays bounded."""

    def __init__(self, capacity: int, obs_dim: int, device):
        self.states = torch.zeros((capacity, obs_dim), device=device)
        self.size = self.seen = 0

    def add(self, states: torch.Tensor):
        capacity = len(self.states)
        free = min(len(states), capacity - self.size)
        self.states[self.size : self.size + free] = states[:free]
        self.size += free
        rest = states[free:]
        # Algorithm R: the i-th state ever added (from 0) takes a uniform slot in [0, i], if it exists.
        index = self.seen + free + torch.arange(len(rest), device=states.device)
        slot = (torch.rand(len(rest), device=states.device) * (index + 1)).long()
        keep = slot < capacity
        self.states[slot[keep]] = rest[keep]
        self.seen += len(states)

    def state_dict(self):
        return self.states, self.size, self.seen

    def load_state_dict(self, state):
        self.states, self.size, self.seen = state

    def sample(self, k: int) -> torch.Tensor:
        """k distinct states of the pool, uniformly."""
        return self.states[torch.randperm(self.size, device=self.states.device)[:k]]


def random_policy_states(args: Args, num_states: int, seed: int) -> torch.Tensor:
    """`num_states` states that a uniformly random policy visits, as the agent sees them before
    normalisation: FWVPO's pool is collected so before training (appendix G.1)."""
    envs = make_vec_env(args, "pool", seed, args.num_envs, train=False)
    obs, _ = envs.reset(seed=seed)
    envs.action_space.seed(seed)
    states = [obs]
    while len(states) * args.num_envs < num_states:
        check_stop()
        obs, _, _, _, _ = envs.step(envs.action_space.sample())
        states.append(obs)
    envs.close()
    return torch.tensor(np.concatenate(states)[:num_states], dtype=torch.float32)


@dataclass
class MeasurementSet:
    """One iteration's measurement set, fixed for the iteration's epochs so that the critics see one input."""

    states: torch.Tensor  # S, normalised: [|S|, obs_dim]
    half: torch.Tensor  # the indices in S of Y, a random half of S (eq. 11)
    prior_chol: torch.Tensor  # L, with L L^T the GP prior's covariance on S (float64)


def gp_prior_cholesky(states: torch.Tensor, lengthscale: Optional[float], variance: float, jitter: float) -> torch.Tensor:
    """The Cholesky factor L of the GP prior's covariance on S, K + jitter I = L L^T, in float64: zero
    mean, RBF kernel k(s, s') = variance exp(-|s - s'|^2 / (2 lengthscale^2)), the same kernel for every
    output dimension. A lengthscale of None takes the median distance between the states."""
    x = states.double()
    dist = torch.cdist(x, x, compute_mode="donot_use_mm_for_euclid_dist")
    if lengthscale is None:
        i, j = torch.triu_indices(len(x), len(x), 1, device=x.device)
        # identical states have median 0, and then every lengthscale gives the same kernel
        lengthscale = dist[i, j].median().clamp_min(1e-12)
    kernel = variance * torch.exp(-0.5 * (dist / lengthscale) ** 2)
    chol, info = torch.linalg.cholesky_ex(kernel + jitter * torch.eye(len(x), dtype=x.dtype, device=x.device))
    if info.item() != 0:
        raise SystemExit(f"error: the GP prior's covariance on {len(x)} states is not positive definite; raise --gp-jitter")
    return chol


def gp_prior_draws(chol: torch.Tensor, num: int) -> torch.Tensor:
    """`num` independent draws of one output dimension of f ~ p0 on S, f(S) = L z with z ~ N(0, I), L
    the Cholesky factor `chol`: [num, |S|]. All draws share L: one Cholesky a measurement set."""
    z = torch.randn(len(chol), num, dtype=chol.dtype, device=chol.device)
    return (chol @ z).T.float()


def draw_measurement_set(pool: StatePool, rollout_states: torch.Tensor, agent, m: int, prior: dict) -> MeasurementSet:
    """S = m pool states and as many of this rollout's (Algorithm 1, lines 5-6), all raw until normalised
    here with the current statistics; Y a random half of S; the Cholesky factor of the GP prior's
    covariance on S (`prior`: gp_prior_cholesky's lengthscale, variance and jitter)."""
    rollout = rollout_states[torch.randperm(len(rollout_states), device=rollout_states.device)[:m]]
    states = agent.obs_normalizer(torch.cat([pool.sample(m), rollout]))
    half = torch.randperm(2 * m, device=states.device)[:m]
    return MeasurementSet(states, half, gp_prior_cholesky(states, **prior))


def critic_inputs(f: torch.Tensor, width: int) -> torch.Tensor:
    """Function draws on a set of states, f [N, |set|, D], as critic inputs [N * D, width]: a row per
    draw and output dimension, divided by sqrt(|set|) so that the critics' metric is the root mean
    square difference on the set (W then does not grow with the set's size), zero-padded to `width`."""
    rows = f.transpose(1, 2).reshape(-1, f.shape[1]) / math.sqrt(f.shape[1])
    return F.pad(rows, (0, width - f.shape[1]))


def dual_gap(critics: LipschitzCritics, x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """E[phi_k(x)] - E[phi_k(y)] per critic k, the Kantorovich-Rubinstein dual of W1 (eq. 7): for a
    1-Lipschitz phi_k a lower bound on W1 that the critic's training tightens. x, y: [K, B, in]; [K]."""
    out = critics(torch.cat([x, y], 1))
    return out[:, : x.shape[1]].mean(1) - out[:, x.shape[1] :].mean(1)


def train_critics(critics: LipschitzCritics, optimizer, x: torch.Tensor, y: torch.Tensor, steps: int):
    """`steps` steps of gradient ascent on each critic's dual gap, less GRADIENT_PENALTY times its gradient penalty at
    fresh random interpolates of paired samples (WGAN-GP), on fixed detached samples x, y [K, B, in] (Algorithm 1, lines
    10-12). The critics share no weight, so one optimiser over the batched weights trains each on its own. Returns the
    last step's penalties, [K]."""
    B = x.shape[1]  # every step reads x's rows, y's, then the interpolates' it writes; and d(-G)/d phi on them
    rows = torch.cat([x, y, y], 1)
    dout = torch.cat([x.new_full((B,), -1 / B), x.new_full((B,), 1 / B), x.new_zeros(B)])[None, :, None]
    for _ in range(steps):
        eps = torch.rand(x.shape[0], x.shape[1], 1, device=x.device)
        penalty = critics.set_ascent_gradients(rows, dout, eps, GRADIENT_PENALTY)
        optimizer.step()
    return penalty


def critic_samples(f, agent, old_actor, ms: MeasurementSet, names, width: int):
    """Both sides of each named critic's dual, [K, N * D, width] each, given q's draws f(S) [N, |S|, D]: q against q_old
    ("old"), q against the GP prior ("prior"), and for W_Y ("marginal") q's draws made on S and restricted to Y against
    N other draws of q made on Y alone (eq. 11; Algorithm 1, lines 7-9). q's draws keep their graph if f has one;
    q_old's and the prior's never do."""
    x, y = [], []
    for name in names:
        if name == "old":
            with torch.no_grad():
                y.append(critic_inputs(old_actor(ms.states, len(f)), width))
            x.append(critic_inputs(f, width))
        elif name == "prior":
            y.append(critic_inputs(gp_prior_draws(ms.prior_chol, f.shape[0] * f.shape[2])[:, :, None], width))
            x.append(critic_inputs(f, width))
        else:
            x.append(critic_inputs(f[:, ms.half], width))
            y.append(critic_inputs(agent.actor(ms.states[ms.half], len(f)), width))
    return torch.stack(x), torch.stack(y)


def entropy_hinge(f: torch.Tensor, prior_variance: float, rho: float) -> torch.Tensor:
    """A proxy for eq. (12)'s condition H(q) - H(p0) - 1/(2 rho) >= 0, which has no tractable form in
    function space: per state of S and output dimension, the entropy of a Gaussian with the variance
    of q's draws f [N, |S|, D] against the GP prior's marginal entropy, hinged at the margin, averaged."""
    # a zero spread (sigma at 0) would make the hinge infinite
    h_q = 0.5 * torch.log(2 * math.pi * math.e * f.var(0).clamp_min(1e-12))
    h_p = 0.5 * math.log(2 * math.pi * math.e * prior_variance)
    return F.relu(h_p + 1 / (2 * rho) - h_q).mean()


def functional_regulariser(agent, old_actor, critics, critic_optimizer, ms: MeasurementSet, num_draws, critic_steps, hinge):
    """The estimates eq. (12)'s regulariser is made of, on the iteration's measurement set, with `num_draws`
    functions of q: `w["old"]`, `w["prior"]` and `w["marginal"]`, the 1-Wasserstein distances W[q_old || q],
    W[q || p0] and W_Y, each its critic's dual gap on fresh draws (q's reparameterised, through which the
    actor gets its gradient) once the critic has taken `critic_steps` steps on detached draws; and
    `w["entropy_hinge"]` if `hinge["coef"]` > 0 (`hinge`: entropy_hinge's prior_variance and rho beside it).
    A term that is off is a zero, and no work. `critics` is None when every alpha is 0. Returns the estimates
    and the logged terms (each W, detached, and its critic's gradient penalty)."""
    zero = torch.zeros((), device=ms.states.device)
    w, terms = dict(old=zero, prior=zero, marginal=zero, entropy_hinge=zero), {}
    f = agent.actor(ms.states, num_draws)
    if critics is not None:
        width = critics.mask.shape[1]
        with torch.no_grad():
            x, y = critic_samples(agent.actor(ms.states, num_draws), agent, old_actor, ms, critics.names, width)
        penalty = train_critics(critics, critic_optimizer, x, y, critic_steps)
        gap = dual_gap(critics, *critic_samples(f, agent, old_actor, ms, critics.names, width))
        for k, name in enumerate(critics.names):
            w[name] = gap[k]
            terms[f"w_{name}"] = gap[k].detach()
            terms[f"gradient_penalty_{name}"] = penalty[k]
    if hinge["coef"] > 0:
        w["entropy_hinge"] = terms["entropy_hinge"] = entropy_hinge(f, hinge["prior_variance"], hinge["rho"])
    return w, terms


def eq12_loss(ppo_loss: torch.Tensor, w: dict, args) -> tuple:
    """Eq. (12), term by term: -E_q[J^PPO] (`ppo_loss`, with PPO's value and entropy terms beside it) plus each
    alpha times its estimate from functional_regulariser (`w`; a term that is off is 0). Returns the loss
    and each weighted term."""
    reg = dict(
        # alpha1 W[q_old || q]^2: an estimate below 0 is sampling noise, which squared would push q away from q_old
        w_old=args.alpha_old * w["old"].clamp(min=0) ** 2,
        w_prior=args.alpha_prior * w["prior"].clamp(min=0) ** 2,  # alpha2 W[q || p0]^2, clamped likewise
        # alpha3 W_Y, signed where eq. (11) takes |W_Y|: for a BNN it is 0 in expectation, and a clamped
        # zero-mean estimate has a gradient that shrinks sigma
        w_marginal=args.alpha_marginal * w["marginal"],
        # eq. (12)'s condition H(q) - H(p0) - 1/(2 rho) >= 0, which has no tractable form: a hinge proxy
        entropy_hinge=args.entropy_hinge_coef * w["entropy_hinge"],
    )
    return ppo_loss + (reg["w_old"] + reg["w_prior"] + reg["w_marginal"] + reg["entropy_hinge"]), reg


# The flags ppo_loss reads, and no other: main gives it only these (fwvpo_utils.flags.only).
LOSS_FLAGS = "advantage norm_adv clip_coef clip_vloss ent_coef vf_coef num_function_samples ratio".split()


def ppo_loss(agent, obs, actions, logprobs, advantages, returns, values, args, old_agent=None):
    """The clipped PPO loss (Schulman et al. 2017, eq. 7; `args`: LOSS_FLAGS' values) averaged over `num_function_samples`
    reparameterised weight draws (paper eq. 18), the ratio of draw i being varpi(a|s; theta_i) /
    pi_old(a|s) (`--ratio mixture`, `logprobs`; None under paired) or / varpi(a|s; theta_old,i), theta_old,i drawn from
    `old_agent` with theta_i's noise (`--ratio paired`), with clipped value loss and entropy bonus, on one minibatch of normalised
    observations: -E_q[J^PPO] of eq. (12). Returns the loss and its logged terms."""
    if args.ratio == "paired":
        # theta_i and theta_old,i from the same eps_i: each function against its own old self
        noise = agent.actor.draw_noise(args.num_function_samples, obs.device)
        with torch.no_grad(), old_agent.actor.fixed_noise(noise):
            logprobs, _ = old_agent.draw_log_probs(obs, actions, args.num_function_samples)
        with agent.actor.fixed_noise(noise):
            newlogprob, entropy = agent.draw_log_probs(obs, actions, args.num_function_samples)
    else:
        newlogprob, entropy = agent.draw_log_probs(obs, actions, args.num_function_samples)
    newvalue = agent.get_value(obs).view(-1)
    if args.advantage == "mc":  # Barhate: the return less the critic's value as it is now, at every epoch
        advantages = returns - newvalue.detach()
    logratio = newlogprob - logprobs
    ratio = logratio.exp()
    with torch.no_grad():
        old_approx_kl = (-logratio).mean()
        approx_kl = ((ratio - 1) - logratio).mean()
        clipfrac = ((ratio - 1.0).abs() > args.clip_coef).float().mean()
    if args.norm_adv and advantages.numel() > 1:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    pg_loss = torch.max(-advantages * ratio, -advantages * torch.clamp(ratio, 1 - args.clip_coef, 1 + args.clip_coef)).mean()
    if args.clip_vloss:
        v_clipped = values + torch.clamp(newvalue - values, -args.clip_coef, args.clip_coef)
        v_loss = 0.5 * torch.max((newvalue - returns) ** 2, (v_clipped - returns) ** 2).mean()
    else:
        v_loss = 0.5 * ((newvalue - returns) ** 2).mean()
    entropy_loss = entropy.mean()
    loss = pg_loss - args.ent_coef * entropy_loss + args.vf_coef * v_loss
    terms = dict(policy_loss=pg_loss, value_loss=v_loss, entropy=entropy_loss)
    # the part of the loss that acts on the actor, for the gradient norms
    parts = dict(surrogate=pg_loss - args.ent_coef * entropy_loss)
    return loss, terms, dict(old_approx_kl=old_approx_kl, approx_kl=approx_kl, clipfrac=clipfrac, parts=parts)


# Flags, models, evaluation ------------------------------------------------------------------------
def model_head(a: dict) -> dict:
    """The Agent's base-dependent construction arguments from a model's (or this run's) args."""
    return dict(orthogonal_init=bool(a["orthogonal_init"]))


def resolve_args(args: Args) -> Args:
    """PRESETS' values for --base and the env's family where no flag gives one, and every flag checked (fwvpo_utils.flags)."""
    return flags.check_fwvpo_flags(flags.resolve_args(args, SCRIPT, PRESETS, FAMILY, OTHER_SCRIPT))


def gp_prior_flags(args: Args) -> dict:
    return dict(lengthscale=args.gp_lengthscale, variance=args.gp_variance, jitter=args.gp_jitter)


def regulariser_flags(args: Args) -> dict:
    """functional_regulariser's values from the flags: the hinge's prior variance is the GP's marginal, jitter included."""
    hinge = dict(coef=args.entropy_hinge_coef, prior_variance=args.gp_variance + args.gp_jitter, rho=args.entropy_rho)
    return dict(num_draws=args.num_function_samples, critic_steps=args.critic_steps, hinge=hinge)


def make_agent(obs_dim: int, action_space, a: dict) -> Agent:
    """The agent a run's (or a model file's) flags make."""
    return Agent(obs_dim, action_space, a["norm_obs"], a["bnn_layers"], a["sigma_init"], **model_head(a))


def make_regulariser(args: Args, names: list[str], obs_dim: int, fresh: bool, device):
    """FWVPO's state across iterations (Algorithm 1): the pool the measurement sets are drawn from, filled by
    a random policy on a fresh run (a resumed run's is in its checkpoint), and the Lipschitz critics `names`
    with their optimizer, warm-started from one iteration to the next. None for each where nothing needs it."""
    critics = critic_optimizer = pool = None
    if names or args.entropy_hinge_coef > 0:
        pool = StatePool(args.pool_capacity, obs_dim, device)
        if fresh:
            print(f"collecting the measurement pool: {args.pool_size} states of a random policy (appendix G.1)")
            pool.add(random_policy_states(args, args.pool_size, args.seed + 30_000).to(device))
    if names:
        in_dims = [args.measurement_size * (1 if name == "marginal" else 2) for name in names]  # |Y| or |S|
        critics, critic_optimizer = make_critics(names, in_dims, args.critic_width, args.critic_lr, device)
    return pool, critics, critic_optimizer


def make_optimizer(agent: Agent, args: Args) -> optim.Adam:
    """Adam over the actor's means and the critic, and every rho in a group of its own, with its own learning
    rate and an eps far below its gradients."""
    sigma_ids = {id(p) for p in agent.actor.sigma_parameters()}
    return optim.Adam(
        [
            dict(params=[p for p in agent.actor_parameters() if id(p) not in sigma_ids], lr=args.learning_rate_actor),
            dict(params=agent.critic_parameters(), lr=args.learning_rate_critic),
            dict(params=agent.actor.sigma_parameters(), lr=args.learning_rate_sigma, eps=1e-8),
        ],
        eps=args.adam_eps,
        fused=True,
    )


def evaluate(agent: Agent, args: Args, episodes: int, device, variant: Optional[dict] = None, seed: int = 0):
    """Episodic returns of the policy, acting as in training, with the observation statistics frozen.
    Weights are drawn afresh at every step, as in training: that is the mixture policy pi(a|s) the
    surrogate's ratios are taken against; a draw held for a whole episode would be another policy."""
    acting = agent.acting_weights()
    policy = lambda obs: agent.act(agent.obs_normalizer(torch.tensor(obs, device=device)), acting)[0].cpu().numpy()
    return episode_returns(make_vec_env(args, "eval", seed, 1, variant, train=False), policy, episodes, seed)


# Main ---------------------------------------------------------------------------------------------
def main(args: Args):
    run = start_run(args, Args, SCRIPT, resolve_args, make_agent)
    args, device = run.args, run.device
    if run.loaded is not None:  # --load-model: evaluate, do not train
        return run.evaluate_loaded(evaluate)

    envs = make_vec_env(args, run.name, args.seed, args.num_envs)
    obs_dim = envs.single_observation_space.shape[0]
    agent = make_agent(obs_dim, envs.single_action_space, asdict(args)).to(device)
    optimizer = make_optimizer(agent, args)
    base_lrs = [args.learning_rate_actor, args.learning_rate_critic]

    # FWVPO's state across iterations: the pool of states and the warm-started critics.
    reg_flags, names = regulariser_flags(args), active_critics(args)
    pool, critics, critic_optimizer = make_regulariser(args, names, obs_dim, run.resumed is None, device)

    loss_args = flags.only(args, LOSS_FLAGS)
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    T, E = args.num_steps, args.num_envs
    obs = torch.zeros((T, E, obs_dim), device=device)
    raw_obs = torch.zeros((T, E, obs_dim), device=device)
    actions = torch.zeros((T, E) + envs.single_action_space.shape, device=device)
    # What the env returns stays in numpy until the rollout ends: one conversion, not one a step.
    rewards, terminations, truncations = (np.zeros((T, E), dtype=np.float32) for _ in range(3))
    final_values = torch.zeros((T, E), device=device)
    values = torch.zeros((T, E), device=device)

    # What a checkpoint holds of the run, by key; --resume puts it back.
    state = dict(agent=agent, optimizer=optimizer, critics=critics, critic_optimizer=critic_optimizer, pool=pool)
    next_obs_raw = torch.tensor(envs.reset(seed=args.seed)[0], device=device)
    global_step, first_iteration, next_obs_raw = run.begin(state, envs, next_obs_raw)
    with run.stopping(agent, envs):
        for iteration in range(first_iteration, num_iterations + 1):
            if args.anneal_lr:
                frac = 1.0 - (iteration - 1.0) / num_iterations
                for group, lr in zip(optimizer.param_groups, base_lrs):
                    group["lr"] = frac * lr

            # Rollout
            final_values.zero_()  # only a truncated step sets its own below
            acting = agent.acting_weights()  # the weights stay as they are until the update
            for step in range(T):
                run.check_stop(global_step)
                global_step += E
                agent.obs_normalizer.update(next_obs_raw)
                next_obs = agent.obs_normalizer(next_obs_raw)
                obs[step] = next_obs
                raw_obs[step] = next_obs_raw
                action, value = agent.act(next_obs, acting)
                values[step] = value.flatten()
                actions[step] = action

                next_obs_np, reward, terminated, truncated, infos = envs.step(action.cpu().numpy())
                rewards[step], terminations[step], truncations[step] = reward, terminated, truncated
                if "final_obs" in infos:
                    ended = truncated & ~terminated
                    if args.bootstrap_truncation and ended.any():
                        final_obs = torch.tensor(np.stack(infos["final_obs"][ended]), device=device, dtype=torch.float32)
                        with torch.no_grad():
                            final_values[step, ended] = agent.get_value(agent.obs_normalizer(final_obs)).flatten()
                    run.log_episodes(infos["final_info"], global_step)
                next_obs_raw = torch.from_numpy(next_obs_np.astype(np.float32)).to(device)

            r = torch.tensor(rewards, device=device)
            run.check_rewards(r, global_step)
            advantages, returns = advantages_and_returns(
                agent, args, r, terminations, truncations, values, final_values, next_obs_raw
            )

            # Update
            b_obs, b_actions = obs.reshape((-1, obs_dim)), actions.reshape((-1,) + envs.single_action_space.shape)
            b_logprobs = (  # pi_old(a|s) for the mixture ratio; the paired one draws q_old's own in ppo_loss
                mixture_log_prob(agent, b_obs, b_actions, args.num_function_samples) if args.ratio == "mixture" else None
            )
            # q_old's own copy, for the paired ratios and for W[q_old || q]
            old_agent = copy.deepcopy(agent).requires_grad_(False) if args.ratio == "paired" or "old" in names else None
            b_advantages, b_returns, b_values = advantages.reshape(-1), returns.reshape(-1), values.reshape(-1)
            batch = (b_obs, b_actions, b_logprobs, b_advantages, b_returns, b_values)
            if pool is not None:
                b_raw_obs = raw_obs.reshape((-1, obs_dim))
                ms = draw_measurement_set(pool, b_raw_obs, agent, args.measurement_size, gp_prior_flags(args))
                pool.add(b_raw_obs)
            b_inds = np.arange(batch_size)
            clipfracs, reg_terms = [], {}
            for epoch in range(args.update_epochs):
                np.random.shuffle(b_inds)
                for start in range(0, batch_size, minibatch_size):
                    mb = b_inds[start : start + minibatch_size]
                    minibatch = [x if x is None else x[mb] for x in batch]
                    loss, terms, stats = ppo_loss(agent, *minibatch, loss_args, old_agent)
                    if pool is not None and ((epoch * batch_size + start) // minibatch_size) % args.regularise_every == 0:
                        q_old = old_agent and old_agent.actor
                        w, reg_terms = functional_regulariser(agent, q_old, critics, critic_optimizer, ms, **reg_flags)
                        terms.update(reg_terms)
                        loss, reg = eq12_loss(loss, w, args)
                        stats["parts"].update({name: part for name, part in reg.items() if part.requires_grad})
                    # Once per update, on its last minibatch (q has moved from q_old by then): which term
                    # acts on q, and how hard. With --target-kl any epoch may be the last, so each epoch's is.
                    last_minibatch = start + minibatch_size >= batch_size
                    if last_minibatch and (epoch == args.update_epochs - 1 or args.target_kl is not None):
                        grad_norms = actor_grad_norms(agent, stats["parts"])
                    run.check_losses(dict(terms, loss=loss), global_step)
                    clipfracs.append(stats["clipfrac"].item())
                    optimizer.zero_grad()
                    loss.backward()
                    if args.max_grad_norm > 0:
                        nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                    optimizer.step()
                if args.target_kl is not None and stats["approx_kl"] > args.target_kl:
                    break

            charts = {**grad_norms, **posterior_diagnostics(agent, b_obs, args.num_function_samples)}
            run.log_update(global_step, optimizer, {**terms, **reg_terms}, stats, clipfracs, b_values, b_returns, charts)
            run.iteration_done(iteration, state, envs, global_step, next_obs_raw)

    run.finish(agent, global_step, envs, evaluate)
    return agent


if __name__ == "__main__":
    cli(main, Args, PRESETS)
