"""benchmark/direct_search.py on a tiny budget, the report's reading of what it stores, and the
claims' `tuned` variants read from a finished tuning study."""

import json
import os

import numpy as np
import pytest

from benchmark import claims, direct_search, reproduce, tune

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture(scope="module")
def searched(tmp_path_factory):
    out = tmp_path_factory.mktemp("direct_search")
    path = direct_search.result_path("CartPole-v1", False, str(out / "direct_search"))
    argv = ["CartPole-v1", "--no-noise", "--kinds", "linear", "--generations", "4", "--population", "12"]
    argv += ["--episodes", "2", "--select-episodes", "5", "--eval-episodes", "20", "--out", path]
    assert direct_search.main(argv) == 0
    with open(path) as f:
        return out, json.load(f)


def test_the_search_finds_a_policy_better_than_random_on_noiseless_cartpole(searched):
    _, r = searched
    assert r["noise_variances"] is None and r["noise"] == "no-noise"
    best, rand = r["best"], r["random_policy"]["mean"]
    assert rand < 40 and best["eval_mean"] > 3 * rand, (best, rand)
    # the search itself learns: its elite's mean return rises from the first generation to the last
    history = r["kinds"]["linear"]["search"]
    assert len(history) == 4 and history[-1][2] > 1.5 * history[0][2], history
    # the stored policy is the one scored: replayed on the evaluation seeds it gives the same mean
    env = direct_search.NoisyEnv("CartPole-v1", False)
    std = r["obs_standardisation"]
    policy = direct_search.Policy("linear", env, np.array(std["mean"]), np.array(std["std"]))
    seeds = direct_search.EVAL_SEED + np.arange(r["settings"]["eval_episodes"])
    replay = direct_search.mean_return(env, policy, np.array(r["kinds"]["linear"]["theta"]), seeds).mean()
    assert replay == best["eval_mean"]


def test_the_noise_is_the_training_scripts():
    from fwvpo_utils.envs import GaussianObsNoise

    env = direct_search.NoisyEnv("Acrobot-v1", True)
    assert env.var.tolist() == [0.5, 0.5, 0.5, 0.5, 10.0, 15.0]
    assert isinstance(env.noise, GaussianObsNoise) and env.noise.std.tolist() == pytest.approx(np.sqrt(env.var).tolist())
    clean = direct_search.NoisyEnv("Acrobot-v1", False)
    # an episode's seed fixes its start and its noise draws
    first = env.reset(7) - clean.reset(7)
    assert np.all(first != 0) and np.array_equal(env.reset(7) - clean.reset(7), first)
    assert not np.array_equal(env.reset(8) - clean.reset(8), first)
    # seeds disjoint from every training and tuning run's
    used = {s for b in claims.BUDGETS.values() for s in b.all_seeds()} | set(tune.TUNE_SEEDS)
    assert min(direct_search.SEARCH_SEED, direct_search.EVAL_SEED, direct_search.SELECT_SEED) > max(used) + 100


def test_the_report_reads_the_stored_search(searched):
    out, r = searched
    # the report's lines for a noisy claim read the file of its noisy env: the search stored as one,
    # its numbers changed so that no other file could give them
    out = out / "report"
    r = dict(r, best=dict(r["best"], eval_mean=57.25, eval_se=1.5), command="python benchmark/direct_search.py CartPole-v1")
    noisy = direct_search.result_path("CartPole-v1", True, str(out / "direct_search"))
    os.makedirs(os.path.dirname(noisy))
    with open(noisy, "w") as f:
        json.dump(r, f)
    a = dict(
        claim=claims.CLAIMS["fig6"],
        budget=claims.BUDGETS["local"],
        cells={("CartPole-v1", "PPO"): np.array([50.0, 60.0]), ("Acrobot-v1", "PPO"): np.array([-400.0])},
    )
    text = "\n".join(reproduce.direct_search_lines(a, str(out)))
    assert "- CartPole-v1: best 57.2 ± 1.5 (linear) over 20 episodes" in text
    assert f"`{r['command']}`); PPO 55.0." in text
    assert "- Acrobot-v1: not searched yet (`python benchmark/direct_search.py Acrobot-v1`)" in text
    # a claim without the noise gets no such lines
    assert reproduce.direct_search_lines(dict(a, claim=claims.CLAIMS["fig5"]), str(out)) == []


