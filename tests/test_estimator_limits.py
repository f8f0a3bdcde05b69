"""Specifications of what the estimators of benchmark/estimator_limits.py can and cannot see: fwvpo_ppo.py's
critics (eq. 7) read each output dimension's values on S as a sample of its own, on the root-mean-square
distance over states; fbnn_kl_ppo.py's SSGE recovers a low-dimensional Gaussian's score from many draws;
and the closed forms the benchmark holds the W estimate to."""

import copy
import math

import gymnasium as gym
import numpy as np
import pytest
import torch

import fbnn_kl_ppo
import fwvpo_ppo
from benchmark import estimator_limits

M = 8  # measurement-size: |S| = 2 M, |Y| = M


def critics_and_gaps():
    """The three critics of eq. (12) at their initialisation on a small measurement set, and a function
    giving each one's dual gap for q's draws f [N, |S|, D] against the same q_old, prior and W_Y draws."""
    torch.manual_seed(0)
    agent = fwvpo_ppo.Agent(4, gym.spaces.Discrete(3), False, 3, 0.3)
    states = torch.randn(2 * M, 4)
    ms = fwvpo_ppo.MeasurementSet(states, torch.randperm(2 * M)[:M], fwvpo_ppo.gp_prior_cholesky(states, None, 1.0, 1e-4))
    names = ["old", "prior", "marginal"]
    critics = fwvpo_ppo.LipschitzCritics(names, [2 * M, 2 * M, M], 16)
    old_actor = copy.deepcopy(agent.actor).requires_grad_(False)

    def gaps(f):
        torch.manual_seed(1)  # the other side's draws are the same for every f
        with torch.no_grad():
            return fwvpo_ppo.dual_gap(critics, *fwvpo_ppo.critic_samples(f, agent, old_actor, ms, names, 2 * M))

    with torch.no_grad():
        f = agent.actor(states, 10)
    return f, gaps


def test_critics_are_blind_to_which_output_is_which_but_not_to_which_state_is_which():
    f, gaps = critics_and_gaps()
    as_drawn = gaps(f)
    decoupled = f.clone()
    decoupled[:, :, 1] = f[torch.randperm(len(f)), :, 1]  # each output's law kept, their joint law not
    for g in (f[..., [2, 0, 1]], decoupled):
        torch.testing.assert_close(gaps(g), as_drawn, rtol=0, atol=1e-6)
    # a critic reads a draw's values at each state of S in their place: move them and every W moves
    moved = gaps(f[:, torch.randperm(f.shape[1])]) - as_drawn
    assert moved.abs().min() > 1e-3, moved


@pytest.mark.parametrize("n", [4, 64, 1024])
def test_a_critics_input_distance_is_the_root_mean_square_gap_over_states(n):
    """The same per-state gap gives the same distance between critic inputs at every |S|: a 1-Lipschitz
    critic's W is in units of one state's output, not of the Euclidean norm on f(S), sqrt(|S|) times it."""
    f = torch.randn(5, n, 2)
    rows = fwvpo_ppo.critic_inputs(f, n + 3)
    shifted = fwvpo_ppo.critic_inputs(f + 0.7, n + 3)
    torch.testing.assert_close((shifted - rows).norm(dim=-1), torch.full((10,), 0.7), rtol=1e-5, atol=1e-5)


@pytest.mark.parametrize("d", [1, 2])
def test_ssge_recovers_a_low_dimensional_gaussians_score_from_500_draws(d):
    """Mean over three sample sets: cosine to the exact score above 0.93 and the relative error below
    0.4 (measured 0.97 and 0.26 at d = 1): an estimate off by 40 % in size, or pointing elsewhere, fails."""
    cosines, errors = [], []
    for seed in range(3):
        g = torch.Generator().manual_seed(seed)
        a = torch.randn(d, d, dtype=torch.float64, generator=g)
        chol = torch.linalg.cholesky(a @ a.T / d + 0.5 * torch.eye(d, dtype=torch.float64))
        mu = torch.randn(d, dtype=torch.float64, generator=g)
        x = mu + torch.randn(500, d, dtype=torch.float64, generator=g) @ chol.T
        exact = -torch.cholesky_solve((x - mu).T, chol).T
        estimate, _ = fbnn_kl_ppo.ssge_score(x)
        cosines.append(float((estimate * exact).sum() / (estimate.norm() * exact.norm())))
        errors.append(float((estimate - exact).norm() / exact.norm()))
    assert np.mean(cosines) > 0.93, cosines
    assert np.mean(errors) < 0.4, errors


def test_the_closed_forms_the_w_estimate_is_held_to():
    """One state: a change in spread has the 1-D W1 |s1 - s2| sqrt(2 / pi); the root-mean-square W tends to
    |s1 - s2| as |S| grows, and the Euclidean one is sqrt(|S|) times it. A shift is |dmu| per state."""
    spread = dict(q=(0.0, 0.25), p=(0.0, 1.0))
    assert estimator_limits.closed_forms(spread, 1)["scripts"] == pytest.approx(0.75 * math.sqrt(2 / math.pi))
    assert estimator_limits.closed_forms(spread, 10_000)["scripts"] == pytest.approx(0.75, rel=1e-4)
    far = estimator_limits.closed_forms(spread, 128)
    assert far["euclidean"] == pytest.approx(far["scripts"] * math.sqrt(128))
    assert far["per_state"] == pytest.approx(0.75 * math.sqrt(2 / math.pi))
    assert estimator_limits.closed_forms(dict(q=(0.5, 1.0), p=(0.0, 1.0)), 128)["scripts"] == 0.5


def test_every_claim_resting_on_an_estimator_says_its_measured_limits_beside_it():
    from benchmark.claims import CLAIMS

    for c in CLAIMS.values():
        scripts = {s for arm in c.arms for s in arm.script.values()}
        assert ("FWVPO's W estimates" in c.limits) == bool(scripts & {"fwvpo_ppo.py", "fwvpo_continuous.py"}), c.name
        assert ("SSGE" in c.limits) == ("fbnn_kl_ppo.py" in scripts), c.name
