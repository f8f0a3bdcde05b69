"""What a Bayesian actor's updates do to its posterior q, logged every iteration by the four Bayesian scripts:
sigma's level, spread and change since the run began, the spread of the functions, and how hard each term of
the loss pulls on q. Each takes a script's BNNActor (its `bayesian_layers`, each layer's `mu_sigma`, `rho`s
and `rho_init`) or its Agent (`actor`, `actor_parameters`)."""

import math

import torch
import torch.nn.functional as F


def function_spread(agent, obs, num_draws: int) -> float:
    """What the BNN is uncertain about: the std across function draws of the logits or action means,
    averaged over states and outputs."""
    return agent.actor(obs, num_draws).std(0).mean().item()


def mean_weight_sigma(actor) -> float:
    """The mean sigma over all Bayesian weights and biases."""
    return torch.cat([sigma.flatten() for layer in actor.bayesian_layers() for _, sigma in layer.mu_sigma()]).mean().item()


def log_sigma_std(actor) -> float:
    """How far the posterior has learned which weights matter: the std of log sigma across the weights
    and biases of each Bayesian layer about that layer's mean, pooled over layers. Zero at the start
    (every sigma of a layer starts equal), growing as the sigmas of a layer come to differ."""
    centred = []
    for layer in actor.bayesian_layers():
        log_sigma = torch.cat([sigma.flatten() for _, sigma in layer.mu_sigma()]).log()
        centred.append(log_sigma - log_sigma.mean())
    return torch.cat(centred).square().mean().sqrt().item()


def sigma_change(actor) -> tuple:
    """How far the posterior's sigma has moved from its initial value: per Bayesian layer, the mean of
    |sigma / sigma_0 - 1| over its weights and biases; returns the mean and the std of that over the
    layers. Exactly 0 while sigma is frozen (--learning-rate-sigma 0): sigma_0 is computed as the layer's
    sigma was, by the same op on a tensor of the same shape."""
    changes = []
    for layer in actor.bayesian_layers():
        rhos = (layer.weight_rho, layer.bias_rho)
        ratios = [F.softplus(rho) / F.softplus(torch.full_like(rho, layer.rho_init)) - 1 for rho in rhos]
        changes.append(torch.cat([r.flatten() for r in ratios]).abs().mean())
    changes = torch.stack(changes)
    return changes.mean().item(), changes.std(correction=0).item()


def posterior_diagnostics(agent, obs, num_draws: int) -> dict:
    """What the updates do to q, by tag: sigma's mean, its spread and its change since the run began, and the
    spread of the functions at the rollout's states."""
    with torch.no_grad():
        change, change_spread = sigma_change(agent.actor)
        return {
            "charts/mean_weight_sigma": mean_weight_sigma(agent.actor),
            "charts/log_sigma_std": log_sigma_std(agent.actor),
            "charts/sigma_change": change,
            "charts/sigma_change_spread": change_spread,
            # a spread needs two draws, whatever --num-function-samples is
            "charts/function_spread": function_spread(agent, obs, max(2, num_draws)),
        }


def actor_grad_norms(agent, parts: dict) -> dict:
    """For each named part of the loss (the surrogate, each coefficient-weighted regulariser), the norm
    of its gradient on all the actor's parameters, `grad_norm/<part>`, and on the rhos alone,
    `grad_norm_sigma/<part>`: whether, and how hard, each term acts on q. `grad_share/<part>` is a
    regulariser's norm over the surrogate's: below a few per cent the term hardly moves q."""
    params, sigmas = agent.actor_parameters(), {id(p) for p in agent.actor.sigma_parameters()}
    norms = {}
    for name, part in parts.items():
        if not part.requires_grad:
            norms[f"grad_norm/{name}"] = norms[f"grad_norm_sigma/{name}"] = 0.0
            continue
        grads = torch.autograd.grad(part, params, retain_graph=True, allow_unused=True)
        squares = [(g.square().sum().item(), id(p) in sigmas) for p, g in zip(params, grads) if g is not None]
        norms[f"grad_norm/{name}"] = math.sqrt(sum(s for s, _ in squares))
        norms[f"grad_norm_sigma/{name}"] = math.sqrt(sum(s for s, is_sigma in squares if is_sigma))
    surrogate = norms["grad_norm/surrogate"]
    for name in parts:
        if name != "surrogate":
            term = norms[f"grad_norm/{name}"]
            norms[f"grad_share/{name}"] = 0.0 if term == 0 else term / surrogate if surrogate > 0 else math.inf
    return norms
