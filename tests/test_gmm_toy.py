"""Tests of gmm_toy.py: the estimators it is built from, and the Figure 1 claim with defaults."""

import json
import math
import os

import numpy as np
import pytest
import torch
import tyro

import gmm_toy

torch.set_num_threads(1)

HEAVY_MODE = np.array([-10.0, 20.0])


@pytest.fixture(scope="module")
def default_run(tmp_path_factory):
    """One run of main with the default flags; its outputs serve several tests."""
    output_dir = tmp_path_factory.mktemp("gmm_toy")
    runs = gmm_toy.main(gmm_toy.Args(output_dir=str(output_dir)))
    return {(run["loss"], run["start_name"]): run for run in runs}, output_dir


def test_kl_stops_at_the_mode_of_its_start(default_run):
    runs, _ = default_run
    kl_a, kl_b = runs[("kl", "a")], runs[("kl", "b")]
    assert kl_a["nearest_mode"] != kl_b["nearest_mode"]
    assert kl_a["mode_distance"] < 3.0 and kl_b["mode_distance"] < 3.0
    # The default starts lie in the basins of these two light modes, not of the heavy one.
    assert kl_a["nearest_mode"] == [0.0, 0.0]
    assert kl_b["nearest_mode"] == [20.0, 20.0]


def test_w1_ends_by_the_heavy_mode_from_both_starts(default_run):
    runs, _ = default_run
    end_a, end_b = np.array(runs[("w1", "a")]["end"]), np.array(runs[("w1", "b")]["end"])
    assert np.linalg.norm(end_a - end_b) < 3.0
    assert np.linalg.norm(end_a - HEAVY_MODE) < 4.0
    assert np.linalg.norm(end_b - HEAVY_MODE) < 4.0


def test_outputs_are_written(default_run):
    runs, output_dir = default_run
    with open(output_dir / "figure1.png", "rb") as f:
        assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    with open(output_dir / "results.json") as f:
        results = json.load(f)
    assert set(results) == {"args", "runs"}
    assert results["args"]["steps"] == gmm_toy.Args().steps
    assert {(run["loss"], run["start_name"]) for run in results["runs"]} == set(runs)
    for run in results["runs"]:
        assert {"start", "end", "nearest_mode", "mode_distance", "path"} <= set(run)
        assert len(run["path"]) == results["args"]["steps"] + 1
        assert run["path"][0] == pytest.approx(run["start"])
        assert run["path"][-1] == pytest.approx(run["end"])
        mode, distance = gmm_toy.nearest_mode(run["end"])
        assert run["nearest_mode"] == mode and run["mode_distance"] == pytest.approx(distance)


def test_mixture_log_prob_matches_the_gaussian_formula():
    weights = [0.1, 0.2, 0.7]
    means = [(0.0, 0.0), (20.0, 20.0), (-10.0, 20.0)]
    variances = [(2.0, 2.0), (3.0, 3.0), (1.0, 1.5)]
    points = [(0.0, 0.0), (20.0, 20.0), (-10.0, 20.0), (1.0, -2.0), (5.0, 10.0), (-9.0, 21.5), (30.0, -5.0)]
    for x in points:
        density = sum(
            w * math.exp(-0.5 * sum((x[d] - m[d]) ** 2 / v[d] for d in range(2))) / (2 * math.pi * math.sqrt(v[0] * v[1]))
            for w, m, v in zip(weights, means, variances)
        )
        computed = gmm_toy.mixture_log_prob(torch.tensor([x])).item()
        assert computed == pytest.approx(math.log(density), abs=1e-4)


def test_sample_mixture_has_the_weights_and_variances():
    samples = gmm_toy.sample_mixture(40000, torch.Generator().manual_seed(0))
    component = torch.cdist(samples, gmm_toy.MEANS).argmin(dim=1)
    for k, (weight, variance) in enumerate(zip(gmm_toy.WEIGHTS, gmm_toy.VARIANCES)):
        members = samples[component == k]
        assert len(members) / len(samples) == pytest.approx(weight.item(), abs=0.01)
        assert members.mean(0).tolist() == pytest.approx(gmm_toy.MEANS[k].tolist(), abs=0.1)
        assert members.var(0).tolist() == pytest.approx(variance.tolist(), rel=0.1)


def test_kl_loss_matches_closed_form_at_the_heavy_mode():
    # At mu = (-10, 20) the other components are ~1e-40 of p, so p ~ 0.7 N((-10, 20), diag(1, 1.5))
    # and KL[q||p] is the Gaussian KL minus log 0.7.
    q_var, p_var = 5.0, np.array([1.0, 1.5])
    expected = 0.5 * np.sum(q_var / p_var - 1 + np.log(p_var / q_var)) - math.log(0.7)
    mu = torch.tensor(HEAVY_MODE, dtype=torch.float32)
    estimate = gmm_toy.kl_loss(mu, 200000, torch.Generator().manual_seed(0)).item()
    assert estimate == pytest.approx(expected, abs=0.03)


def train_critic_between(shift: float, seed: int = 0):
    """A critic trained as in fit_w1 between N(0, I) and N((shift, 0), I), with fresh
    evaluation samples."""
    torch.manual_seed(seed)
    generator = torch.Generator().manual_seed(seed)
    offset = torch.tensor([shift, 0.0])
    critic = gmm_toy.make_critic(128)
    optimizer = torch.optim.Adam(critic.parameters(), lr=1e-3)
    for _ in range(500):
        q = torch.randn(256, 2, generator=generator)
        p = torch.randn(256, 2, generator=generator) + offset
        gmm_toy.critic_step(critic, optimizer, q, p, 10.0, generator)
    q = torch.randn(20000, 2, generator=generator)
    p = torch.randn(20000, 2, generator=generator) + offset
    return critic, q, p, generator


def test_critic_estimates_w1_of_shifted_gaussians():
    critic, q, p, generator = train_critic_between(3.0)
    assert gmm_toy.w1_estimate(critic, q, p, generator) == pytest.approx(3.0, rel=0.05)
    # The raw dual carries the soft penalty's known excess: for a linear critic of slope s the
    # penalised objective 3s - 10(s - 1)^2 peaks at s = 1 + 3/20.
    raw = gmm_toy.dual_objective(critic, q, p).item()
    assert raw == pytest.approx(3.0 * (1 + 3.0 / 20.0), rel=0.05)


def test_critic_estimates_zero_for_identical_distributions():
    critic, q, p, generator = train_critic_between(0.0)
    assert abs(gmm_toy.w1_estimate(critic, q, p, generator)) < 0.15


@pytest.mark.parametrize("flag, value", [("steps", 0), ("num_samples", -1), ("learning_rate", 0.0), ("critic_steps", 0)])
def test_non_positive_settings_are_refused(tmp_path, flag, value):
    with pytest.raises(SystemExit, match=f"^error: --{flag.replace('_', '-')} must be positive"):
        gmm_toy.main(gmm_toy.Args(output_dir=str(tmp_path), **{flag: value}))
    assert not os.listdir(tmp_path)


def test_command_line_flags():
    args = tyro.cli(gmm_toy.Args, args=["--start-a", "1", "2", "--start-b", "3", "4", "--steps", "7"])
    assert args.start_a == (1.0, 2.0) and args.start_b == (3.0, 4.0) and args.steps == 7
