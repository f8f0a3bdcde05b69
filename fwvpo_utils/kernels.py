"""Faster equivalents of the torch ops a Bayesian actor's update spends its time in, on this project's
shapes (docs/benchmarks.md, "The update's kernels", has the measurements). Each computes what the op it names
computes, to float32 rounding, values and gradients (tests/test_kernels.py checks both against the
plain op); none changes what the algorithm does. The scripts call them where they would call the op.
"""

import ctypes
import ctypes.util
import functools
import hashlib
import os
import subprocess
import tempfile
from typing import Optional

import numpy as np
import torch
import torch.nn as nn

# Below this many elements (a rollout step's one observation) the plain op is faster: its one
# dispatch costs less than the few ops the kernel makes.
SMALL = 4096
# An output this narrow (a BNN's last layer: 2 logits, 3 action means) is computed transposed.
NARROW = 8


TANH_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "tanh.c")
BMM64_SOURCE = os.path.join(os.path.dirname(os.path.abspath(__file__)), "bmm64.c")


# tanh.c's vector instructions by torch's CPU capability: 16 floats an instruction (~1.9x AVX2's on this CPU) or
# 8, else x86-64's SSE2 (4); the floats are the same with each (benchmark/cost/tanh_builds.py compares them all).
TANH_ISA = {"AVX512": ["-mavx512f", "-mprefer-vector-width=512"], "AVX2": ["-mavx2"], "DEFAULT": []}


def tanh_flags() -> list:
    """The C compiler's flags for tanh.c: no fused multiply-adds, so that each step rounds once as written."""
    flags = ["-O3", "-ffp-contract=off", "-fno-trapping-math", "-fPIC", "-shared"]
    return flags + TANH_ISA.get(torch.backends.cpu.get_cpu_capability(), [])


def cached_library(source: str, flags: list) -> str:
    """The shared library of the C file `source` built with `flags` by the C compiler (`$CC`, else `cc`), once a
    machine, into `$XDG_CACHE_HOME/fwvpo` (else ~/.cache/fwvpo), under a name that hashes the source and the
    flags, by an atomic rename (runs started together do not race). Raises OSError or SubprocessError where it
    cannot be built (no compiler)."""
    compiler = os.environ.get("CC") or "cc"
    with open(source, "rb") as f:
        key = hashlib.sha256(f.read() + " ".join([compiler, *flags]).encode()).hexdigest()[:16]
    folder = os.path.join(os.environ.get("XDG_CACHE_HOME") or os.path.expanduser("~/.cache"), "fwvpo")
    name = os.path.splitext(os.path.basename(source))[0]
    path = os.path.join(folder, f"{name}-{key}.so")
    if not os.path.exists(path):
        os.makedirs(folder, exist_ok=True)
        fd, partial = tempfile.mkstemp(suffix=".so", dir=folder)
        os.close(fd)
        try:
            build_library(source, partial, flags, compiler)
            os.replace(partial, path)
        finally:
            if os.path.exists(partial):
                os.remove(partial)
    return path


def build_library(source: str, path: str, flags: list, compiler: str) -> None:
    """The C file `source` compiled by `compiler` with `flags` into the shared library `path`."""
    subprocess.run([compiler, *flags, "-o", path, source], check=True, capture_output=True, timeout=120)


@functools.cache
def compiled_tanh():
    """tanh.c's `tanh_f32(x, y, n)`, y = tanh(x) over n float32s, built once a machine (`cached_library`); None
    where that fails (no compiler), and then `tanh` is 2 sigmoid(2x) - 1, slower by its two affine passes
    (docs/benchmarks.md, "The update's kernels")."""
    try:
        return load_tanh(cached_library(TANH_SOURCE, tanh_flags()))
    except (OSError, subprocess.SubprocessError):
        return None


def load_tanh(path: str):
    """`tanh_f32(x, y, n)` of a library tanh.c was built into, for pointers to n float32s."""
    fn = ctypes.CDLL(path).tanh_f32
    fn.argtypes, fn.restype = [ctypes.c_void_p, ctypes.c_void_p, ctypes.c_longlong], None
    return fn


def _tanh_forward(x: torch.Tensor) -> torch.Tensor:
    """tanh(x) into a new tensor: by `compiled_tanh` on contiguous float32 on the CPU, or where there is none
    as 2 sigmoid(2x) - 1; torch.tanh for any other tensor."""
    if x.dtype != torch.float32 or x.device.type != "cpu":
        return torch.tanh(x)
    fn = compiled_tanh()
    if fn is None:
        return torch.sigmoid(x * 2).mul_(2).sub_(1)
    x = x.contiguous()
    y = torch.empty_like(x)
    fn(x.data_ptr(), y.data_ptr(), x.numel())
    return y


