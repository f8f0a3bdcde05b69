"""Figure 1 of the paper: KL[q||p] against W1[q, p] when a Gaussian fits a Gaussian mixture.

The target p(x) is the three-component 2-D mixture of appendix A (eq. 13), the approximation
q(x) = N(mu, 5I) (eq. 14) with only mu learned. From two starts, mu is fitted once by
KL[q||p] (reparameterised Monte Carlo) and once by the 1-Wasserstein distance in its
Kantorovich-Rubinstein dual form (eq. 7) with a gradient-penalised Lipschitz critic, with
the same optimiser, learning rate and number of steps. The paper's claim: KL stops at the
mode nearest its start, W1 ends by the heavy (-10, 20) mode from both starts.

Run:
    python gmm_toy.py
    python gmm_toy.py --start-a 2.0 -3.0 --start-b 25.0 15.0 --steps 800

Writes `figure1.png` and `results.json` to `--output-dir` and prints where each run ended.
"""

import json
import math
import os
import time
from dataclasses import asdict, dataclass
from typing import Tuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch
import torch.nn as nn
import tyro

from fwvpo_utils.runs import pipe_closed_quietly


@dataclass
class Args:
    start_a: Tuple[float, float] = (5.0, 5.0)
    """first initial mean of q (Figure 1a); the default lies in the basin of the (0, 0) mode"""
    start_b: Tuple[float, float] = (15.0, 10.0)
    """second initial mean of q (Figure 1b); the default lies in the basin of the (20, 20) mode"""
    seed: int = 1
    """seed of torch; every run is reseeded with it, so runs do not depend on their order"""
    steps: int = 600
    """optimisation steps of mu, the same for both losses"""
    learning_rate: float = 0.1
    """Adam learning rate of mu, the same for both losses"""
    num_samples: int = 256
    """samples of q and of p drawn at each step"""
    critic_steps: int = 5
    """critic (Lipschitz function) steps before each step of mu (W1 only)"""
    critic_learning_rate: float = 1e-3
    """Adam learning rate of the critic (W1 only)"""
    critic_hidden: int = 128
    """width of the critic's two hidden layers (W1 only)"""
    gp_coef: float = 10.0
    """weight of the WGAN-GP gradient penalty that keeps the critic 1-Lipschitz (W1 only)"""
    output_dir: str = "runs/gmm_toy"
    """folder for figure1.png and results.json"""


# Appendix A, eq. (13): weights, means and per-dimension variances of the target mixture.
WEIGHTS = torch.tensor([0.1, 0.2, 0.7])
MEANS = torch.tensor([[0.0, 0.0], [20.0, 20.0], [-10.0, 20.0]])
VARIANCES = torch.tensor([[2.0, 2.0], [3.0, 3.0], [1.0, 1.5]])
# Eq. (14): q has variance 5 in each dimension; only its mean is learned.
Q_VARIANCE = 5.0


def mixture_log_prob(x: torch.Tensor) -> torch.Tensor:
    """log p(x) of the target mixture, eq. (13), exactly, by a log-sum-exp over components."""
    diff = x[:, None, :] - MEANS[None]
    log_normal = -0.5 * ((diff**2 / VARIANCES).sum(-1) + torch.log(2 * math.pi * VARIANCES).sum(-1))
    return torch.logsumexp(torch.log(WEIGHTS) + log_normal, dim=1)


def sample_mixture(n: int, generator: torch.Generator) -> torch.Tensor:
    """n samples of the target mixture, eq. (13): a component by its weight, then its Gaussian."""
    component = torch.multinomial(WEIGHTS, n, replacement=True, generator=generator)
    noise = torch.randn(n, 2, generator=generator)
    return MEANS[component] + VARIANCES[component].sqrt() * noise


def sample_q(mu: torch.Tensor, n: int, generator: torch.Generator) -> torch.Tensor:
    """Reparameterised samples x = mu + sqrt(5) eps of q = N(mu, 5I), eq. (14)."""
    return mu + math.sqrt(Q_VARIANCE) * torch.randn(n, 2, generator=generator)


def kl_loss(mu: torch.Tensor, num_samples: int, generator: torch.Generator) -> torch.Tensor:
    """KL[q||p] = -H(q) - E_q[log p(x)] (appendix A), the expectation by reparameterised
    Monte Carlo; H(q) is closed form and does not depend on mu."""
    entropy = 0.5 * mu.numel() * (1.0 + math.log(2 * math.pi * Q_VARIANCE))
    return -entropy - mixture_log_prob(sample_q(mu, num_samples, generator)).mean()


def make_critic(hidden: int) -> nn.Module:
    """The Lipschitz function phi of eq. (7): a two-hidden-layer MLP on R^2."""
    return nn.Sequential(nn.Linear(2, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, 1))


def dual_objective(critic: nn.Module, q_samples: torch.Tensor, p_samples: torch.Tensor) -> torch.Tensor:
    """E_q[phi(x)] - E_p[phi(x)], the objective maximised over 1-Lipschitz phi in eq. (7)."""
    return critic(q_samples).mean() - critic(p_samples).mean()


