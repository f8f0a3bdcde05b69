"""Proximal Policy Optimization (clipped), discrete and continuous actions.

The base every other script in this project copies: `diff ppo.py <script>.py` shows that
script's algorithm and nothing else.

    python ppo.py --env-id CartPole-v1
    python ppo.py --env-id Hopper-v4 --save-model --eval-variants
    python ppo.py --env-id Hopper-v4 --load-model runs/<run>/ppo.model --eval-variants
"""

import math
from dataclasses import asdict, dataclass
from typing import Literal, Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
import torch.optim as optim
from torch.distributions.categorical import Categorical
from torch.distributions.normal import Normal

from fwvpo_utils import flags
from fwvpo_utils.envs import FiniteObservations, GaussianObsNoise, ObsNormalizer, make_base_env
from fwvpo_utils.fastpath import draw_categorical, draw_normal, linear_layers, mlp_forward
from fwvpo_utils.flags import obs_noise_variances
from fwvpo_utils.runs import RunArgs, cli, episode_returns, start_run

SCRIPT = "ppo"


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
MUJOCO = dict(total_timesteps=1_000_000, num_steps=10240, learning_rate_critic=3e-4, update_epochs=10)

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


class Agent(nn.Module):
    def __init__(self, obs_dim, action_space, norm_obs, *, orthogonal_init=True, tanh_mean=False, fixed_action_std=False):
        super().__init__()
        self.continuous = isinstance(action_space, gym.spaces.Box)
        act_dim = action_space.shape[0] if self.continuous else action_space.n
        self.obs_normalizer = ObsNormalizer(obs_dim, norm_obs)
        self.critic = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64), orthogonal=orthogonal_init),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64), orthogonal=orthogonal_init),
            nn.Tanh(),
            layer_init(nn.Linear(64, 1), std=1.0, orthogonal=orthogonal_init),
        )
        self.actor = nn.Sequential(
            layer_init(nn.Linear(obs_dim, 64), orthogonal=orthogonal_init),
            nn.Tanh(),
            layer_init(nn.Linear(64, 64), orthogonal=orthogonal_init),
            nn.Tanh(),
            layer_init(nn.Linear(64, act_dim), std=0.01, orthogonal=orthogonal_init),
        )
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

    def distribution(self, x):
        out = self.actor(x)
        if self.continuous:
            mean = torch.tanh(out) if self.tanh_mean else out
            std = self.action_std if self.fixed_action_std else self.actor_logstd.exp()
            return Normal(mean, std.expand_as(mean))
        return Categorical(logits=out)

    @torch.no_grad()
    def acting_weights(self):
        """What `act` reads, taken once a rollout: the actor's and the critic's `linear_layers`."""
        return linear_layers(self.actor), linear_layers(self.critic)

    @torch.no_grad()
    def act(self, x, weights):
        """A rollout step's action, its log-probability and V(s): the numbers `distribution` gives (the same
        draw from the same random stream, torch.distributions' own formulas) without building a
        distribution object, which costs more than the network at every step. `weights`: `acting_weights()`."""
        actor, critic = weights
        out = mlp_forward(actor, x)
        if self.continuous:
            mean = torch.tanh(out) if self.tanh_mean else out
            std = (self.action_std if self.fixed_action_std else self.actor_logstd.exp()).expand_as(mean)
            action = draw_normal(mean, std)
            logprob = -((action - mean) ** 2) / (2 * std**2) - std.log() - math.log(math.sqrt(2 * math.pi))
            return action, logprob.sum(-1), mlp_forward(critic, x)
        logits = out - out.logsumexp(-1, keepdim=True)
        action = draw_categorical(logits.softmax(-1)).view(-1)
        return action, logits.gather(-1, action.unsqueeze(-1)).squeeze(-1), mlp_forward(critic, x)

    def get_action_and_value(self, x, action=None):
        dist = self.distribution(x)
        if action is None:
            action = dist.sample()
        if self.continuous:
            return action, dist.log_prob(action).sum(-1), dist.entropy().sum(-1), self.critic(x)
        return action, dist.log_prob(action), dist.entropy(), self.critic(x)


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


# The flags ppo_loss reads, and no other: main gives it only these (fwvpo_utils.flags.only).
LOSS_FLAGS = "advantage norm_adv clip_coef clip_vloss ent_coef vf_coef".split()