class _Tanh(torch.autograd.Function):
    """tanh with its output saved for the backward, d tanh(x)/dx = 1 - tanh(x)^2, as torch's own."""

    @staticmethod
    def forward(ctx, x):
        y = _tanh_forward(x)
        ctx.save_for_backward(y)
        return y

    @staticmethod
    def backward(ctx, grad):
        (y,) = ctx.saved_tensors
        return torch.ops.aten.tanh_backward(grad, y)


def tanh(x: torch.Tensor) -> torch.Tensor:
    """`torch.tanh(x)`, by `compiled_tanh`'s rational function (within ~4e-7 of tanh, absolute; ATen's own
    is within ~3e-8), or as 2 sigmoid(2x) - 1 (within ~2e-7) where no C compiler works. ATen's vectorised
    tanh costs several times its sigmoid on this CPU (AVX2), and the actor's hidden layers take a tanh of
    every draw's every row; the backward is torch's, from the output."""
    if x.numel() < SMALL:
        return torch.tanh(x)
    if not (torch.is_grad_enabled() and x.requires_grad):
        return _tanh_forward(x)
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


# bmm64.c's flags: AVX-512 (with its fused multiply-adds), the only build that beats MKL on this CPU; each output's
# sum is fused multiply-adds in order and nothing else, so no flag or vector width moves a float.
BMM64_FLAGS = ["-O3", "-ffp-contract=off", "-fno-math-errno", "-fPIC", "-shared", "-mavx512f", "-mprefer-vector-width=512"]


@functools.cache
def compiled_bmm64():
    """bmm64.c's `bmm64`, built once a machine (`cached_library`), where torch's CPU capability is AVX512; else None
    (no compiler, or a CPU without AVX-512: built for AVX2, its blocks spill from the 16 registers and it is
    slower than MKL)."""
    if torch.backends.cpu.get_cpu_capability() != "AVX512":
        return None
    try:
        fn = ctypes.CDLL(cached_library(BMM64_SOURCE, BMM64_FLAGS)).bmm64
    except (OSError, subprocess.SubprocessError):
        return None
    n, p = ctypes.c_long, ctypes.c_void_p
    fn.argtypes, fn.restype = [n, n, n, p, n, n, n, p, n, n, p, n, p], None
    return fn


def takes_bmm64(x: torch.Tensor) -> bool:
    """Whether `bmm64` takes a product of x: float32 on the CPU, at one torch thread (bmm64 runs one, as the scripts
    do; MKL would use the others), where it is built."""
    return (
        x.dtype == torch.float32 and x.device.type == "cpu" and torch.get_num_threads() == 1 and compiled_bmm64() is not None
    )


