import json
import math
import os
import shutil

import pytest

from benchmark import tune
from benchmark.tuned import tuned_flags

PEAK = 0.03  # the fake training's best coefficient
ENV = "CartPole-v1"

# A training whose return is a known function of --coef: it rises over the run to a height that
# peaks at PEAK, logged as the scripts log it; each call is written to calls.txt.
FAKE = f"""
import argparse, math, os, sys, time
from tensorboard.compat.proto.event_pb2 import Event
from tensorboard.compat.proto.summary_pb2 import Summary
from tensorboard.summary.writer.event_file_writer import EventFileWriter

p = argparse.ArgumentParser()
for flag in ("--env-id", "--exp-name"):
    p.add_argument(flag)
p.add_argument("--seed", type=int)
p.add_argument("--total-timesteps", type=int)
p.add_argument("--coef", type=float, default=1.0)
p.add_argument("--delay", type=float, default=float(os.environ.get("FAKE_DELAY", "0.15")))
a, _ = p.parse_known_args()
with open("calls.txt", "a") as f:
    f.write(" ".join(sys.argv[1:]) + "\\n")
w = EventFileWriter(f"runs/{{a.env_id}}__{{a.exp_name}}__{{a.seed}}__{{int(time.time())}}")
height = 100 * math.exp(-((math.log10(a.coef) - math.log10({PEAK})) ** 2)) + a.seed % 3
for step in range(25, a.total_timesteps + 1, 25):
    r = height * step / a.total_timesteps
    w.add_event(Event(step=step, wall_time=time.time(), summary=Summary(value=[Summary.Value(tag="charts/episodic_return", simple_value=r)])))
    if step % 100 == 0:
        w.flush()
        time.sleep(a.delay)
w.close()
"""

ARM = tune.TuneArm("Fake", "fake_train.py", ("--fixed", "1"), (tune.Param("--coef", 1e-3, 10.0, 1.0),))
BUDGET = tune.TuneBudget("test", steps=400, seeds=(101, 102), trials=10, window=5, grid=4, poll_s=0.02)


@pytest.fixture
def fake(tmp_path):
    code = tmp_path / "code"
    code.mkdir()
    (code / "fake_train.py").write_text(FAKE)
    # a Ray task runs the shipped code's runner, which reads each run's mechanism numbers with its mechanism.py
    shutil.copytree(
        os.path.dirname(tune.__file__), code / "benchmark", ignore=shutil.ignore_patterns("results", "__pycache__")
    )
    work = tmp_path / "work"
    work.mkdir()
    return dict(code_root=str(code), work_dir=str(work), results_dir=str(tmp_path / "results"))


def _calls(fake):
    path = os.path.join(fake["work_dir"], "calls.txt")
    return open(path).read().splitlines() if os.path.isfile(path) else []


def _height(coef, seed):
    return 100 * math.exp(-((math.log10(coef) - math.log10(PEAK)) ** 2)) + seed % 3


def _check_found(summary):
    best = summary["best"]
    coef = float(best["flags"][best["flags"].index("--coef") + 1])
    assert abs(math.log10(coef / PEAK)) < 0.35, summary["trials"]
    assert summary["complete"] and summary["trials_stored"] == BUDGET.trials
    done = [r for r in summary["trials"] if r["state"] == "complete"]
    assert best["score"] == max(r["score"] for r in done)
    # the default values are the first trial
    assert summary["trials"][0]["flags"] == ["--coef", "1"]


