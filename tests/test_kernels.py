"""Each kernel of fwvpo_utils.kernels against the plain torch op it stands for: values and gradients,
on random inputs of the shapes the scripts give it (an update's batch, a rollout's one observation)."""

import os
import shutil

import pytest
import torch

from fwvpo_utils import kernels

# torch.testing's float32 defaults: a few units in the last place of values of order one.
TOL = dict(rtol=1.3e-6, atol=1e-5)
# [N draws, B rows, width]: CartPole's update (2,000 rows), Hopper's (10,240 rows, 11 inputs), a
# rollout step (one draw, one row), a minibatch of 64 under --base cleanrl.
TANH_SHAPES = [(10, 2000, 64), (10, 10240, 64), (1, 1, 64), (3, 64, 64), (64, 64)]
LINEAR_SHAPES = [  # (N, B, in, out)
    (10, 2000, 64, 2),
    (10, 2000, 64, 64),
    (10, 2000, 4, 64),
    (10, 10240, 64, 3),
    (10, 10240, 11, 64),
    (10, 10240, 64, 64),
    (3, 1000, 32, 32),
    (3, 2000, 128, 64),
    (256, 40, 64, 64),  # fbnn_kl_ppo.py's functional KL: 256 draws on a measurement set
    (1, 1, 64, 2),
    (3, 128, 64, 3),
]


@pytest.fixture(params=["compiled", "sigmoid"])
def tanh_backend(request, monkeypatch):
    """Each tanh test under both of kernels.tanh's ways: the compiled C tanh, and 2 sigmoid(2x) - 1 where
    there is no C compiler."""
    if request.param == "compiled":
        if kernels.compiled_tanh() is None:
            pytest.skip("no C compiler here")
    else:
        monkeypatch.setattr(kernels, "compiled_tanh", lambda: None)
    return request.param


def grads_of(fn, *inputs):
    torch.manual_seed(1)
    inputs = [x.detach().clone().requires_grad_(True) for x in inputs]
    out = fn(*inputs)
    upstream = torch.randn(out.shape)
    (out * upstream).sum().backward()
    return out.detach(), [x.grad for x in inputs]


@pytest.mark.parametrize("shape", TANH_SHAPES)
def test_tanh_equals_torch_tanh_in_values_and_gradient(shape, tanh_backend):
    torch.manual_seed(0)
    x = torch.randn(shape) * 3
    want, (want_grad,) = grads_of(torch.tanh, x)
    got, (got_grad,) = grads_of(kernels.tanh, x)
    torch.testing.assert_close(got, want, **TOL)
    torch.testing.assert_close(got_grad, want_grad, **TOL)
    with torch.no_grad():  # a rollout's and a target's path, with no graph
        torch.testing.assert_close(kernels.tanh(x), want, **TOL)


def test_tanh_saturates_and_keeps_its_sign_where_torch_does(tanh_backend):
    x = torch.tensor([-1e4, -30.0, -1e-3, 0.0, 1e-3, 30.0, 1e4]).repeat(kernels.SMALL)
    got = kernels.tanh(x)
    torch.testing.assert_close(got, torch.tanh(x), **TOL)
    assert torch.isfinite(got).all() and (got.abs() <= 1).all()


@pytest.mark.parametrize("shape", LINEAR_SHAPES)
def test_baddbmm_equals_torch_baddbmm_in_values_and_gradients(shape):
    n, b, i, o = shape
    torch.manual_seed(0)
    bias, x, weight = torch.randn(n, 1, o), torch.randn(n, b, i), torch.randn(n, i, o) / i**0.5
    want, want_grads = grads_of(torch.baddbmm, bias, x, weight)
    got, got_grads = grads_of(kernels.baddbmm, bias, x, weight)
    torch.testing.assert_close(got, want, **TOL)
    assert got.stride() == want.stride()  # a draw shaped like it (randn_like) fills it in the same order
    for g, w in zip(got_grads, want_grads):  # a weight's gradient sums B rows, in another order: within 1e-5 of its largest
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5 * max(1.0, w.abs().max().item()))


