"""Functional-KL variational PPO: fBNN-KL-PPO, or FKVPO (paper eq. 4, Section 5.1, appendix G.1).

The actor's last `--bnn-layers` linear layers are mean-field Gaussian, w = mu + softplus(rho) * eps,
and the weight distribution induces a distribution q(f) over functions from states to logits or
action means. The policy is the mixture over function draws, pi(a|s) = E_q[varpi(a|s; f)] (paper
eq. 17); the surrogate is PPO's clipped objective averaged over reparameterised draws (eq. 18),
regularised in function space by KL[q(f) || p0(f)] to a zero-mean RBF Gaussian-process prior p0 (eq. 4),
evaluated on random measurement sets S as grid functional VI does (Ma and Hernandez-Lobato 2021): the
score of q(f(S)) is estimated from the draws by the spectral Stein gradient estimator (Shi, Sun and
Zhu 2018), the prior's score is analytic.

    python fbnn_kl_ppo.py --env-id CartPole-v1
    python fbnn_kl_ppo.py --env-id Hopper-v4 --save-model --eval-variants
    python fbnn_kl_ppo.py --env-id Hopper-v4 --load-model runs/<run>/fbnn_kl_ppo.model --eval-variants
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
from torch.distributions.normal import Normal

from fwvpo_utils import flags, kernels
from fwvpo_utils.diagnostics import actor_grad_norms, posterior_diagnostics
from fwvpo_utils.envs import FiniteObservations, GaussianObsNoise, ObsNormalizer, make_base_env
from fwvpo_utils.fastpath import NormalBuffers, draw_categorical, draw_normal, linear_layers, mlp_forward
from fwvpo_utils.flags import obs_noise_variances
from fwvpo_utils.runs import RunArgs, cli, episode_returns, start_run

SCRIPT = "fbnn_kl_ppo"


@dataclass
class Args(RunArgs):
    # Environment and budget
    env_id: str = "CartPole-v1"
    """the id of the environment"""
    total_timesteps: int = 500_000
    """total timesteps of training"""
    num_envs: int = 1
    """the number of parallel environments"""
    paper_obs_noise: bool = False
    """if toggled, add the paper's Gaussian observation noise for this env (appendix G.2)"""
    obs_noise_var: Optional[tuple[float, ...]] = None
    """explicit per-dimension variances of Gaussian observation noise (one value applies to all; None: no noise unless --paper-obs-noise)"""

    # Bayesian actor
    bnn_layers: int = 3
    """how many of the actor's last linear layers are Bayesian, 1 to 3 (three: the paper's appendix H; MUJOCO's two: G.1)"""
    num_function_samples: int = 10
    """function draws per minibatch for the surrogate and for log pi_old (the functional KL has its own)"""
    sigma_init: float = 0.5
    """initial standard deviation of each Bayesian weight as a fraction of its layer's prior scale: sigma_init / sqrt(fan-in)"""
    learning_rate_sigma: float = 3e-3
    """the learning rate of every rho (sigma = softplus(rho)), in its own Adam group with eps 1e-8 (not annealed)"""
    ratio: Literal["mixture", "paired"] = "paired"
    """the surrogate's ratio: varpi(a|s; theta_i) / pi_old(a|s) (mixture) or / varpi(a|s; theta_old,i), theta_i and theta_old,i from one eps_i (paired)"""

    # Functional KL to a GP prior
    kl_coef: float = 1e-4
    """coefficient of KL[q(f(S)) || p0(f(S))] on each minibatch's measurement set S (0: BNN-PPO)"""
    kl_function_samples: int = 256
    """function draws on S for the functional KL's score estimate only (one extra actor pass): SSGE needs many where |S| is large"""
    gp_lengthscale: float = 1.0
    """lengthscale of the GP prior's RBF kernel, on the states as the agent sees them"""
    gp_variance: float = 1.0
    """variance of the GP prior's RBF kernel, the same for every output (logit or action mean)"""
    gp_jitter: float = 1e-4
    """added to the diagonal of the GP prior's covariance on S before the Cholesky"""
    measurement_geom_p: float = 0.03
    """parameter of the geometric distribution of the measurement-set size, in (0, 1]"""
    measurement_min: int = 32
    """the smallest measurement set: |S| = measurement-min - 1 + Geometric(measurement-geom-p)"""
    measurement_max: int = 256
    """the largest measurement set (larger draws are capped), and the size of the diagnostic's set"""
    ssge_num_eigs: Optional[int] = None
    """how many eigenpairs, the largest, SSGE keeps (None: as many as --ssge-eig-ratio asks)"""
    ssge_eig_ratio: float = 0.99
    """SSGE keeps the fewest largest eigenpairs whose eigenvalues reach this fraction of their sum"""

    # PPO: the paper's base, Barhate's PPO-PyTorch (appendix G.1) with the paper's Table 2; what --base cleanrl
    # changes is CLEANRL, what a MuJoCo env changes MUJOCO (below Args)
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
    clip_action: bool = False
    """continuous actions: clip actions to the action space before the env sees them"""
    tanh_mean: bool = True
    """continuous actions: squash the action mean with tanh"""
    fixed_action_std: bool = True
    """continuous actions: a fixed action std, 0.6 lowered by 0.05 every 250k steps to 0.1 (Barhate); off: a learned state-independent log-std"""

    # Run: the rest of the run's flags (evaluation, logging, checkpoints, models) are RunArgs'
    exp_name: str = SCRIPT
    """the name of this experiment, part of the run folder's name"""
    seed: int = 1
    """seed of the experiment"""


