"""Each comparison decided at its sentence's horizon, from hand-made curves: Figure 5's "unstable after
2e6 steps" found in a decline after 2M and not in one before it; a comparison with runs only below
its horizon reads "not tested at the paper's horizon"; a budget's runs stored from learning.py
summaries read without running anything."""

import contextlib
import dataclasses
import io
import json
import os
import re
import sys

import numpy as np
import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmark"))

import adopt  # noqa: E402
import reproduce  # noqa: E402
import runner  # noqa: E402
from claims import BUDGETS, CLAIMS, UNSTABLE, core_hours  # noqa: E402

FIG5 = CLAIMS["fig5"]
EVERY = 500  # steps between the episodes of a hand-made curve
REPS = 200  # bootstrap resamples: enough for curves this far apart, and seconds


@pytest.fixture(autouse=True)
def few_resamples(monkeypatch):
    for name in ("long", "local"):
        monkeypatch.setitem(BUDGETS, name, dataclasses.replace(BUDGETS[name], reps=REPS))


def curve(total, level, seed):
    """An episode every EVERY steps, its return level(step) give or take 5."""
    rng = np.random.default_rng(seed)
    return [[s, round(float(level(s) + rng.uniform(-5, 5)), 3)] for s in range(EVERY, total + 1, EVERY)]


def store_runs(results, budget, arm, level, seeds=(1, 2, 3)):
    for r in runner.runs_of(FIG5, BUDGETS[budget], ["paper"]):
        if r.arm == arm and r.seed in seeds:
            result = dict(
                spec=r.spec(), command="python ...", curve=curve(BUDGETS[budget].steps_for("fig5", r.env_id), level, r.seed)
            )
            runner.store(result, r, str(results))


def analyse(results, budget):
    fig = results / "fig5" / budget / "paper.png"
    fig.parent.mkdir(parents=True, exist_ok=True)
    return reproduce.analyse(FIG5, BUDGETS[budget], "paper", str(results), str(fig))


def unstable(a):
    rows = [t for t in a["tests"] if t["says"] == UNSTABLE]
    assert len(rows) == 2  # the 500k windows and the lowest running mean of 100 episodes
    return rows


def test_a_decline_after_2m_is_found(tmp_path):
    store_runs(tmp_path, "long", "PPO", lambda s: 480 if s < 2_000_000 else 380)
    a = analyse(tmp_path, "long")
    for t in unstable(a):
        assert t["at_horizon"] and t["verdict"] == "holds", t
    assert os.path.isfile(a["seeds_figure"])  # every seed's running mean, drawn for runs of 1M steps or more
    assert [round(m) for m in a["windows"][0]["means"]] == [480, 480, 480, 380, 380]


def test_a_decline_before_2m_that_is_over_by_2m_is_not(tmp_path):
    store_runs(tmp_path, "long", "PPO", lambda s: 380 if 1_200_000 <= s < 1_800_000 else 480)
    for t in unstable(analyse(tmp_path, "long")):
        assert t["at_horizon"] and t["verdict"] != "holds", t