@pytest.mark.parametrize("shape", LINEAR_SHAPES)
def test_baddbmm_passes_back_a_contiguous_gradient(shape):
    """What reads the input's gradient next, tanh's backward, runs several times slower on a strided one
    (a leaf's .grad is made contiguous whatever arrives, so the gradient is caught on its way)."""
    n, b, i, o = shape
    bias, weight = torch.randn(n, 1, o), torch.randn(n, i, o, requires_grad=True)
    x = torch.randn(n, b, i, requires_grad=True) * 1
    arrived = []
    x.register_hook(arrived.append)
    kernels.baddbmm(bias, x, weight).sum().backward()
    assert arrived[0].is_contiguous()


def test_baddbmm_takes_an_input_shared_by_every_draw():
    """A BayesianLinear's first layer gets one [B, in] batch expanded over its N draws."""
    torch.manual_seed(0)
    bias, x, weight = torch.randn(10, 1, 2), torch.randn(2000, 64), torch.randn(10, 64, 2)
    got = kernels.baddbmm(bias, x.expand(10, *x.shape), weight)
    torch.testing.assert_close(got, torch.baddbmm(bias, x.expand(10, *x.shape), weight), **TOL)


@pytest.fixture
def plain(monkeypatch):
    """kernels as on a machine without AVX-512 or a C compiler (no bmm64)."""
    monkeypatch.setattr(kernels, "compiled_bmm64", lambda: None)


def test_baddbmm_takes_each_shape_by_its_path():
    """A hidden layer's 64 outputs go to bmm64 where it is built (the tests above check its values and gradients),
    a narrow output is taken transposed, and another width or a rollout's one row is torch's own."""

    def kind(n, b, i, o):
        bias, x, weight = torch.randn(n, 1, o), torch.randn(n, b, i), torch.randn(n, i, o, requires_grad=True)
        return type(kernels.baddbmm(bias, x, weight).grad_fn).__name__

    plain_or_bmm64 = "_Bmm64BaddbmmBackward" if kernels.compiled_bmm64() is not None else "BaddbmmBackward0"
    assert (
        kind(10, 2000, 64, 64) == kind(10, 10240, 64, 64) == kind(10, 2000, 4, 64) == kind(256, 40, 64, 64) == plain_or_bmm64
    )
    assert kind(256, 40, 64, 16) == kind(10, 2000, 64, 128) == "BaddbmmBackward0"  # bmm64's outputs are 64 wide
    assert kind(1, 1, 64, 64) == "BaddbmmBackward0" and kind(10, 2000, 64, 2) == "_NarrowBaddbmmBackward"


@pytest.mark.parametrize("shape", [(10, 2000, 64, 64), (10, 2000, 4, 64), (256, 40, 64, 64)])
def test_baddbmm_is_torch_baddbmm_without_bmm64(shape, plain):
    n, b, i, o = shape
    torch.manual_seed(0)
    bias, x, weight = torch.randn(n, 1, o), torch.randn(n, b, i), torch.randn(n, i, o) / i**0.5
    got, got_grads = grads_of(kernels.baddbmm, bias, x, weight)
    want, want_grads = grads_of(torch.baddbmm, bias, x, weight)
    assert torch.equal(got, want) and all(torch.equal(g, w) for g, w in zip(got_grads, want_grads))


@pytest.fixture
def bmm64():
    if kernels.compiled_bmm64() is None:
        pytest.skip("no bmm64 here: a CPU without AVX-512, or no C compiler")


# (N, M, K): the functional KL's 256 draws on measurement sets of a few to 256 states, an update's hidden layer
# and its weight's gradient over 2,000 and 10,240 rows, a first layer's 4 inputs, and row counts no multiple of
# bmm64's blocks of 6 (1 to 5 rows left).
BMM64_SHAPES = [(256, 42, 64), (256, 161, 64), (256, 64, 4), (10, 2000, 64), (10, 64, 2000), (2, 64, 10240), (3, 7, 64)]
BMM64_SHAPES += [(2, m, 64) for m in (1, 2, 3, 4, 5)]