def gradient_penalty(critic: nn.Module, real: torch.Tensor, fake: torch.Tensor, generator: torch.Generator) -> torch.Tensor:
    """WGAN-GP penalty E[(||grad phi(x_hat)|| - 1)^2] on random interpolates x_hat between
    samples of p and q (Gulrajani et al. 2017), which the paper uses to keep phi 1-Lipschitz."""
    t = torch.rand(real.shape[0], 1, generator=generator)
    x_hat = (t * real + (1 - t) * fake).requires_grad_(True)
    (grad,) = torch.autograd.grad(critic(x_hat).sum(), x_hat, create_graph=True)
    return ((grad.norm(dim=1) - 1) ** 2).mean()


def w1_estimate(critic: nn.Module, q_samples: torch.Tensor, p_samples: torch.Tensor, generator: torch.Generator) -> float:
    """W1 by eq. (7) from a gradient-penalised critic, rescaled by the critic's mean gradient
    norm on interpolates. The soft penalty lets phi's slope exceed 1 (by W1 / (2 * gp_coef)
    between two shifted Gaussians), which inflates the raw dual by the same factor."""
    t = torch.rand(q_samples.shape[0], 1, generator=generator)
    x_hat = (t * p_samples + (1 - t) * q_samples).requires_grad_(True)
    (grad,) = torch.autograd.grad(critic(x_hat).sum(), x_hat)
    with torch.no_grad():
        return (dual_objective(critic, q_samples, p_samples) / grad.norm(dim=1).mean()).item()


def critic_step(
    critic: nn.Module,
    optimizer: torch.optim.Optimizer,
    q_samples: torch.Tensor,
    p_samples: torch.Tensor,
    gp_coef: float,
    generator: torch.Generator,
) -> None:
    """One ascent step of eq. (7) over phi, penalised towards 1-Lipschitz."""
    loss = -dual_objective(critic, q_samples, p_samples)
    loss = loss + gp_coef * gradient_penalty(critic, p_samples, q_samples, generator)
    optimizer.zero_grad()
    loss.backward()
    optimizer.step()


