"""The paper's observation noise (Section 5.3) and env variants (Section 5.4), a guard on observations, and the
normaliser of observations that a model carries."""

from typing import Optional

import gymnasium as gym
import numpy as np
import torch
import torch.nn as nn
from gymnasium.envs.classic_control.cartpole import CartPoleEnv

from fwvpo_utils.flags import env_family


class GaussianObsNoise(gym.ObservationWrapper):
    """Adds N(0, diag(var)) to every observation the agent sees (paper appendix G.2)."""

    def __init__(self, env: gym.Env, var: np.ndarray, seed: int):
        super().__init__(env)
        self.std = np.sqrt(var).astype(np.float32)
        self.rng = np.random.default_rng(seed)

    def observation(self, obs):
        return (obs + self.std * self.rng.standard_normal(obs.shape)).astype(np.float32)


class FiniteObservations(gym.Wrapper):
    """Refuses a NaN or infinite observation where the env makes it, with a one-line error naming the env
    and the step: past this point it would poison the observation statistics and the networks."""

    def __init__(self, env: gym.Env):
        super().__init__(env)
        self.steps = 0

    def check(self, obs):
        if not np.all(np.isfinite(obs)):
            raise SystemExit(
                f"error: {self.env.spec.id if self.env.spec else self.env} returned a non-finite observation at its step {self.steps}: {obs}"
            )
        return obs

    def reset(self, **kwargs):
        obs, info = self.env.reset(**kwargs)
        return self.check(obs), info

    def step(self, action):
        self.steps += 1
        obs, reward, terminated, truncated, info = self.env.step(action)
        return self.check(obs), reward, terminated, truncated, info


class CartPoleVariant(CartPoleEnv):
    """CartPole whose step() uses theta_dot**4 where the original has theta_dot**2, and gravity
    9.8 + x (paper appendix G.3). Everything else is gymnasium's CartPoleEnv.step."""

    def __init__(self, gravity_offset: float, **kwargs):
        super().__init__(**kwargs)
        self.gravity = 9.8 + gravity_offset

    def step(self, action):
        assert self.action_space.contains(action), f"{action!r} ({type(action)}) invalid"
        assert self.state is not None, "Call reset before using step method."
        x, x_dot, theta, theta_dot = self.state
        force = self.force_mag if action == 1 else -self.force_mag
        costheta = np.cos(theta)
        sintheta = np.sin(theta)
        temp = (force + self.polemass_length * theta_dot**4 * sintheta) / self.total_mass
        thetaacc = (self.gravity * sintheta - costheta * temp) / (
            self.length * (4.0 / 3.0 - self.masspole * np.square(costheta) / self.total_mass)
        )
        xacc = temp - self.polemass_length * thetaacc * costheta / self.total_mass
        if self.kinematics_integrator == "euler":
            x = x + self.tau * x_dot
            x_dot = x_dot + self.tau * xacc
            theta = theta + self.tau * theta_dot
            theta_dot = theta_dot + self.tau * thetaacc
        else:
            x_dot = x_dot + self.tau * xacc
            x = x + self.tau * x_dot
            theta_dot = theta_dot + self.tau * thetaacc
            theta = theta + self.tau * theta_dot
        self.state = np.array((x, x_dot, theta, theta_dot), dtype=np.float64)
        terminated = bool(
            x < -self.x_threshold
            or x > self.x_threshold
            or theta < -self.theta_threshold_radians
            or theta > self.theta_threshold_radians
        )
        if not terminated:
            reward = 1.0
        elif self.steps_beyond_terminated is None:
            self.steps_beyond_terminated = 0
            reward = 1.0
        else:
            self.steps_beyond_terminated += 1
            reward = 0.0
        if self.render_mode == "human":
            self.render()
        return np.array(self.state, dtype=np.float32), reward, terminated, False, {}


# The paper's environment variants (appendix G.3): a name and the env's constructor arguments.
VARIANTS = {
    "CartPole": [(f"theta_dot^4, gravity 9.8+{x}", dict(gravity_offset=x)) for x in (5, 10, 15, 20, 25)],
    "Hopper": [(f"ctrl_cost_weight={x}", dict(ctrl_cost_weight=x)) for x in (1e-3, 1e-2, 0.1, 0.0)],
    "Humanoid": [
        (f"forward_reward_weight={x}, ctrl_cost_weight={y}", dict(forward_reward_weight=x, ctrl_cost_weight=y))
        for x, y in zip((3.25, 5.25, 7.25, 9.25), (0.01, 0.001, 0.001, 0.001))
    ],
    "Walker2d": [
        (f"healthy_reward={x}, ctrl_cost_weight={y}", dict(healthy_reward=x, ctrl_cost_weight=y))
        for x, y in zip((1.0, 2.0, 3.0, 4.0), (1e-3, 1e-2, 1e-1, 0.05))
    ],
    "HalfCheetah": [(f"ctrl_cost_weight={x}", dict(ctrl_cost_weight=x)) for x in (0.1, 0.15, 0.01, 0.2)],
}


def make_base_env(env_id: str, variant: Optional[dict] = None, render_mode: Optional[str] = None) -> gym.Env:
    """The env itself, or one of its paper variants."""
    if variant is not None and env_family(env_id) == "CartPole":
        spec = gym.spec(env_id)
        env = CartPoleVariant(render_mode=render_mode, **variant)
        return gym.wrappers.TimeLimit(env, spec.max_episode_steps)
    return gym.make(env_id, render_mode=render_mode, **(variant or {}))


class ObsNormalizer(nn.Module):
    """Running mean and variance of observations (as gymnasium's NormalizeObservation), kept in the
    model so that a saved policy carries its statistics and evaluates with them frozen."""

    def __init__(self, obs_dim: int, enabled: bool, clip: float = 10.0, eps: float = 1e-8):
        super().__init__()
        self.enabled, self.clip, self.eps = enabled, clip, eps
        self.register_buffer("mean", torch.zeros(obs_dim, dtype=torch.float64))
        self.register_buffer("var", torch.ones(obs_dim, dtype=torch.float64))
        self.register_buffer("count", torch.tensor(1e-4, dtype=torch.float64))

    def update(self, x: torch.Tensor):
        """Chan et al.'s parallel update of the running moments with a batch of observations."""
        if not self.enabled:
            return
        x = x.to(torch.float64)
        count, n = self.count.item(), x.shape[0]
        total = count + n
        # One env's batch is one row: its mean is the row and its variance exactly 0, so the two reductions
        # are skipped for the same numbers
        delta = (x[0] if n == 1 else x.mean(0)) - self.mean
        self.mean.add_(delta, alpha=n / total)
        self.var.mul_(count / total)
        if n > 1:
            self.var.add_(x.var(0, unbiased=False), alpha=n / total)
        self.var.add_(delta.square(), alpha=count * n / total**2)
        self.count.fill_(total)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if not self.enabled:
            return x.to(torch.float32)  # MuJoCo's observations are float64
        x = (x - self.mean) / torch.sqrt(self.var + self.eps)
        return torch.clamp(x, -self.clip, self.clip).to(torch.float32)
