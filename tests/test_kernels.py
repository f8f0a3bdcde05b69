"""Each kernel of fwvpo_utils.kernels against the plain torch op it stands for: values and gradients,
on random inputs of the shapes the scripts give it (an update's batch, a rollout's one observation)."""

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
    (1, 1, 64, 2),
    (3, 128, 64, 3),
]


def grads_of(fn, *inputs):
    torch.manual_seed(1)
    inputs = [x.detach().clone().requires_grad_(True) for x in inputs]
    out = fn(*inputs)
    upstream = torch.randn(out.shape)
    (out * upstream).sum().backward()
    return out.detach(), [x.grad for x in inputs]


@pytest.mark.parametrize("shape", TANH_SHAPES)
def test_tanh_equals_torch_tanh_in_values_and_gradient(shape):
    torch.manual_seed(0)
    x = torch.randn(shape) * 3
    want, (want_grad,) = grads_of(torch.tanh, x)
    got, (got_grad,) = grads_of(kernels.tanh, x)
    torch.testing.assert_close(got, want, **TOL)
    torch.testing.assert_close(got_grad, want_grad, **TOL)
    with torch.no_grad():  # a rollout's and a target's path, with no graph
        torch.testing.assert_close(kernels.tanh(x), want, **TOL)


def test_tanh_saturates_and_keeps_its_sign_where_torch_does():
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
    for g, w in zip(got_grads, want_grads):
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-5)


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


def tanh_baddbmm_inputs(shape):
    n, b, i, o = shape
    torch.manual_seed(0)
    return torch.randn(n, 1, o), torch.randn(n, b, i), torch.randn(n, i, o) * 2 / i**0.5


@pytest.mark.parametrize("shape", LINEAR_SHAPES)
def test_tanh_baddbmm_equals_torch_tanh_of_baddbmm_in_values_and_gradients(shape):
    inputs = tanh_baddbmm_inputs(shape)
    want, want_grads = grads_of(lambda *a: torch.tanh(torch.baddbmm(*a)), *inputs)
    got, got_grads = grads_of(kernels.tanh_baddbmm, *inputs)
    torch.testing.assert_close(got, want, **TOL)
    for g, w in zip(got_grads, want_grads):  # a sum over B rows, each with tanh's rounding: to its scale
        torch.testing.assert_close(g, w, rtol=1e-5, atol=1e-6 * w.abs().max().item())
    with torch.no_grad():
        torch.testing.assert_close(kernels.tanh_baddbmm(*inputs), want, **TOL)


@pytest.mark.parametrize("shape", LINEAR_SHAPES)
def test_tanh_baddbmm_is_the_two_kernels_bit_for_bit(shape):
    """Doubling the bias and the weight doubles every product and sum exactly, so the one kernel changes
    no float of the two it replaces: the scripts' numbers stay those recorded."""
    inputs = tanh_baddbmm_inputs(shape)
    want, want_grads = grads_of(lambda *a: kernels.tanh(kernels.baddbmm(*a)), *inputs)
    got, got_grads = grads_of(kernels.tanh_baddbmm, *inputs)
    assert torch.equal(got, want) and all(torch.equal(g, w) for g, w in zip(got_grads, want_grads))
    with torch.no_grad():
        assert torch.equal(kernels.tanh_baddbmm(*inputs), want)


def test_tanh_baddbmm_takes_an_input_shared_by_every_draw():
    torch.manual_seed(0)
    bias, x, weight = torch.randn(10, 1, 64), torch.randn(2000, 4), torch.randn(10, 4, 64)
    got = kernels.tanh_baddbmm(bias, x.expand(10, *x.shape), weight)
    torch.testing.assert_close(got, torch.tanh(torch.baddbmm(bias, x.expand(10, *x.shape), weight)), **TOL)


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