@pytest.mark.parametrize("n, m, k", BMM64_SHAPES)
def test_bmm64_is_as_exact_as_torch_baddbmm(n, m, k, bmm64):
    """Against float64, bmm64's error is no larger than MKL's (its sums over a long k are chunked as a blocked
    product's; summed in one run over 10,240 rows, its largest error was 11x MKL's), on A in both layouts the
    scripts give it: x, and x^T for a weight's gradient."""
    g = torch.Generator().manual_seed(0)
    bias, b = torch.randn(n, 1, 64, generator=g), torch.randn(n, k, 64, generator=g)
    for a in (torch.randn(n, m, k, generator=g), torch.randn(n, k, m, generator=g).mT):
        exact = torch.baddbmm(bias.double(), a.double(), b.double())
        mkl_error = (torch.baddbmm(bias, a, b).double() - exact).abs().max()
        got = kernels.bmm64(bias, a, b)
        assert got.shape == (n, m, 64) and got.is_contiguous()
        assert (got.double() - exact).abs().max() <= 1.5 * mkl_error + 1e-6 * exact.abs().max()
        torch.testing.assert_close(kernels.bmm64(None, a, b), torch.bmm(a, b), rtol=1e-5, atol=1e-5 * k**0.5)


def test_bmm64_refuses_shapes_its_c_function_would_read_past(bmm64):
    """The C function reads 64 columns of b and K of a: any other shape or dtype is refused, not read out of bounds."""
    for a, b in [
        (torch.randn(2, 5, 64), torch.randn(2, 64, 32)),
        (torch.randn(2, 5, 63), torch.randn(2, 64, 64)),
        (torch.randn(2, 5, 64), torch.randn(3, 64, 64)),
        (torch.randn(2, 5, 64, dtype=torch.float64), torch.randn(2, 64, 64)),
    ]:
        with pytest.raises(ValueError, match="bmm64 takes"):
            kernels.bmm64(None, a, b)


def test_bmm64_takes_an_input_shared_by_every_draw_and_gives_its_gradients(bmm64):
    """The functional KL's first layer: one [|S|, 4] batch expanded over 256 draws (a stride of 0), values and
    gradients, the input's summed back over the draws."""
    torch.manual_seed(0)
    bias, weight = torch.randn(256, 1, 64), torch.randn(256, 4, 64) / 2
    x = torch.randn(40, 4)
    got, got_grads = grads_of(lambda t, b, w: kernels.baddbmm(b, t.expand(256, *t.shape), w), x, bias, weight)
    want, want_grads = grads_of(lambda t, b, w: torch.baddbmm(b, t.expand(256, *t.shape), w), x, bias, weight)
    torch.testing.assert_close(got, want, **TOL)
    for g, w in zip(got_grads, want_grads):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5 * max(1.0, w.abs().max().item()))


def test_bmm64_is_taken_only_where_the_cpu_has_avx512_and_at_one_thread(monkeypatch):
    """Built for AVX2 it spills its blocks from the 16 registers and is slower than MKL; and it runs one thread."""
    kernels.compiled_bmm64.cache_clear()
    try:
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: "AVX2")
        assert kernels.compiled_bmm64() is None and not kernels.takes_bmm64(torch.zeros(1))
    finally:
        kernels.compiled_bmm64.cache_clear()
    if kernels.compiled_bmm64() is not None:
        threads = torch.get_num_threads()
        try:
            torch.set_num_threads(2)
            assert not kernels.takes_bmm64(torch.zeros(1))
        finally:
            torch.set_num_threads(threads)
        assert kernels.takes_bmm64(torch.zeros(1)) and not kernels.takes_bmm64(torch.zeros(1, dtype=torch.float64))


def compiler():
    return shutil.which(os.environ.get("CC") or "cc")


def build_tanh(folder, *isa):
    """tanh.c built with kernels.compiled_tanh's flags for the instruction sets `isa` (none: x86-64's SSE2)."""
    path = os.path.join(
        folder, "tanh-" + ("".join(isa).replace("-", "_") or "sse2") + ".so"
    )  # one file an ISA: dlopen reuses a loaded name
    flags = [f for f in kernels.tanh_flags() if not f.startswith("-m")] + list(isa)
    kernels.build_library(kernels.TANH_SOURCE, path, flags, compiler())
    fn = kernels.load_tanh(path)

    def run(x):
        y = torch.empty_like(x)
        fn(x.data_ptr(), y.data_ptr(), x.numel())
        return y

    return run