# What a MuJoCo env (continuous actions) changes: the paper's Table 3, and CleanRL's MuJoCo total (the paper gives none).
MUJOCO = dict(total_timesteps=1_000_000, num_steps=10240, learning_rate_critic=3e-4, update_epochs=10, bnn_layers=2)

# What --base cleanrl changes: CleanRL's ppo.py on classic control.
# fmt: off
CLEANRL = dict(
    anneal_lr=True, adam_eps=1e-5, advantage="gae", norm_returns=False, bootstrap_truncation=True, num_minibatches=4,
    norm_adv=True, clip_vloss=True, vf_coef=0.5, max_grad_norm=0.5, orthogonal_init=True,
)
# fmt: on

# What CleanRL's ppo_continuous_action.py changes beyond CLEANRL on MuJoCo.
# fmt: off
CLEANRL_MUJOCO = dict(
    num_steps=2048, num_minibatches=32, ent_coef=0.0, norm_obs=True, norm_reward=True, clip_action=True, tanh_mean=False,
    fixed_action_std=False,
)
# fmt: on

# The values --base and the env's family change from Args' own, which are the paper's base on classic control.
PRESETS = {
    ("paper", "mujoco"): MUJOCO,
    ("cleanrl", "classic"): CLEANRL,
    ("cleanrl", "mujoco"): {**MUJOCO, **CLEANRL, **CLEANRL_MUJOCO},
}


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
        if args.clip_action:
            env = gym.wrappers.ClipAction(env)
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
    def __init__(
        self,
        obs_dim,
        action_space,
        norm_obs,
        bnn_layers,
        sigma_init,
        *,
        orthogonal_init=True,
        tanh_mean=False,
        fixed_action_std=False,
    ):
        super().__init__()
        self.continuous = isinstance(action_space, gym.spaces.Box)
        act_dim = action_space.shape[0] if self.continuous else action_space.n
        self.obs_normalizer = ObsNormalizer(obs_dim, norm_obs)
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64), orthogonal=orthogonal_init),
            kernels.Tanh(),
            layer_init(nn.Linear(64, 64), orthogonal=orthogonal_init),
            kernels.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0, orthogonal=orthogonal_init),
        )
        self.actor = BNNActor(obs_dim, act_dim, bnn_layers, sigma_init, orthogonal_init)
        self.tanh_mean, self.fixed_action_std = tanh_mean, fixed_action_std
        if self.continuous and fixed_action_std:
            # a buffer, not a parameter: the schedule sets it, and a saved model keeps it
            self.register_buffer("action_std", torch.full((1, act_dim), action_std_at(0)))
        elif self.continuous:
            self.actor_logstd = nn.Parameter(torch.zeros(1, act_dim))

    def actor_parameters(self):
        return [p for name, p in self.named_parameters() if name.startswith("actor")]

    def critic_parameters(self):
        return list(self.critic.parameters())

    def get_value(self, x):
        """x: observations already normalised."""
        return self.critic(x)

    def distribution(self, x, num_draws=1):
        """varpi(a|s; theta_i) for `num_draws` weight draws theta_i ~ q, batch shape [num_draws, B]."""
        return self.varpi(self.actor(x, num_draws))

    def varpi(self, out):
        """varpi(a|f(s)), the action distribution given the actor's outputs f(s), logits or action means."""
        if self.continuous:
            mean = torch.tanh(out) if self.tanh_mean else out
            std = self.action_std if self.fixed_action_std else self.actor_logstd.exp()
            return Normal(mean, std.expand_as(mean))
        return Categorical(logits=out)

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
        if self.continuous:
            mean = torch.tanh(out) if self.tanh_mean else out
            std = self.action_std if self.fixed_action_std else self.actor_logstd.exp()
            return draw_normal(mean, std.expand_as(mean)), mlp_forward(critic, x)
        probs = (out - out.logsumexp(-1, keepdim=True)).softmax(-1)
        return draw_categorical(probs).view(-1), mlp_forward(critic, x)

    def draw_log_probs(self, x, action, num_draws):
        """log varpi(a|s; theta_i) and the entropy of varpi(.|s; theta_i), each [num_draws, B]. For discrete
        actions from the normalised logits directly, and for continuous ones summed over the action's
        dimensions: what `varpi`'s Categorical or Normal gives, without the Categorical's softmax over a
        few actions or the log of the Normal's std expanded to every row and draw, each costlier than
        the actor's last layer."""
        if self.continuous:
            out = self.actor(x, num_draws)
            mean = torch.tanh(out) if self.tanh_mean else out
            std = self.action_std if self.fixed_action_std else self.actor_logstd.exp()
            log_std = std.log()  # [1, act_dim]: Normal(mean, std)'s log-density and entropy by their formulas
            log_prob = -((action - mean) ** 2) / (2 * std**2) - log_std - math.log(math.sqrt(2 * math.pi))
            entropy = (0.5 + 0.5 * math.log(2 * math.pi) + log_std).sum(-1)
            return log_prob.sum(-1), entropy.expand(log_prob.shape[:-1])
        log_p = kernels.log_softmax(self.actor(x, num_draws))
        log_prob = log_p.gather(-1, action.long().expand(num_draws, -1).unsqueeze(-1)).squeeze(-1)
        return log_prob, -(log_p.exp() * log_p).sum(-1)