def test_runs_only_below_the_horizon_read_not_tested(tmp_path):
    # At 100k, FWVPO far below PPO: at its horizon that would not hold; here it is not tested.
    store_runs(tmp_path, "local", "PPO", lambda s: 480)
    store_runs(tmp_path, "local", "FWVPO", lambda s: 100)
    local = analyse(tmp_path, "local")
    final = next(t for t in local["tests"] if t["says"] == "(reported) FWVPO against PPO")
    assert "= 0.00 [0.00, 0.00]" in final["text"]  # the statistic is computed on what there is
    assert final["verdict"] == reproduce.NOT_TESTED and not final["at_horizon"] and final["horizon"] == 3_000_000
    for t in unstable(local):  # no step after 2M at all
        assert t["verdict"] == reproduce.NOT_TESTED
    assert local["verdict"] == reproduce.NOT_TESTED
    report = tmp_path / "R.md"
    reproduce.report(str(report), [local], str(tmp_path))
    text = report.read_text()
    assert "does not hold" not in text.replace("does not hold when it lies below", "")
    assert f"| fig5 | Figure 5 | paper | **{reproduce.NOT_TESTED}** |" in text
    # With long runs of PPO and FWVPO too, what they decide is decided at long, BNN-PPO's still at local.
    store_runs(tmp_path, "local", "BNN-PPO", lambda s: 300)
    store_runs(tmp_path, "long", "PPO", lambda s: 480 if s < 2_000_000 else 380)
    store_runs(tmp_path, "long", "FWVPO", lambda s: 470)
    chosen = reproduce.decided([analyse(tmp_path, "long"), analyse(tmp_path, "local")])[("fig5", "paper")]
    assert {t["budget"] for t in chosen if t["says"] == UNSTABLE} == {"long"}
    assert next(t for t in chosen if t["says"] == "(reported) FWVPO against PPO")["budget"] == "long"
    slow = next(t for t in chosen if t["says"] == "BNN-PPO had a slow convergence rate compared with PPO")
    assert slow["budget"] == "local" and slow["verdict"] == reproduce.NOT_TESTED