def every_kind_of_float(n=1 << 20):
    """Random bit patterns (every exponent, both signs, subnormals, NaNs, infinities), a fine grid over
    [-12, 12] and the edge cases."""
    torch.manual_seed(0)
    bits = torch.randint(-(2**31), 2**31 - 1, (n,), dtype=torch.int32).view(torch.float32)
    edges = torch.tensor([0.0, -0.0, 1e-45, -1e-45, 3.9e-4, 4.1e-4, 7.9, 9.0, float("inf"), -float("inf"), float("nan")])
    return torch.cat([bits, torch.linspace(-12, 12, n), edges])


def test_compiled_tanh_is_tanh_to_float32_rounding():
    if compiler() is None:
        pytest.skip("no C compiler here")
    tanh = kernels.compiled_tanh()
    assert tanh is not None, "kernels.compiled_tanh could not build tanh.c with the compiler found"
    x = every_kind_of_float()
    y = torch.empty_like(x)
    tanh(x.data_ptr(), y.data_ptr(), x.numel())
    want = torch.tanh(x.double())
    finite = torch.isfinite(x)
    assert (y[finite].double() - want[finite]).abs().max() <= 5e-7  # ATen's float tanh: 3e-8
    assert (y[finite].abs() <= 1).all()
    assert torch.equal(y.isnan(), x.isnan()) and torch.equal(y[x.isinf()], x[x.isinf()].sign())
    assert torch.equal(torch.signbit(y[finite]), torch.signbit(x[finite]))  # -0 stays -0, odd
    tiny = finite & (x.abs() < 1e-5)
    assert torch.equal(y[tiny], x[tiny])  # tanh(x) rounds to x there


def test_compiled_tanh_gives_the_same_floats_on_sse2_avx2_fma_and_avx512(tmp_path):
    """Built without fused multiply-adds, every step is one IEEE operation: vectorised 16 floats at a time,
    8 or 4, on a CPU that fuses or one that does not, the result is the same, so the kernel adds no
    difference between CPUs."""
    if compiler() is None:
        pytest.skip("no C compiler here")
    capability = torch.backends.cpu.get_cpu_capability()
    if capability not in ("AVX2", "AVX512"):
        pytest.skip("no AVX2 here")
    isas = [(), ("-mavx2",), ("-mavx2", "-mfma")]
    if capability == "AVX512":
        isas.append(tuple(kernels.TANH_ISA["AVX512"]))
    x = every_kind_of_float()
    sse2, *others = (build_tanh(tmp_path, *isa)(x).view(torch.int32) for isa in isas)
    for isa, other in zip(isas[1:], others):
        assert torch.equal(other, sse2), isa  # bit for bit, NaNs too


def test_compiled_tanh_is_built_for_the_widest_vectors_the_cpu_has(monkeypatch):
    """AVX-512 code only where torch finds AVX-512 (elsewhere it would stop the process on an illegal
    instruction), AVX2 code only where it finds AVX2 or more, and plain x86-64 code otherwise."""
    for capability, wanted, refused in [
        ("AVX512", {"-mavx512f"}, set()),
        ("AVX2", {"-mavx2"}, {"-mavx512f"}),
        ("DEFAULT", set(), {"-mavx2", "-mavx512f"}),
    ]:
        monkeypatch.setattr(torch.backends.cpu, "get_cpu_capability", lambda: capability)
        flags = set(kernels.tanh_flags())
        assert wanted <= flags and not refused & flags, (capability, flags)


def test_compiled_tanh_is_built_once_and_is_none_without_a_compiler(tmp_path, monkeypatch):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    kernels.compiled_tanh.cache_clear()
    try:
        monkeypatch.setenv("CC", str(tmp_path / "no-such-compiler"))
        assert kernels.compiled_tanh() is None
        assert os.listdir(tmp_path / "fwvpo") == []  # nothing half-built is left
        if compiler() is not None:
            monkeypatch.delenv("CC")
            kernels.compiled_tanh.cache_clear()
            assert kernels.compiled_tanh() is not None
            (built,) = os.listdir(tmp_path / "fwvpo")
            assert built.startswith("tanh-") and built.endswith(".so")
    finally:
        kernels.compiled_tanh.cache_clear()