# Algorithm ----------------------------------------------------------------------------------------
def action_std_at(global_step: int) -> float:
    """Barhate's fixed action std at a step: 0.6, lowered by 0.05 every 250k steps, down to 0.1."""
    return max(0.1, round(0.6 - 0.05 * (global_step // 250_000), 4))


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


def draw_measurement_set(num_states: int, smallest: int, largest: int, geom_p: float) -> np.ndarray:
    """Indices of a measurement set S as grid functional VI draws one (Ma and Hernandez-Lobato 2021;
    paper appendix G.1): |S| = smallest - 1 + G with G ~ Geometric(geom_p) on {1, 2, ...}, capped at
    largest; the points uniform from the rollout's `num_states`, without replacement."""
    size = min(smallest - 1 + int(np.random.geometric(geom_p)), largest)
    return np.random.choice(num_states, size, replace=False)


def squared_distances(x1: torch.Tensor, x2: torch.Tensor) -> torch.Tensor:
    """|x1_i - x2_j|^2 for x1 [..., n1, d] and x2 [..., n2, d]: [..., n1, n2], by matrix products."""
    sq = x1.square().sum(-1)[..., :, None] + x2.square().sum(-1)[..., None, :] - 2 * x1 @ x2.mT
    return sq.clamp_min(0)


def gp_prior_cholesky(states: torch.Tensor, lengthscale: float, variance: float, jitter: float) -> torch.Tensor:
    """The Cholesky factor L (float64) of the GP prior's covariance on the measurement set,
    K = variance * exp(-|s - s'|^2 / (2 lengthscale^2)) + jitter * I. Every output (logit or action
    mean) has an independent zero-mean GP prior with this kernel, so one factor serves them all."""
    s = states.to(torch.float64)
    K = variance * torch.exp(-squared_distances(s, s) / (2 * lengthscale**2))
    K.diagonal().add_(jitter)
    chol, info = torch.linalg.cholesky_ex(K)
    if info.item() != 0:
        raise SystemExit(f"error: the GP prior's covariance on {len(s)} states is not positive definite; raise --gp-jitter")
    return chol


def ssge_score(
    samples: torch.Tensor, points: Optional[torch.Tensor] = None, num_eigs: Optional[int] = None, eig_ratio: float = 0.99
) -> tuple[torch.Tensor, torch.Tensor]:
    """The spectral Stein gradient estimate of grad_x log q(x) (Shi, Sun and Zhu 2018), from
    `samples` [..., N, d] of q, at `points` [..., P, d] (default: the samples themselves).

    RBF kernel k(x, y) = exp(-|x - y|^2 / (2 h^2)), h the median distance between distinct samples.
    Of the eigenpairs (lambda_j, u_j) of the N x N Gram matrix, the largest are kept: `num_eigs` of
    them, or else the fewest whose eigenvalues reach `eig_ratio` of the sum. The Nystrom extension
    psi_j(x) = sqrt(N) / lambda_j sum_n k(x, x_n) u_nj approximates the kernel's eigenfunctions, and
    grad log q(x) ~ sum_j beta_j psi_j(x) with beta_j = -(1/N) sum_n grad psi_j(x_n). Batched over the
    leading dimensions. Returns the estimate [..., P, d] and the number of eigenpairs kept [...]."""
    n = samples.shape[-2]
    sq = squared_distances(samples, samples)
    i, j = torch.triu_indices(n, n, 1, device=samples.device)  # each pair of distinct samples once
    # All draws equal (zero spread) give h = 0; the floor makes that a zero score rather than NaN.
    h2 = sq[..., i, j].median(-1).values.clamp_min(1e-30)[..., None, None]
    gram = sq.div_(-2 * h2).exp_()  # in place: sq is not read again

    def num_kept_of(eigvals):  # all eigenvalues, ascending [..., N]: how many of the largest are kept [...]
        if num_eigs is not None:
            return torch.full(eigvals.shape[:-1], min(num_eigs, n))
        descending = eigvals.flip(-1)
        reached = descending.cumsum(-1) / descending.sum(-1, keepdim=True) >= eig_ratio
        return (~reached).sum(-1).add(1).clamp(max=n)

    # eigh's m largest eigenpairs, ascending, m the most any matrix keeps; the others' eigenvectors are not computed
    eigvals, eigvecs, num_kept = kernels.largest_eigh(gram, num_kept_of)
    m = eigvals.shape[-1]
    kept = torch.arange(m - 1, -1, -1, device=samples.device) < num_kept[..., None]  # rank from the top
    inv_eigvals = torch.where(kept, 1 / eigvals, torch.zeros_like(eigvals))
    if points is None:  # at the samples gram @ u_j = lambda_j u_j, so psi_j(x_n) = sqrt(N) u_nj (beta_j = 0 if not kept)
        psi = math.sqrt(n) * eigvecs
    else:
        cross = torch.exp(-squared_distances(points, samples) / (2 * h2))
        psi = math.sqrt(n) * (cross @ eigvecs) * inv_eigvals[..., None, :]
    # mean over n of grad_{x_n} k(x_n, x_m) = sum_n k(x_n, x_m) (x_m - x_n) / (N h^2), for each m
    mean_grad_gram = (gram.sum(-2)[..., :, None] * samples - gram @ samples) / (n * h2)
    beta = -math.sqrt(n) * (eigvecs.mT @ mean_grad_gram) * inv_eigvals[..., :, None]
    return psi @ beta, num_kept


def functional_kl_surrogate(
    f: torch.Tensor, prior_chol: torch.Tensor, num_eigs: Optional[int], eig_ratio: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """A surrogate whose gradient is that of KL[q(f(S)) || p0(f(S))], the functional KL of paper eq. 4
    on a measurement set S (grid functional KL, Ma and Hernandez-Lobato 2021). For reparameterised
    draws f_i(S), `f` [out, N, |S|]: mean_i sum stopgrad(s_q(f_i) - s_p(f_i)) . f_i, with the score
    s_q of q(f(S)) estimated by SSGE from the draws and the GP prior's score s_p(f) = -K^-1 f
    analytic, both per output dimension and in float64 (the score-function part of the gradient,
    E_q[grad log q], is zero). Its value is not the KL. Returns it and the mean number of eigenpairs kept."""
    with torch.no_grad():
        f64 = f.detach().to(torch.float64)
        score_q, num_kept = ssge_score(f64, num_eigs=num_eigs, eig_ratio=eig_ratio)
        out, n, m = f64.shape
        k_inv_f = torch.cholesky_solve(f64.reshape(out * n, m).T, prior_chol).T.reshape(out, n, m)
        score_gap = (score_q + k_inv_f).to(f.dtype)  # s_q - s_p
    return (score_gap * f).sum((0, 2)).mean(), num_kept.float().mean()


def gaussian_kl_diagnostic(f: torch.Tensor, prior_chol: torch.Tensor, jitter: float, shrinkage: float = 0.5) -> float:
    """What is logged in place of the functional KL, which SSGE does not estimate: the KL from a
    Gaussian fitted to the draws on S to the GP prior's marginal there, KL[N(m, C) || N(0, K)] in
    closed form, summed over output dimensions. For draws `f` [out, N, |S|], m is their mean and C
    their sample covariance shrunk towards the prior's, (1 - shrinkage) C + shrinkage (tr C / tr K) K
    + jitter I, since N < |S| leaves the sample covariance singular (a white shrinkage target would
    be dominated by the near-singular K^-1 of nearby states); K = L L^T from `prior_chol`."""
    f64 = f.detach().to(torch.float64)
    n, m = f64.shape[1], f64.shape[2]
    mean = f64.mean(1)
    centred = f64 - mean[:, None, :]
    cov = centred.mT @ centred / (n - 1)
    prior_cov = prior_chol @ prior_chol.T
    scale = cov.diagonal(dim1=-2, dim2=-1).sum(-1) / prior_cov.trace()
    cov = (1 - shrinkage) * cov + shrinkage * scale[:, None, None] * prior_cov
    cov.diagonal(dim1=-2, dim2=-1).add_(jitter)
    trace = torch.cholesky_solve(cov, prior_chol).diagonal(dim1=-2, dim2=-1).sum(-1)
    mahalanobis = (mean * torch.cholesky_solve(mean.T, prior_chol).T).sum(-1)
    logdet_prior = 2 * prior_chol.diagonal().log().sum()
    logdet_q = 2 * torch.linalg.cholesky(cov).diagonal(dim1=-2, dim2=-1).log().sum(-1)
    return (0.5 * (trace + mahalanobis - m + logdet_prior - logdet_q)).sum().item()


# The flags ppo_loss reads, and no other: main gives it only these (fwvpo_utils.flags.only).
LOSS_FLAGS = (
    "advantage norm_adv clip_coef clip_vloss ent_coef vf_coef "
    "gp_jitter gp_lengthscale gp_variance kl_coef kl_function_samples num_function_samples ratio ssge_eig_ratio ssge_num_eigs"
).split()


def ppo_loss(agent, obs, actions, logprobs, advantages, returns, values, args, measurement_obs=None, old_agent=None):
    """The clipped PPO loss (Schulman et al. 2017, eq. 7; `args`: LOSS_FLAGS' values) averaged over `num_function_samples`
    reparameterised weight draws (paper eq. 18), the ratio of draw i being varpi(a|s; theta_i) /
    pi_old(a|s) (`--ratio mixture`, `logprobs`; None under paired) or / varpi(a|s; theta_old,i), theta_old,i drawn from
    `old_agent` with theta_i's noise (`--ratio paired`), with clipped value loss, entropy bonus and the functional KL to the GP prior on the
    measurement set `measurement_obs` (used when kl_coef > 0), on one minibatch of normalised
    observations. Returns the loss, its logged terms and statistics."""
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
    # the parts of the loss that act on the actor, each as it enters the loss, for the gradient norms
    stats = dict(old_approx_kl=old_approx_kl, approx_kl=approx_kl, clipfrac=clipfrac)
    stats["parts"] = dict(surrogate=pg_loss - args.ent_coef * entropy_loss)
    if args.kl_coef > 0:
        # its own, larger draw count: SSGE's score magnitude on |S| points needs many draws
        f = agent.actor(measurement_obs, args.kl_function_samples)
        prior_chol = gp_prior_cholesky(measurement_obs, args.gp_lengthscale, args.gp_variance, args.gp_jitter)
        surrogate, stats["ssge_num_eigs"] = functional_kl_surrogate(
            f.permute(2, 0, 1), prior_chol, args.ssge_num_eigs, args.ssge_eig_ratio
        )
        stats["parts"]["functional_kl"] = args.kl_coef * surrogate
        loss = loss + stats["parts"]["functional_kl"]
    return loss, terms, stats


# Flags, models, evaluation ------------------------------------------------------------------------
def model_head(a: dict) -> dict:
    """The Agent's base-dependent construction arguments from a model's (or this run's) args."""
    return {name: bool(a[name]) for name in ("orthogonal_init", "tanh_mean", "fixed_action_std")}


def resolve_args(args: Args) -> Args:
    """PRESETS' values for --base and the env's family where no flag gives one, every shared flag checked
    (fwvpo_utils.flags), then this script's own flags."""
    args = flags.resolve_args(args, SCRIPT, PRESETS)
    if not 1 <= args.bnn_layers <= 3:
        raise SystemExit(f"error: --bnn-layers must be 1, 2 or 3, got {args.bnn_layers}")
    positive = "positive and finite"
    # sigma_init is a fraction of the prior's scale: past 10 the network is noise
    rules = dict(num_function_samples="[1, 1000]", sigma_init="(0, 10]", learning_rate_sigma=positive)
    rules.update(dict.fromkeys(("gp_lengthscale", "gp_variance", "gp_jitter"), positive))
    flags.check(args, dict(rules, kl_coef=">= 0 and finite", measurement_geom_p="(0, 1]", ssge_eig_ratio="(0, 1]"))
    if args.kl_function_samples > 10_000:
        raise SystemExit(f"error: --kl-function-samples must be at most 10000, got {args.kl_function_samples}")
    if args.kl_coef > 0 and args.kl_function_samples < 2:
        raise SystemExit("error: the functional KL's score estimate needs --kl-function-samples >= 2")
    if args.ssge_num_eigs is not None and not 1 <= args.ssge_num_eigs <= args.kl_function_samples:
        raise SystemExit(
            f"error: --ssge-num-eigs must be between 1 and --kl-function-samples ({args.kl_function_samples}), "
            f"got {args.ssge_num_eigs}"
        )
    batch_size = args.num_envs * args.num_steps
    if not 1 <= args.measurement_min <= args.measurement_max <= batch_size:
        raise SystemExit(
            f"error: need 1 <= --measurement-min <= --measurement-max <= the batch size ({batch_size}), "
            f"got {args.measurement_min} and {args.measurement_max}"
        )
    flags.check_gp_flags(args)
    return args


def make_agent(obs_dim: int, action_space, a: dict) -> Agent:
    """The agent a run's (or a model file's) flags make."""
    return Agent(obs_dim, action_space, a["norm_obs"], a["bnn_layers"], a["sigma_init"], **model_head(a))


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

    loss_args = flags.only(args, LOSS_FLAGS)
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    T, E = args.num_steps, args.num_envs
    obs = torch.zeros((T, E, obs_dim), device=device)
    actions = torch.zeros((T, E) + envs.single_action_space.shape, device=device)
    # What the env returns stays in numpy until the rollout ends: one conversion, not one a step.
    rewards, terminations, truncations = (np.zeros((T, E), dtype=np.float32) for _ in range(3))
    final_values = torch.zeros((T, E), device=device)
    values = torch.zeros((T, E), device=device)

    # What a checkpoint holds of the run, by key; --resume puts it back.
    state = dict(agent=agent, optimizer=optimizer)
    next_obs_raw = torch.tensor(envs.reset(seed=args.seed)[0], device=device)
    global_step, first_iteration, next_obs_raw = run.begin(state, envs, next_obs_raw)
    with run.stopping(agent, envs):
        for iteration in range(first_iteration, num_iterations + 1):
            if args.anneal_lr:
                frac = 1.0 - (iteration - 1.0) / num_iterations
                for group, lr in zip(optimizer.param_groups, base_lrs):
                    group["lr"] = frac * lr
            if args.fixed_action_std:
                agent.action_std.fill_(action_std_at(global_step))

            # Rollout
            final_values.zero_()  # only a truncated step sets its own below
            acting = agent.acting_weights()  # the weights stay as they are until the update
            for step in range(T):
                run.check_stop(global_step)
                global_step += E
                agent.obs_normalizer.update(next_obs_raw)
                next_obs = agent.obs_normalizer(next_obs_raw)
                obs[step] = next_obs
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
            old_agent = copy.deepcopy(agent) if args.ratio == "paired" else None
            b_advantages, b_returns, b_values = advantages.reshape(-1), returns.reshape(-1), values.reshape(-1)
            batch = (b_obs, b_actions, b_logprobs, b_advantages, b_returns, b_values)
            b_inds = np.arange(batch_size)
            clipfracs, num_eigs = [], []
            for epoch in range(args.update_epochs):
                np.random.shuffle(b_inds)
                for start in range(0, batch_size, minibatch_size):
                    mb = b_inds[start : start + minibatch_size]
                    sizes = (args.measurement_min, args.measurement_max, args.measurement_geom_p)
                    measurement_obs = b_obs[draw_measurement_set(batch_size, *sizes)] if args.kl_coef > 0 else None
                    minibatch = [x if x is None else x[mb] for x in batch]
                    loss, terms, stats = ppo_loss(agent, *minibatch, loss_args, measurement_obs, old_agent)
                    # Once per update, on its last minibatch (q has moved from q_old by then): which term
                    # acts on q, and how hard. With --target-kl any epoch may be the last, so each epoch's is.
                    last_minibatch = start + minibatch_size >= batch_size
                    if last_minibatch and (epoch == args.update_epochs - 1 or args.target_kl is not None):
                        grad_norms = actor_grad_norms(agent, stats["parts"])
                    # The functional KL's surrogate is in the loss only: its value is not logged as a term.
                    run.check_losses(dict(terms, loss=loss), global_step)
                    clipfracs.append(stats["clipfrac"].item())
                    if args.kl_coef > 0:
                        num_eigs.append(stats["ssge_num_eigs"].item())
                    optimizer.zero_grad()
                    loss.backward()
                    if args.max_grad_norm > 0:
                        nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                    optimizer.step()
                if args.target_kl is not None and stats["approx_kl"] > args.target_kl:
                    break

            charts = {**grad_norms, **posterior_diagnostics(agent, b_obs, args.num_function_samples)}
            with torch.no_grad():
                # A fixed-size set keeps the diagnostic comparable across iterations; 100 draws fit its Gaussian.
                diag_obs = b_obs[np.random.choice(batch_size, args.measurement_max, replace=False)]
                diag_chol = gp_prior_cholesky(diag_obs, args.gp_lengthscale, args.gp_variance, args.gp_jitter)
                diag_f = agent.actor(diag_obs, 100).permute(2, 0, 1)
                charts["losses/gaussian_kl_diagnostic"] = gaussian_kl_diagnostic(diag_f, diag_chol, args.gp_jitter)
            if num_eigs:
                charts["charts/ssge_num_eigs"] = np.mean(num_eigs)
            if args.fixed_action_std:
                charts["charts/action_std"] = agent.action_std[0, 0].item()
            run.log_update(global_step, optimizer, terms, stats, clipfracs, b_values, b_returns, charts)
            run.iteration_done(iteration, state, envs, global_step, next_obs_raw)

    run.finish(agent, global_step, envs, evaluate)
    return agent


if __name__ == "__main__":
    cli(main, Args, PRESETS)
