"""Faster equivalents of the torch ops a Bayesian actor's update spends its time in, on this project's
shapes (docs/benchmarks.md, "The update's kernels", has the measurements). Each computes what the op it names
computes, to float32 rounding, values and gradients (tests/test_kernels.py checks both against the
plain op); none changes what the algorithm does. The scripts call them where they would call the op.
"""

import ctypes
import ctypes.util

import torch
import torch.nn as nn

# Below this many elements (a rollout step's one observation) the plain op is faster: its one
# dispatch costs less than the few ops the kernel makes.
SMALL = 4096
# An output this narrow (a BNN's last layer: 2 logits, 3 action means) is computed transposed.
NARROW = 8


class _Tanh(torch.autograd.Function):
    """tanh with its output saved for the backward, d tanh(x)/dx = 1 - tanh(x)^2, as torch's own."""

    @staticmethod
    def forward(ctx, x):
        y = torch.sigmoid_(x * 2).mul_(2).sub_(1)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad):
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


def tanh(x: torch.Tensor) -> torch.Tensor:
    """`torch.tanh(x)`, computed as 2 sigmoid(2x) - 1. ATen's vectorised tanh costs several times its
    sigmoid on this CPU (AVX2), and the actor's hidden layers take a tanh of every draw's every row;
    the two agree to within ~2e-7 (absolute, tanh's range is [-1, 1]), and the backward is torch's."""
    if x.numel() < SMALL:
        return torch.tanh(x)
    if not (torch.is_grad_enabled() and x.requires_grad):
        return torch.sigmoid_(x * 2).mul_(2).sub_(1)
    return _Tanh.apply(x)


class Tanh(nn.Module):
    """`nn.Tanh()` by `tanh` above, for an nn.Sequential (the value network)."""

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return tanh(x)


def log_softmax(x: torch.Tensor) -> torch.Tensor:
    """`x.log_softmax(-1)`: normalised logits, log p = x - logsumexp(x). Over a last dimension of a
    few actions (CartPole's 2), ATen's reductions run one row at a time; over the transposed layout,
    [.., actions, rows], they run along the rows, vectorised (~4x on [10, 2000, 2], values and
    gradient)."""
    if x.shape[-1] > NARROW or x.numel() < SMALL:
        return x.log_softmax(-1)
    return x.mT.contiguous().log_softmax(-2).mT.contiguous()


class _NarrowBaddbmm(torch.autograd.Function):
    """bias + x @ weight for a narrow weight [N, in, out], every product taken in its fast orientation:
    the forward as (weight^T x^T)^T, the weight's gradient as (g^T x)^T, the input's as g weight^T,
    each output contiguous, so that what follows (tanh's backward) reads it in order."""

    @staticmethod
    def forward(ctx, bias, x, weight):
        ctx.save_for_backward(x, weight)
        return torch.baddbmm(bias.mT, weight.mT, x.mT).mT.contiguous()

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        grad = grad.contiguous()
        grad_bias = grad.sum(1, keepdim=True) if ctx.needs_input_grad[0] else None
        grad_x = torch.bmm(grad, weight.mT) if ctx.needs_input_grad[1] else None
        grad_weight = torch.bmm(grad.mT, x).mT.contiguous() if ctx.needs_input_grad[2] else None
        return grad_bias, grad_x, grad_weight


def baddbmm(bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """`torch.baddbmm(bias, x, weight)`: bias [N, 1, out] + x [N, B, in] @ weight [N, in, out]. For an
    output of at most NARROW columns MKL takes the product, and autograd's product for the weight's
    gradient, at a small fraction of its speed on the transposed ones (few rows, B columns); this
    takes each transposed (~2-7x on [10, 2000, 64] -> 2), and returns contiguous tensors as torch
    does (a draw shaped like the output, randn_like, fills it in the same order)."""
    if weight.shape[-1] > NARROW or x.numel() < SMALL:
        return torch.baddbmm(bias, x, weight)
    return _NarrowBaddbmm.apply(bias, x, weight)


class _TanhBaddbmm(torch.autograd.Function):
    """tanh(bias + x @ weight) as 2 sigmoid(2 bias + x @ (2 weight)) - 1: the 2 goes into the bias and weight
    [N, in, out], which scales every product and sum by a power of two, without rounding, and the sigmoid
    runs in place on the product's own output. The backward is tanh's (torch's, from the output), then
    the three products autograd takes for baddbmm."""

    @staticmethod
    def forward(ctx, bias, x, weight):
        y = torch.sigmoid_(torch.baddbmm(bias * 2, x, weight * 2)).mul_(2).sub_(1)
        ctx.save_for_backward(x, weight, y)
        return y

    @staticmethod
    def backward(ctx, grad):
        x, weight, y = ctx.saved_tensors
        grad = torch.ops.aten.tanh_backward(grad, y)
        grad_bias = grad.sum(1, keepdim=True) if ctx.needs_input_grad[0] else None
        grad_x = grad.bmm(weight.mT) if ctx.needs_input_grad[1] else None
        grad_weight = x.mT.bmm(grad) if ctx.needs_input_grad[2] else None
        return grad_bias, grad_x, grad_weight


def tanh_baddbmm(bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """`tanh(baddbmm(bias, x, weight))` (this module's two), a hidden Bayesian layer's output: the same
    numbers, bit for bit, with one pass fewer over the [N, B, out] output, as the pre-activation is never
    doubled apart (its forward ~1.1-1.4x on the updates' shapes, its backward the same ops). Where either
    op would take another path (a narrow output, a rollout step's few elements) it is those two ops."""
    if weight.shape[-1] <= NARROW or x.shape[0] * x.shape[1] * weight.shape[-1] < SMALL:
        return tanh(baddbmm(bias, x, weight))
    if not (torch.is_grad_enabled() and (bias.requires_grad or x.requires_grad or weight.requires_grad)):
        return torch.sigmoid_(torch.baddbmm(bias * 2, x, weight * 2)).mul_(2).sub_(1)
    return _TanhBaddbmm.apply(bias, x, weight)


# glibc's mallopt parameters (malloc.h).
M_TRIM_THRESHOLD, M_MMAP_THRESHOLD = -1, -3


def keep_freed_memory(mmap_threshold: int = 32 << 20, trim_threshold: int = 1 << 30) -> bool:
    """Makes glibc's malloc keep the memory an update frees for the next pass, instead of returning it
    to the kernel and faulting it in again: blocks up to `mmap_threshold` bytes (glibc's most, 32 MiB)
    come from the heap rather than a fresh mmap each, and the heap is trimmed only past
    `trim_threshold` free bytes at its top. An update allocates and frees the same few-MiB tensors
    at every pass, and by default each is a fresh mmap whose pages fault in on first touch, up to ~15 %
    of an epoch. Returns whether glibc took both (False where the C library is not glibc)."""
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name)
        mallopt = libc.mallopt
    except (OSError, AttributeError, TypeError):
        return False
    return bool(mallopt(M_MMAP_THRESHOLD, mmap_threshold)) and bool(mallopt(M_TRIM_THRESHOLD, trim_threshold))