def bmm64(bias: Optional[torch.Tensor], a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """`torch.baddbmm(bias, a, b)` (`torch.bmm(a, b)` for no bias) by `compiled_bmm64`, for float32 a [N, M, K] at
    any strides (a stride of 0 too: an input shared by every draw), b [N, K, 64] and bias [N, 1, 64]: [N, M, 64],
    contiguous."""
    if a.dim() != 3 or b.shape != (a.shape[0], a.shape[2], 64) or a.dtype != torch.float32 or b.dtype != torch.float32:
        raise ValueError(f"bmm64 takes float32 a [N, M, K] and b [N, K, 64], not {tuple(a.shape)} and {tuple(b.shape)}")
    b = b if b.stride(-1) == 1 else b.contiguous()
    if bias is not None:
        bias = bias if bias.stride(-1) == 1 else bias.contiguous()
    n, m, k = a.shape
    out = torch.empty(n, m, 64, dtype=torch.float32)
    compiled_bmm64()(
        n,
        m,
        k,
        a.data_ptr(),
        *a.stride(),
        b.data_ptr(),
        b.stride(0),
        b.stride(1),
        None if bias is None else bias.data_ptr(),
        0 if bias is None else bias.stride(0),
        out.data_ptr(),
    )
    return out


class _Bmm64Baddbmm(torch.autograd.Function):
    """bias + x @ weight for a weight [N, in, 64], a hidden layer's, by `bmm64`: the forward, the weight's gradient
    x^T g, and the input's g weight^T where the input is 64 wide too (the first layer's, 4 or 11 wide, is MKL's).
    MKL's batched products run at ~50-65 GFLOP/s on this CPU (its AVX2 path), bmm64 at ~110-170; it also beat
    oneDNN's AVX-512 matmul, a draw at a time, by ~1.3x on [10, 2000, 64] -> 64, with the same floats."""

    @staticmethod
    def forward(ctx, bias, x, weight):
        ctx.save_for_backward(x, weight)
        return bmm64(bias, x, weight)

    @staticmethod
    def backward(ctx, grad):
        x, weight = ctx.saved_tensors
        grad = grad.contiguous()
        grad_bias = grad.sum(1, keepdim=True) if ctx.needs_input_grad[0] else None
        grad_x = None
        if ctx.needs_input_grad[1]:
            grad_x = bmm64(None, grad, weight.mT.contiguous()) if weight.shape[1] == 64 else torch.bmm(grad, weight.mT)
        grad_weight = bmm64(None, x.mT, grad) if ctx.needs_input_grad[2] else None
        return grad_bias, grad_x, grad_weight


def baddbmm(bias: torch.Tensor, x: torch.Tensor, weight: torch.Tensor) -> torch.Tensor:
    """`torch.baddbmm(bias, x, weight)`: bias [N, 1, out] + x [N, B, in] @ weight [N, in, out]. For an
    output of at most NARROW columns MKL takes the product, and autograd's product for the weight's
    gradient, at a small fraction of its speed on the transposed ones (few rows, B columns); this
    takes each transposed (~2-7x on [10, 2000, 64] -> 2), and returns contiguous tensors as torch
    does (a draw shaped like the output, randn_like, fills it in the same order). For a hidden layer's 64
    outputs `bmm64` takes the products where it is built (~2.5-3.5x MKL's on an update's [10, 2000, 64] -> 64
    and on the functional KL's 256 draws on a measurement set)."""
    n, out = weight.shape[0], weight.shape[-1]
    if out <= NARROW and x.numel() >= SMALL:
        return _NarrowBaddbmm.apply(bias, x, weight)
    if out == 64 and x.numel() >= SMALL and bias.shape == (n, 1, out) and x.dim() == 3 and takes_bmm64(x):
        return _Bmm64Baddbmm.apply(bias, x, weight)
    return torch.baddbmm(bias, x, weight)


def largest_eigh(a: torch.Tensor, num_kept_of) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """`torch.linalg.eigh(a)`'s largest eigenpairs only, for symmetric matrices a [..., n, n] read from
    their lower triangles as eigh reads them. `num_kept_of(eigvals)` gives from all the eigenvalues
    [..., n], ascending, how many of the largest each matrix keeps [...]. Returns the eigenvalues [..., m]
    and eigenvectors [..., n, m] of the m largest, ascending, m the most any matrix keeps, and that count.
    By LAPACK, as eigh, but only the eigenvectors asked for: the reduction to a tridiagonal T = Q^T a Q
    (?sytrd), all of T's eigenvalues (?sterf), the top m's eigenvectors of T by inverse iteration (?stein,
    as ?syevx finds a few) and Q applied to them (ormqr), where eigh computes and back-transforms all n.
    A Gram matrix of 256 function draws keeps ~15-35 (docs/benchmarks.md, "The update's kernels").
    No gradient: SSGE's score takes none."""
    import scipy.linalg.lapack  # here, not at the top: its import costs every script's start-up ~0.2 s

    shape, n = a.shape[:-2], a.shape[-1]
    matrices = a.detach().reshape(-1, n, n).cpu().numpy()
    names = ("sytrd", "sytrd_lwork", "sterf", "stein")
    sytrd, sytrd_lwork, sterf, stein = scipy.linalg.lapack.get_lapack_funcs(names, (matrices,))
    lwork = int(sytrd_lwork(n, lower=1)[0])  # the blocked reduction's workspace (its default, n, is unblocked: ~1.4x slower)
    # Fortran order, so that the lower triangle LAPACK reads is the matrix's own
    reduced = [sytrd(np.asfortranarray(matrix), lower=1, lwork=lwork)[:4] for matrix in matrices]
    all_eigvals = np.stack([sterf(d, e)[0] for _, d, e, _ in reduced])  # ascending
    num_kept = num_kept_of(torch.from_numpy(all_eigvals).reshape(*shape, n))
    m = int(num_kept.max())
    # stein's blocks: T taken whole, as one block of n (the eigenvalues ascending within it)
    block, split = np.ones(n, dtype=np.int32), np.full(n, n, dtype=np.int32)
    eigvecs = []
    for (householder, d, e, tau), eigvals in zip(reduced, all_eigvals):
        z = torch.from_numpy(np.ascontiguousarray(stein(d, e, eigvals[n - m :], block, split)[0]))
        # Q = diag(1, Q'), Q' the product of sytrd's reflectors, stored below the subdiagonal as geqrf stores its own
        eigvecs.append(torch.cat([z[:1], torch.ormqr(torch.from_numpy(householder)[1:, :-1], torch.from_numpy(tau), z[1:])]))
    eigvals = torch.from_numpy(all_eigvals[:, n - m :].copy()).to(a.device)
    return eigvals.reshape(*shape, m), torch.stack(eigvecs).to(a.device).reshape(*shape, n, m), num_kept.to(a.device)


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