def test_finds_the_peak_locally_then_runs_nothing_new(fake):
    summary = tune.tune(ARM, ENV, BUDGET, verbose=False, **fake)
    _check_found(summary)
    calls = _calls(fake)
    assert len(calls) <= BUDGET.trials * len(BUDGET.seeds)
    assert all("--seed 101" in c or "--seed 102" in c for c in calls)
    # the pruner stopped some trials part-way, and it was fed the running score
    pruned = [r for r in summary["trials"] if r["state"] == "pruned"]
    assert pruned and all(len(r["running_score"]) < BUDGET.grid and r["score"] is None for r in pruned)
    assert any(max(r["steps_run"]) < BUDGET.steps for r in pruned)
    assert all(len(r["running_score"]) == BUDGET.grid for r in summary["trials"] if r["state"] == "complete")
    with open(tune.study_paths(fake["results_dir"], "test", "paper", ENV, "fake")[1]) as f:
        assert json.load(f) == summary
    again = tune.tune(ARM, ENV, BUDGET, verbose=False, **fake)
    assert _calls(fake) == calls
    assert again == summary


def test_the_score_is_the_auc_over_the_tuning_seeds(fake):
    budget = tune.TuneBudget("test", steps=400, seeds=(101, 102), trials=1, window=5, grid=4, poll_s=0.02)
    summary = tune.tune(ARM, ENV, budget, verbose=False, **fake)
    (row,) = summary["trials"]
    # the fake's return at step s is height * s / 400, one episode every 25 steps; the score at each
    # grid step (100, 200, 300, 400) the mean of the last 5 episodes at or before it
    expected = {}
    for seed in (101, 102):
        h = _height(1.0, seed)
        last5 = [[s for s in range(25, 401, 25) if s <= t][-5:] for t in (100, 200, 300, 400)]
        expected[seed] = sum(sum(h * s / 400 for s in steps) / len(steps) for steps in last5) / 4
    assert row["seed_scores"] == {str(s): pytest.approx(v, abs=1e-3) for s, v in expected.items()}
    assert row["score"] == pytest.approx(sum(expected.values()) / 2, abs=1e-3)
    assert summary["objective"] == tune.OBJECTIVE
    assert summary["seeds"] == [101, 102] and summary["steps"] == 400


def test_finds_the_peak_on_a_local_ray_instance(fake, monkeypatch):
    pytest.importorskip("ray")
    monkeypatch.setenv("RAY_AUTH_MODE", "disabled")
    monkeypatch.setenv("FAKE_DELAY", "0.02")
    budget = tune.TuneBudget(**{**BUDGET.__dict__, "seeds": (101,)})
    local = tune.tune(ARM, ENV, budget, verbose=False, **dict(fake, results_dir=fake["results_dir"] + "_local"))
    on_ray = tune.tune(ARM, ENV, budget, ray_address="local", jobs=1, verbose=False, **fake)
    _check_found(on_ray)
    # the same sampler and pruner on the same scores: the same trials, wherever they ran
    assert [(r["flags"], r["state"], r["score"]) for r in on_ray["trials"]] == [
        (r["flags"], r["state"], r["score"]) for r in local["trials"]
    ]