def gram_matrices(batch, n, dim, dtype, seed=0):
    """RBF Gram matrices of `n` draws in `dim` dimensions that lie near a few directions, as the function
    draws on a measurement set do: a fast-decaying spectrum, its largest eigenvalues apart."""
    g = torch.Generator().manual_seed(seed)
    x = torch.randn(batch, n, 4, generator=g, dtype=torch.float64) @ torch.randn(4, dim, generator=g, dtype=torch.float64)
    x = x + 0.1 * torch.randn(batch, n, dim, generator=g, dtype=torch.float64)
    sq = (x[..., :, None, :] - x[..., None, :, :]).square().sum(-1)
    return torch.exp(-sq / (2 * sq.flatten(1).median(-1).values[:, None, None])).to(dtype)


def top_count(fraction):
    """A `num_kept_of` that keeps the fewest largest eigenvalues whose sum reaches `fraction` of the whole."""

    def num_kept_of(eigvals):
        descending = eigvals.flip(-1)
        return (descending.cumsum(-1) / descending.sum(-1, keepdim=True) < fraction).sum(-1) + 1

    return num_kept_of


@pytest.mark.parametrize("batch, n, dim", [(2, 256, 64), (1, 256, 256), (3, 50, 5), (1, 8, 2)])
@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_largest_eigh_is_eighs_largest_eigenpairs(batch, n, dim, dtype):
    """The eigenvalues and eigenvectors of the largest (up to each vector's sign), and the count of
    `num_kept_of` on all eigenvalues, against torch.linalg.eigh on the shapes SSGE gives it (two outputs'
    256 x 256 Gram matrices), one matrix, and small ones."""
    a = gram_matrices(batch, n, dim, dtype)
    values, vectors = torch.linalg.eigh(a)
    num_kept_of = top_count(0.99)
    eigvals, eigvecs, num_kept = kernels.largest_eigh(a, num_kept_of)
    m = int(num_kept_of(values).max())
    assert torch.equal(num_kept, num_kept_of(values))
    if n == 256:
        assert m < 64  # the case it is for: few pairs of many
    assert eigvals.shape == (batch, m) and eigvecs.shape == (batch, n, m) and eigvals.dtype == dtype
    scale = values.abs().amax(-1, keepdim=True)
    tol = 1e-12 if dtype == torch.float64 else 2e-5
    torch.testing.assert_close(eigvals / scale, values[..., -m:] / scale, rtol=0, atol=tol)
    sign = (eigvecs * vectors[..., -m:]).sum(-2, keepdim=True).sign()
    torch.testing.assert_close(eigvecs * sign, vectors[..., -m:], rtol=0, atol=1e3 * tol)
    torch.testing.assert_close(a @ eigvecs, eigvecs * eigvals[..., None, :], rtol=0, atol=10 * tol * n)


def test_largest_eigh_reads_the_lower_triangle_as_eigh_does():
    """A matrix whose upper triangle is noise: eigh reads the lower one only, and so must this."""
    a = gram_matrices(1, 40, 3, torch.float64)
    noisy = a + torch.randn(1, 40, 40, dtype=torch.float64).triu(1)
    values, vectors = torch.linalg.eigh(noisy)
    eigvals, eigvecs, _ = kernels.largest_eigh(noisy, lambda eigvals: torch.full(eigvals.shape[:-1], 5))
    torch.testing.assert_close(eigvals, values[..., -5:], rtol=0, atol=1e-12)
    torch.testing.assert_close(eigvecs.abs(), vectors[..., -5:].abs(), rtol=0, atol=1e-10)


def test_largest_eigh_takes_each_matrixs_count_and_the_most_of_them():
    """Each matrix keeps its own count; the pairs returned are the top of the most any keeps."""
    a = gram_matrices(3, 60, 4, torch.float64)
    counts = torch.tensor([2, 9, 5])
    eigvals, eigvecs, num_kept = kernels.largest_eigh(a, lambda eigvals: counts)
    assert torch.equal(num_kept, counts) and eigvals.shape == (3, 9) and eigvecs.shape == (3, 60, 9)
    torch.testing.assert_close(eigvals, torch.linalg.eigvalsh(a)[..., -9:], rtol=0, atol=1e-12)


def test_keep_freed_memory_is_taken_by_glibc():
    assert kernels.keep_freed_memory()


