"""Written-out equivalents of torch calls on a rollout's one-observation steps, where nn.Module's per-call
dispatch and torch's argument checks cost as much as the arithmetic (docs/implementation.md has the
measurement): each gives the same numbers as the call it stands for, as tests/test_utils.py checks."""

import math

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


def draw_categorical(probs: torch.Tensor) -> torch.Tensor:
    """`torch.multinomial(probs, 1, True)`, one category a row [B, 1]: the same draw from the same random stream, by
    torch's own path for one draw (argmax of p / q, q ~ Exp(1)), without its checks that each row is finite,
    non-negative and sums above 0 (a softmax's always is), which cost a rollout step more than the draw."""
    return (probs / torch.empty_like(probs).exponential_(1)).argmax(-1, keepdim=True)


class NormalBuffers:
    """Standard normals for tensors of fixed `shapes`, drawn anew in place at each `draw()`: at each, what
    `[torch.randn(shape) for shape in shapes]` would give from the same random stream, without making the tensors
    at every rollout step. On the CPU torch fills a float32 draw of 16 or more with uniforms, then turns each 16 of
    them into normals (the last 16 drawn again where the size is no multiple of 16): draws of such sizes in turn are
    one draw of their total, up to and including the first whose size is no multiple of 16, so such a run of shapes
    is views of one buffer. A draw of fewer than 16 takes another path and has a buffer of its own, as has every
    draw on another device."""

    def __init__(self, shapes: list, device=None):
        sizes, cpu = [math.prod(shape) for shape in shapes], torch.device(device or "cpu").type == "cpu"
        self.buffers, self.tensors, i = [], [], 0
        while i < len(shapes):
            j = i + 1  # shapes i to j - 1 share a buffer: each but the last a multiple of 16, none after i under 16
            while cpu and j < len(shapes) and sizes[j - 1] % 16 == 0 and sizes[j] >= 16:
                j += 1
            self.buffers.append(torch.empty(sum(sizes[i:j]), device=device))
            self.tensors += [piece.view(shape) for piece, shape in zip(self.buffers[-1].split(sizes[i:j]), shapes[i:j])]
            i = j

    def draw(self) -> list:
        for buffer in self.buffers:
            buffer.normal_()
        return self.tensors