def test_an_interrupted_trial_runs_again_with_its_values(fake):
    import optuna
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    journal = tune.study_paths(fake["results_dir"], "test", "paper", ENV, "fake")[0]
    budget = tune.TuneBudget("test", steps=400, seeds=(101,), trials=2, window=5, grid=4, poll_s=0.02)
    tune.tune(ARM, ENV, tune.TuneBudget(**{**budget.__dict__, "trials": 1}), verbose=False, **fake)
    study = optuna.load_study(study_name="paper__CartPole-v1__fake__test", storage=JournalStorage(JournalFileBackend(journal)))
    dist = {"coef": optuna.distributions.FloatDistribution(1e-3, 10.0, log=True)}
    # values of their own, which no sampled trial shares: a draw that formats as the default's "1" would count twice
    study.enqueue_trial({"coef": 0.0271})
    left = study.ask(dist)  # a stopped invocation's
    before = len(_calls(fake))
    summary = tune.tune(ARM, ENV, budget, verbose=False, **fake)
    states = [(r["state"], r["flags"]) for r in summary["trials"]]
    coef = tune._fmt(left.params["coef"])
    assert states[1] == ("fail", None) and summary["trials"][1]["error"] == tune.INTERRUPTED
    assert states[2][0] in ("complete", "pruned") and states[2][1] == ["--coef", coef]
    assert len(_calls(fake)) == before + 1 and summary["trials_stored"] == 2 and summary["complete"]
    # A Ctrl-C inside a trial leaves it failed with no error (Optuna's record): it runs again too, once.
    study.enqueue_trial({"coef": 0.0314})
    stopped = study.ask(dist)
    study.tell(stopped, state=optuna.trial.TrialState.FAIL)
    summary = tune.tune(ARM, ENV, tune.TuneBudget(**{**budget.__dict__, "trials": 3}), verbose=False, **fake)
    again = [r for r in summary["trials"] if r["flags"] == ["--coef", tune._fmt(stopped.params["coef"])]]
    assert len(again) == 1 and again[0]["state"] in ("complete", "pruned") and len(_calls(fake)) == before + 2
    assert summary["trials_stored"] == 3
    tune.tune(ARM, ENV, tune.TuneBudget(**{**budget.__dict__, "trials": 3}), verbose=False, **fake)
    assert len(_calls(fake)) == before + 2  # nothing new, and the stopped trial not queued again


def test_tuning_and_evaluation_seeds_are_disjoint():
    from benchmark.claims import BUDGETS

    verdict_seeds = {s for b in BUDGETS.values() for s in b.all_seeds()}
    assert verdict_seeds and not verdict_seeds & set(tune.TUNE_SEEDS)
    for name in ("local", "smoke"):
        for label in tune.SPACES:
            arm = tune.tune_arm(label, ENV)
            assert not verdict_seeds & set(tune.tune_budget(name, ENV, arm).seeds)


def test_a_stored_choice_is_read_back_as_flags(fake):
    assert tuned_flags("Fake", ENV, "test", results_dir=fake["results_dir"]) is None
    budget = tune.TuneBudget("test", steps=400, seeds=(101,), trials=3, window=5, grid=4, poll_s=0.02)
    tune.tune(ARM, ENV, tune.TuneBudget(**{**budget.__dict__, "trials": 2}), verbose=False, **fake)
    summary = tune.tune(ARM, ENV, budget, verbose=False, **fake)
    flags = tuned_flags("Fake", ENV, "test", results_dir=fake["results_dir"])
    assert flags == tuple(summary["best"]["flags"])
    best = max((r for r in summary["trials"] if r["state"] == "complete"), key=lambda r: r["score"])
    assert flags == ("--coef", best["flags"][1])
    assert tuned_flags("Fake", "Acrobot-v1", "test", results_dir=fake["results_dir"]) is None
    # a study short of its trials gives no choice
    tune.tune(ARM, ENV, tune.TuneBudget(**{**budget.__dict__, "name": "short", "trials": 1}), verbose=False, **fake)
    path = tune.study_paths(fake["results_dir"], "short", "paper", ENV, "fake")[1]
    with open(path) as f:
        short = json.load(f)
    short["trials_target"], short["complete"] = 5, False
    with open(path, "w") as f:
        json.dump(short, f)
    assert tuned_flags("Fake", ENV, "short", results_dir=fake["results_dir"]) is None