def _finished_study(results_dir, label, env_id, flags, complete=True):
    path = tune.study_paths(str(results_dir), "local", "paper", env_id, tune.tune_arm(label, env_id).slug)[1]
    os.makedirs(os.path.dirname(path), exist_ok=True)
    summary = dict(
        arm=label,
        env_id=env_id,
        complete=complete,
        trials_stored=12 if complete else 5,
        trials_target=12,
        steps=100_000 if env_id == "CartPole-v1" else 300_000,
        best=dict(number=7, score=321.0, flags=list(flags)),
        default=dict(number=0, state="complete", score=300.0),
        trials=[],
    )
    with open(path, "w") as f:
        json.dump(summary, f)


FLAGS = ("--alpha-old", "0.02", "--alpha-prior", "0.001", "--alpha-marginal", "0.5", "--learning-rate-sigma", "0.001")


def test_a_finished_study_gives_the_claims_a_tuned_arm(tmp_path, monkeypatch):
    assert all(not a.label.endswith(claims.TUNED) for c in claims.build_claims(str(tmp_path)).values() for a in c.arms)
    _finished_study(tmp_path, "FWVPO", "CartPole-v1", FLAGS)
    _finished_study(tmp_path, "BNN-KL-PPO", "Hopper-v4", ("--div-coef", "0.3", "--learning-rate-sigma", "0.0001"), False)
    built = claims.build_claims(str(tmp_path))
    fig5, fig6, fig8 = built["fig5"], built["fig6"], built["fig8"]
    assert [a.label for a in fig6.arms] == ["PPO", "FWVPO", "FWVPO (tuned)"]
    assert fig6.arm("FWVPO (tuned)").flags == FLAGS and fig6.arm("FWVPO").flags == ()
    assert "FWVPO (tuned)" in [a.label for a in fig5.arms] and "BNN-KL-PPO (tuned)" not in [a.label for a in fig5.arms]
    # the ablation of the tuned FWVPO: its own flag after the study's, so that it wins
    ablated = fig8.arm("no prior (alpha-prior 0) (tuned)")
    assert ablated.flags == (*FLAGS, "--alpha-prior", "0")
    # the verdicts rest on `tuned`; `default` is reported beside it
    on = [(t.x, t.y, t.decides) for t in fig6.tests if t.says == "FWVPO converged to a higher reward than PPO with noise"]
    assert on == [("FWVPO", "PPO", False), ("FWVPO (tuned)", "PPO", True)]
    # a Hopper study is not a classic claim's; an unfinished one gives nothing; fig9 stays on default
    assert [a.label for a in built["fig3"].arms] == ["PPO", "FWVPO"]
    assert "BNN-KL-PPO (tuned)" not in [a.label for a in built["fig2"].arms]
    assert built["fig9"] == claims.DEFAULT_CLAIMS["fig9"]
    # the variants claim finds its tuned runs among its source claim's
    monkeypatch.setattr(claims, "CLAIMS", built)
    runs = reproduce.runs_of(built["fig7"], claims.BUDGETS["smoke"], ["paper"])
    assert any(r.arm == "FWVPO (tuned)" and "--alpha-old" in r.args for r in runs)
    # and the report says which study is finished and which is not, with the command
    text = "\n".join(reproduce.tuning_lines(str(tmp_path)))
    assert "| FWVPO | CartPole-v1 | fig5, fig6, fig7, fig8 | 0, 0, 0 | tuned at 100k: trial 7, score 321.0" in text
    assert f"`{' '.join(FLAGS)}`" in text
    assert (
        "| BNN-KL-PPO | Hopper-v4 | fig2 | 0, 0, 0 | not tuned yet (5 of 12 trials stored) | – | "
        "`python benchmark/tune.py BNN-KL-PPO --env-id Hopper-v4 --budget local` |"
    ) in text
    assert "| BNN-PPO | CartPole-v1 | fig5 | – | not tuned yet (no study stored) |" in text
