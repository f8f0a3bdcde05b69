"""Written-out equivalents of torch calls on a rollout's one-observation steps, where nn.Module's per-call
dispatch and torch's argument checks cost as much as the arithmetic (docs/implementation.md has the
measurement): each gives the same numbers as the call it stands for, as tests/test_utils.py checks."""

import torch
import torch.nn as nn


@torch.no_grad()
def linear_layers(net: nn.Sequential) -> list:
    """The (bias, transposed weight) of each Linear of a Linear-Tanh-Linear-Tanh-Linear Sequential, for
    `mlp_forward`. A rollout takes them once, as the weights change only at an update: a parameter's
    transpose taken at every step costs more than the product on one observation."""
    return [(layer.bias, layer.weight.t()) for layer in net[::2]]


def mlp_forward(layers: list, x: torch.Tensor) -> torch.Tensor:
    """`net(x)` from `linear_layers(net)`, by the products F.linear makes (addmm with the transposed weight):
    the same numbers without nn.Module's per-call dispatch, which on one observation costs as much as the
    arithmetic."""
    (bias1, weight1), (bias2, weight2), (bias3, weight3) = layers
    x = torch.tanh(torch.addmm(bias1, x, weight1))
    x = torch.tanh(torch.addmm(bias2, x, weight2))
    return torch.addmm(bias3, x, weight3)


def draw_normal(mean: torch.Tensor, std: torch.Tensor) -> torch.Tensor:
    """`torch.normal(mean, std)`: the same draw from the same random stream (standard normals, scaled, then
    shifted, as torch computes it), without its check that std >= 0, which costs a rollout step as much as
    the draw."""
    return torch.randn_like(mean).mul_(std).add_(mean)