def test_every_arm_searches_its_scripts_flags_on_the_same_budget():
    import dataclasses
    import importlib

    from benchmark.claims import ALL_SIX

    budgets = set()
    for label, space in tune.SPACES.items():
        for env_id in (ENV, "Hopper-v4"):
            arm = tune.tune_arm(label, env_id)
            fields = {f.name: f.default for f in dataclasses.fields(importlib.import_module(arm.script[:-3]).Args)}
            # trial 0 is the claims' `default` variant: the script's defaults, or the values before tuning
            # that the variant passes where the script's defaults are already tuned ones
            passed = _pairs(next(a for a in ALL_SIX if a.label == label).flags_for(env_id))
            assert "--learning-rate-sigma" in [p.flag for p in space]
            for p in space:
                name = p.flag[2:].replace("-", "_")
                assert name in fields, (arm.script, p.flag)
                assert (float(passed[p.flag]) if p.flag in passed else fields[name]) in (None, p.default), (arm.script, p.flag)
                assert p.low <= p.default / 1000 and p.high >= p.default * 10
            b = tune.tune_budget("local", env_id, arm)
            budgets.add((env_id, b.steps, b.seeds, b.trials, b.window, b.grid))
    assert budgets == {(ENV, 100_000, (101, 102, 103), 12, 20, 20), ("Hopper-v4", 300_000, (101, 102, 103), 12, 20, 20)}


def _pairs(flags):
    return dict(zip(flags[::2], flags[1::2]))


def test_fwvpo_continuous_defaults_let_sigma_learn_its_help_gives_hoppers_tuned_values_and_its_default_arm_the_values_before():
    import dataclasses
    import re

    import fwvpo_continuous
    import fwvpo_ppo
    from benchmark import reproduce, runner
    from benchmark.claims import BUDGETS, CLAIMS, FWVPO_UNTUNED

    def defaults(script, flags):
        args = dataclasses.asdict(script.Args())
        return {f: args[f[2:].replace("-", "_")] for f in flags}

    chosen = {f: float(v) for f, v in _pairs(tuned_flags("FWVPO", "Hopper-v4")).items()}
    assert set(chosen) == {p.flag for p in tune.SPACES["FWVPO"]}
    # the values at which sigma learns and the terms act on Hopper-v4 (benchmark/results/README.md)
    acting = {"--alpha-old": 1.0, "--alpha-prior": 0.01, "--alpha-marginal": 0.1, "--learning-rate-sigma": 0.01}
    assert defaults(fwvpo_continuous, chosen) == acting != chosen
    # --help offers the study's choice, value for value: the docstring under alpha_old, which tyro shows
    import ast

    tree = ast.parse(open(fwvpo_continuous.__file__).read())
    body = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Args").body
    i = next(k for k, n in enumerate(body) if isinstance(n, ast.AnnAssign) and n.target.id == "alpha_old")
    offered = re.search(r"300k-tuned option[^:]*: ((?:--[a-z-]+ [0-9.e-]+ ?){4})", body[i + 1].value.value)
    assert offered and {f: float(v) for f, v in _pairs(tuple(offered.group(1).split())).items()} == chosen
    # The values before tuning: the study's trial 0, fwvpo_ppo.py's defaults (CartPole-v1's study is
    # not adopted as defaults), and what MuJoCo's `default` FWVPO passes.
    before = {f: float(v) for f, v in _pairs(FWVPO_UNTUNED).items()}
    assert before == {p.flag: p.default for p in tune.SPACES["FWVPO"]} == defaults(fwvpo_ppo, before)
    assert before != chosen and before != acting
    runs = {r.arm: r.args for r in runner.runs_of(CLAIMS["fig2"], BUDGETS["local"], ["paper"]) if r.seed == 1}
    assert {f: float(v) for f, v in _pairs(runs["FWVPO"]).items() if f in before} == before
    # the tuned arm passes the study's choice
    assert [a for a in runs["FWVPO (tuned)"] if a in before] == list(chosen)
    tuned = _pairs(runs["FWVPO (tuned)"])
    assert {f: float(tuned[f]) for f in chosen} == chosen
    classic = [r.args for r in runner.runs_of(CLAIMS["fig5"], BUDGETS["local"], ["paper"]) if r.arm == "FWVPO"]
    assert classic and not any(f in args for args in classic for f in before)
    # and the report says so
    assert f"its `default` variant passes the values before tuning, `{' '.join(FWVPO_UNTUNED)}`" in "\n".join(
        reproduce.tuning_lines()
    )