@pytest.mark.parametrize("shape", [(10, 2000, 2), (10, 2000, 3), (3, 64, 2), (1, 1, 2), (10, 2000, 18)])
def test_log_softmax_equals_torch_log_softmax_in_values_and_gradient(shape):
    torch.manual_seed(0)
    x = torch.randn(shape) * 4
    want, (want_grad,) = grads_of(lambda t: t.log_softmax(-1), x)
    got, (got_grad,) = grads_of(kernels.log_softmax, x)
    torch.testing.assert_close(got, want, **TOL)
    torch.testing.assert_close(got_grad, want_grad, **TOL)
    assert got.is_contiguous()


def test_tanh_module_is_tanh_in_a_sequential():
    torch.manual_seed(0)
    net = torch.nn.Sequential(torch.nn.Linear(4, 64), kernels.Tanh(), torch.nn.Linear(64, 1))
    plain = torch.nn.Sequential(net[0], torch.nn.Tanh(), net[2])
    x = torch.randn(2000, 4)
    torch.testing.assert_close(net(x), plain(x), **TOL)


# The scripts' action distributions, written with the kernels and by their formulas, against torch's.
DISTRIBUTION_CASES = [
    ("bnn_kl_ppo", "CartPole-v1"),
    ("bnn_kl_ppo", "Hopper-v4"),
    ("fbnn_kl_ppo", "CartPole-v1"),
    ("fbnn_kl_ppo", "Hopper-v4"),
    ("fwvpo_ppo", "CartPole-v1"),
    ("fwvpo_continuous", "Hopper-v4"),
]


@pytest.mark.parametrize("base", ["paper", "cleanrl"])
@pytest.mark.parametrize("script, env_id", DISTRIBUTION_CASES)
def test_draw_log_probs_equal_torch_distributions_in_values_and_gradients(script, env_id, base):
    import importlib
    from dataclasses import asdict

    import gymnasium as gym
    from torch.distributions import Categorical, Normal

    module = importlib.import_module(script)
    args = module.resolve_args(module.Args(env_id=env_id, base=base))
    space = gym.make(env_id).action_space
    obs_dim = gym.make(env_id).observation_space.shape[0]
    torch.manual_seed(0)
    agent = module.make_agent(obs_dim, space, asdict(args))
    continuous = isinstance(space, gym.spaces.Box)
    if continuous:  # a std of each dimension's own (the paper's is fixed, CleanRL's learned)
        std = agent.action_std if agent.fixed_action_std else agent.actor_logstd
        with torch.no_grad():
            std.copy_(torch.rand_like(std) + 0.2 if agent.fixed_action_std else torch.randn_like(std) * 0.5)
    obs = torch.randn(2000, obs_dim)
    actions = torch.randn(2000, space.shape[0]) if continuous else torch.randint(0, space.n, (2000,))
    noise = agent.actor.draw_noise(10)
    params = [p for p in agent.parameters() if p.requires_grad]

    def torch_distribution():
        out = agent.actor(obs, 10)
        if not continuous:
            dist = Categorical(logits=out)
            return dist.log_prob(actions), dist.entropy()
        mean = torch.tanh(out) if agent.tanh_mean else out
        std = agent.action_std if agent.fixed_action_std else agent.actor_logstd.exp()
        dist = Normal(mean, std.expand_as(mean))
        return dist.log_prob(actions).sum(-1), dist.entropy().sum(-1)

    results = []
    for compute in (torch_distribution, lambda: agent.draw_log_probs(obs, actions, 10)):
        with agent.actor.fixed_noise(noise):
            log_prob, entropy = compute()
        grads = torch.autograd.grad(log_prob.square().mean() + entropy.mean(), params, allow_unused=True)
        results.append((log_prob.detach(), entropy.detach(), grads))
    (want_lp, want_ent, want_grads), (got_lp, got_ent, got_grads) = results
    assert got_lp.shape == want_lp.shape == (10, 2000) and got_ent.shape == want_ent.shape
    torch.testing.assert_close(got_lp, want_lp, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(got_ent, want_ent, rtol=1e-5, atol=1e-5)
    for g, w in zip(got_grads, want_grads):
        assert (g is None) == (w is None)
        if g is not None:
            torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-5)