def ppo_loss(agent, obs, actions, logprobs, advantages, returns, values, args):
    """The clipped PPO loss (Schulman et al. 2017, eq. 7; `args`: LOSS_FLAGS' values) with clipped value loss and entropy bonus,
    on one minibatch of normalised observations. Returns the loss and its logged terms."""
    _, newlogprob, entropy, newvalue = agent.get_action_and_value(obs, actions)
    newvalue = newvalue.view(-1)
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
    return loss, terms, dict(old_approx_kl=old_approx_kl, approx_kl=approx_kl, clipfrac=clipfrac)


# Flags, models, evaluation ------------------------------------------------------------------------
def model_head(a: dict) -> dict:
    """The Agent's base-dependent construction arguments from a model's (or this run's) args."""
    return {name: bool(a[name]) for name in ("orthogonal_init", "tanh_mean", "fixed_action_std")}


def resolve_args(args: Args) -> Args:
    """PRESETS' values for --base and the env's family where no flag gives one, every shared flag checked
    (fwvpo_utils.flags), then this script's own flags."""
    args = flags.resolve_args(args, SCRIPT, PRESETS)
    return args


def make_agent(obs_dim: int, action_space, a: dict) -> Agent:
    """The agent a run's (or a model file's) flags make."""
    return Agent(obs_dim, action_space, a["norm_obs"], **model_head(a))


def evaluate(agent: Agent, args: Args, episodes: int, device, variant: Optional[dict] = None, seed: int = 0):
    """Episodic returns of the policy, acting as in training, with the observation statistics frozen."""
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
    optimizer = optim.Adam(
        [
            dict(params=agent.actor_parameters(), lr=args.learning_rate_actor),
            dict(params=agent.critic_parameters(), lr=args.learning_rate_critic),
        ],
        eps=args.adam_eps,
        fused=True,
    )
    base_lrs = [args.learning_rate_actor, args.learning_rate_critic]

    loss_args = flags.only(args, LOSS_FLAGS)
    batch_size = args.num_envs * args.num_steps
    minibatch_size = batch_size // args.num_minibatches
    num_iterations = args.total_timesteps // batch_size
    T, E = args.num_steps, args.num_envs
    obs = torch.zeros((T, E, obs_dim), device=device)
    actions = torch.zeros((T, E) + envs.single_action_space.shape, device=device)
    logprobs = torch.zeros((T, E), device=device)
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
                action, logprob, value = agent.act(next_obs, acting)
                values[step] = value.flatten()
                actions[step] = action
                logprobs[step] = logprob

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
            b_obs = obs.reshape((-1, obs_dim))
            b_logprobs = logprobs.reshape(-1)
            b_actions = actions.reshape((-1,) + envs.single_action_space.shape)
            b_advantages, b_returns, b_values = advantages.reshape(-1), returns.reshape(-1), values.reshape(-1)
            b_inds = np.arange(batch_size)
            clipfracs = []
            for epoch in range(args.update_epochs):
                np.random.shuffle(b_inds)
                for start in range(0, batch_size, minibatch_size):
                    mb = b_inds[start : start + minibatch_size]
                    minibatch = [x[mb] for x in (b_obs, b_actions, b_logprobs, b_advantages, b_returns, b_values)]
                    loss, terms, stats = ppo_loss(agent, *minibatch, loss_args)
                    run.check_losses(dict(terms, loss=loss), global_step)
                    clipfracs.append(stats["clipfrac"].item())
                    optimizer.zero_grad()
                    loss.backward()
                    if args.max_grad_norm > 0:
                        nn.utils.clip_grad_norm_(agent.parameters(), args.max_grad_norm)
                    optimizer.step()
                if args.target_kl is not None and stats["approx_kl"] > args.target_kl:
                    break

            charts = {"charts/action_std": agent.action_std[0, 0].item()} if args.fixed_action_std else {}
            run.log_update(global_step, optimizer, terms, stats, clipfracs, b_values, b_returns, charts)
            run.iteration_done(iteration, state, envs, global_step, next_obs_raw)

    run.finish(agent, global_step, envs, evaluate)
    return agent


if __name__ == "__main__":
    cli(main, Args, PRESETS)