def fit_kl(start: Tuple[float, float], args: Args, label: str) -> list:
    """Fits mu by descending the Monte Carlo KL[q||p] (appendix A); returns mu's path."""
    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    mu = torch.tensor(start, requires_grad=True)
    optimizer = torch.optim.Adam([mu], lr=args.learning_rate)
    path = [mu.tolist()]
    for step in range(1, args.steps + 1):
        loss = kl_loss(mu, args.num_samples, generator)
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        path.append(mu.tolist())
        if step % max(1, args.steps // 5) == 0 or step == args.steps:
            print(f"[{label}] step {step:4d}  KL {loss.item():10.3f}  mu ({mu[0]:7.2f}, {mu[1]:7.2f})")
    return path


def fit_w1(start: Tuple[float, float], args: Args, label: str) -> list:
    """Fits mu by descending W1[q, p] in its dual form, eq. (7): the critic takes
    `critic_steps` ascent steps on detached samples, then mu descends E_q[phi(x)] through
    reparameterised samples of q. The critic is warm-started from step to step; returns
    mu's path."""
    torch.manual_seed(args.seed)
    generator = torch.Generator().manual_seed(args.seed)
    mu = torch.tensor(start, requires_grad=True)
    optimizer = torch.optim.Adam([mu], lr=args.learning_rate)
    critic = make_critic(args.critic_hidden)
    critic_optimizer = torch.optim.Adam(critic.parameters(), lr=args.critic_learning_rate)
    path = [mu.tolist()]
    for step in range(1, args.steps + 1):
        for _ in range(args.critic_steps):
            q_samples = sample_q(mu.detach(), args.num_samples, generator)
            p_samples = sample_mixture(args.num_samples, generator)
            critic_step(critic, critic_optimizer, q_samples, p_samples, args.gp_coef, generator)
        # E_p[phi] does not depend on mu; only E_q[phi] carries mu's gradient.
        loss = critic(sample_q(mu, args.num_samples, generator)).mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
        path.append(mu.tolist())
        if step % max(1, args.steps // 5) == 0 or step == args.steps:
            estimate = w1_estimate(critic, q_samples, p_samples, generator)
            print(f"[{label}] step {step:4d}  W1 {estimate:10.3f}  mu ({mu[0]:7.2f}, {mu[1]:7.2f})")
    return path


def nearest_mode(mu) -> Tuple[list, float]:
    """The mixture mean (eq. 13) closest to mu, and its Euclidean distance."""
    distances = torch.linalg.norm(MEANS - torch.as_tensor(mu, dtype=torch.float32), dim=1)
    index = int(distances.argmin())
    return MEANS[index].tolist(), float(distances[index])


def plot(runs: list, path: str) -> None:
    """Figure 1's panels: (a, b) the two starts, (c, d) W1's end from each, (e, f) KL's end
    from each; over contours of log p, q drawn as red contour lines, mu's path as a line."""
    grid = np.linspace(-25.0, 35.0, 300)
    xx, yy = np.meshgrid(grid, grid)
    points = torch.tensor(np.stack([xx.ravel(), yy.ravel()], axis=1), dtype=torch.float32)
    # Far from the modes log p falls quadratically; a floor spends the colours near the modes,
    # where the heavy mode shows as the darkest.
    log_p = mixture_log_prob(points).numpy().reshape(xx.shape).clip(min=-20.0)

    by_key = {(run["loss"], run["start_name"]): run for run in runs}
    panels = [
        ("(a) start A", by_key[("kl", "a")]["start"], None),
        ("(b) start B", by_key[("kl", "b")]["start"], None),
        ("(c) W1 from A", by_key[("w1", "a")]["end"], by_key[("w1", "a")]["path"]),
        ("(d) W1 from B", by_key[("w1", "b")]["end"], by_key[("w1", "b")]["path"]),
        ("(e) KL from A", by_key[("kl", "a")]["end"], by_key[("kl", "a")]["path"]),
        ("(f) KL from B", by_key[("kl", "b")]["end"], by_key[("kl", "b")]["path"]),
    ]
    fig, axes = plt.subplots(2, 3, figsize=(13.5, 8.5), sharex=True, sharey=True)
    # Column-major, so each row reads start -> W1 end -> KL end for one start.
    for ax, (title, mu, trajectory) in zip(axes.T.ravel(), panels):
        ax.contourf(xx, yy, log_p, levels=30, cmap="Blues")
        q_density = np.exp(-((xx - mu[0]) ** 2 + (yy - mu[1]) ** 2) / (2 * Q_VARIANCE))
        ax.contour(xx, yy, q_density, levels=[0.05, 0.25, 0.5, 0.75, 0.95], colors="red", linewidths=1.0)
        if trajectory is not None:
            trajectory = np.asarray(trajectory)
            ax.plot(trajectory[:, 0], trajectory[:, 1], color="black", linewidth=1.2, label="path of mu")
            ax.plot(*trajectory[0], "ko", markersize=4)
        # Adding 0.0 turns a rounded -0.0 into 0.0.
        ax.set_title(f"{title}: mu = ({round(mu[0], 1) + 0.0}, {round(mu[1], 1) + 0.0})")
        ax.set_aspect("equal")
    axes[1, 1].legend(loc="lower right")
    fig.suptitle("N(mu, 5I) fitted to the mixture of eq. (13) by W1[q, p] and by KL[q||p]")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(args: Args) -> list:
    """Runs KL and W1 from both starts, prints the end points, writes the figure and JSON."""
    for name in ("steps", "num_samples", "learning_rate", "critic_steps", "critic_learning_rate", "critic_hidden"):
        if getattr(args, name) <= 0:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if args.gp_coef < 0:
        raise SystemExit(f"error: --gp-coef must be non-negative, got {args.gp_coef}")
    # past these one figure takes hours (its defaults: 600 steps, 256 samples, 5 critic steps, 128 units)
    for name, most in (("steps", 100_000), ("num_samples", 100_000), ("critic_steps", 1000), ("critic_hidden", 4096)):
        if getattr(args, name) > most:
            raise SystemExit(f"error: --{name.replace('_', '-')} {getattr(args, name)} is past any sensible size ({most})")
    torch.set_num_threads(1)
    os.makedirs(args.output_dir, exist_ok=True)

    runs = []
    begin = time.time()
    for loss, fit in (("kl", fit_kl), ("w1", fit_w1)):
        for start_name, start in (("a", args.start_a), ("b", args.start_b)):
            path = fit(start, args, f"{loss} from {start_name}")
            mode, distance = nearest_mode(path[-1])
            runs.append(
                dict(
                    loss=loss,
                    start_name=start_name,
                    start=list(start),
                    end=path[-1],
                    nearest_mode=mode,
                    mode_distance=distance,
                    path=path,
                )
            )

    print(f"\n{'loss':<5}{'start':>18}{'end mu':>20}{'nearest mode':>18}{'distance':>10}")
    for run in runs:
        start, end, mode = run["start"], run["end"], run["nearest_mode"]
        print(
            f"{run['loss']:<5}{f'({start[0]:.1f}, {start[1]:.1f})':>18}{f'({end[0]:.2f}, {end[1]:.2f})':>20}"
            f"{f'({mode[0]:.0f}, {mode[1]:.0f})':>18}{run['mode_distance']:>10.2f}"
        )

    with open(os.path.join(args.output_dir, "results.json"), "w") as f:
        json.dump(dict(args=asdict(args), runs=runs), f, indent=1)
    plot(runs, os.path.join(args.output_dir, "figure1.png"))
    print(f"\nwrote {args.output_dir}/figure1.png and results.json in {time.time() - begin:.1f} s")
    return runs


if __name__ == "__main__":
    with pipe_closed_quietly():
        args = tyro.cli(Args)
    main(args)