def summary(tmp_path, script, total, extra, level, name):
    seeds = {
        str(s): dict(run_dir=f"runs/x__{s}", episodes=total // EVERY, last=0.0, curve=curve(total, level, s), commit=f"c{s}")
        for s in (1, 2, 3)
    }
    path = tmp_path / name
    path.write_text(
        json.dumps(dict(script=script, env_id="CartPole-v1", total_timesteps=total, extra=extra, seeds=seeds, complete=True))
    )
    return str(path)


def test_a_summary_is_stored_only_as_the_run_its_arm_would_make(tmp_path):
    results = tmp_path / "results"
    long = BUDGETS["long"]
    ok = summary(tmp_path, "ppo.py", 3_000_000, ["--save-model"], lambda s: 480, "ppo_CartPole-v1_a.json")
    with pytest.raises(ValueError, match="records no base"):
        adopt.adopt(ok, long, str(results))
    for extra, total in ((["--alpha-prior", "0"], 3_000_000), ([], 1_000_000), (["--paper-obs-noise"], 3_000_000)):
        other = summary(tmp_path, "ppo.py", total, extra, lambda s: 480, "ppo_CartPole-v1_b.json")
        with pytest.raises(ValueError, match="is no run"):
            adopt.adopt(other, long, str(results), "paper", claim="fig5")
    cleanrl = summary(tmp_path, "ppo.py", 3_000_000, ["--base", "cleanrl"], lambda s: 480, "ppo_CartPole-v1_d.json")
    assert {r.name for r in adopt.adopt(cleanrl, long, str(results), "paper")[1]} == {
        f"cleanrl__CartPole-v1__ppo__seed{s}" for s in (1, 2, 3)
    }
    written, found = adopt.adopt(ok, long, str(results), "paper")
    assert len(written) == 3 and {(r.claim, r.arm) for r in found} == {("fig5", "PPO")}
    res = runner.load(found[0], str(results))
    assert res["missing_outputs"] == ["--eval-variants"] and res["source"].endswith("ppo_CartPole-v1_a.json")
    assert res["commit"] == f"c{found[0].seed}" and res["versions"] == {}  # as the summary recorded them
    noprior = summary(
        tmp_path, "fwvpo_ppo.py", 3_000_000, ["--alpha-prior", "0"], lambda s: 480, "fwvpo_ppo_CartPole-v1_c.json"
    )
    assert {(r.claim, r.arm) for r in adopt.adopt(noprior, long, str(results), "paper")[1]} == {
        ("fig8", "no prior (alpha-prior 0)")
    }


def test_the_long_budgets_stored_runs_are_read_without_running_anything(tmp_path, monkeypatch):
    results = tmp_path / "results"
    late = summary(tmp_path, "ppo.py", 3_000_000, [], lambda s: 480 if s < 2_000_000 else 380, "ppo_CartPole-v1_l.json")
    adopt.adopt(late, BUDGETS["long"], str(results), "paper")

    def refuse(*args, **kwargs):
        raise AssertionError("a run was started")

    monkeypatch.setattr(runner, "run_local", refuse)
    monkeypatch.setattr(runner, "run_ray", refuse)
    monkeypatch.setattr(runner, "execute", refuse)
    report = results / "R.md"
    texts = []
    for _ in range(2):
        out = io.StringIO()
        with contextlib.redirect_stdout(out):
            rc = reproduce.main(
                ["fig5", "--budget", "long", "--no-run", "--results-dir", str(results), "--report", str(report)]
            )
        # the grid's size depends on the tuning studies finished (each adds its arm's `tuned` variant)
        grid = re.search(r"fig5 at budget long: (\d+) runs, 3 stored, (\d+) to run", out.getvalue())
        assert rc == 0 and grid and int(grid[1]) - 3 == int(grid[2]) and "ran 0 runs" in out.getvalue()
        texts.append(report.read_bytes())
    assert texts[0] == texts[1]  # the same results, the same report, byte for byte
    text = texts[0].decode()
    assert "## fig5: Figure 5, budget `long`, base `paper`" in text and f"3 of {grid[1]} runs stored" in text
    assert (
        "![fig5, every seed](fig5/long/paper_seeds.png)" in text and (results / "fig5" / "long" / "paper_seeds.png").is_file()
    )
    assert f"| {UNSTABLE} | CartPole-v1 | `long` (3M steps) | P(PPO on each 500k window's mean, 500k–1M > " in text
    assert "`python benchmark/reproduce.py fig5 --budget long --ray auto`" in text


def test_a_variants_comparison_on_runs_without_the_evaluations_says_so_and_is_decided_where_they_are(tmp_path):
    fig7 = CLAIMS["fig7"]
    names = ["original", "v1", "v2", "v3", "v4", "v5"]
    for budget in ("long", "local"):
        for r in runner.runs_of(fig7, BUDGETS[budget], ["paper"]):
            ev = {n: dict(mean=400.0 - 10 * j + r.seed) for j, n in enumerate(names)}
            if budget == "long" and r.arm == "PPO":
                ev = {"original": ev["original"]}  # trained without --eval-variants
            runner.store(
                dict(spec=r.spec(), command="python ...", curve=curve(1000, lambda s: 400, r.seed), eval=ev), r, str(tmp_path)
            )
    a = {}
    for budget in ("long", "local"):
        fig = tmp_path / "fig7" / budget / "paper.png"
        fig.parent.mkdir(parents=True, exist_ok=True)
        a[budget] = reproduce.analyse(fig7, BUDGETS[budget], "paper", str(tmp_path), str(fig))
    three = 3 * core_hours("ppo.py", "CartPole-v1", 3_000_000)  # the cost of training them again
    assert a["long"]["no_variants"] == [("CartPole-v1", "PPO", 3, [], three)] and three > 0
    rows = [t for t in a["long"]["tests"] if t["decides"]]
    assert [t["env"] for t in rows] == [f"CartPole-v1, {n}" for n in names[1:]]
    for t in rows:
        assert "not computed: PPO's runs of 3M steps" in t["text"] and t["seeds"] == 0 and t["verdict"] == "inconclusive"
    chosen = reproduce.decided([a["long"], a["local"]])[("fig7", "paper")]
    assert {t["budget"] for t in chosen} == {"local"} and all(t["seeds"] >= reproduce.MIN_SEEDS for t in chosen)
    report = tmp_path / "R.md"
    reproduce.report(str(report), [a["long"], a["local"]], str(tmp_path))
    assert (
        "Stored without the variants' evaluation (trained without `--eval-variants`), so not compared: PPO on CartPole-v1 "
        f"(3 runs). Their comparisons need those trainings rerun with `--save-model --eval-variants`, about {three:.1f} "
        "core-hours." in report.read_text()
    )
