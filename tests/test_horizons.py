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

import numpy as np
import pytest

from benchmark import adopt, reproduce, runner
from benchmark.claims import BUDGETS, CLAIMS, FIXED_NOISE, LEARNED_SIGMA, UNSTABLE, core_hours

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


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


def command(run):
    return f"python {run.script} {' '.join(run.args)}"


def store_runs(results, budget, arm, level, seeds=(1, 2, 3)):
    for r in runner.runs_of(FIG5, BUDGETS[budget], ["paper"]):
        if r.arm == arm and r.seed in seeds:
            result = dict(
                spec=r.spec(), command=command(r), curve=curve(BUDGETS[budget].steps_for("fig5", r.env_id), level, r.seed)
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
    assert "does not hold" not in text.replace("does not hold when its interval", "")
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
        for r in (r for r in runner.runs_of(fig7, BUDGETS[budget], ["paper"]) if r.seed <= 3):  # every arm's first 3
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
    above_ppo = "FWVPO higher than PPO on the variants"
    rows = [t for t in a["long"]["tests"] if t["decides"] and t["says"] == above_ppo]
    assert [t["env"] for t in rows] == [f"CartPole-v1, {n}" for n in names[1:]]
    for t in rows:
        assert "not computed: PPO's runs of 3M steps" in t["text"] and t["seeds"] == 0 and t["verdict"] == "inconclusive"
    chosen = reproduce.decided([a["long"], a["local"]])[("fig7", "paper")]
    assert {t["budget"] for t in chosen if t["says"] == above_ppo} == {"local"}
    assert all(t["seeds"] >= reproduce.MIN_SEEDS for t in chosen)
    # FWVPO's own stability is read on FWVPO alone, so at 3M: each variant 10j below its original env in
    # every seed (3 against 3 completely separated, p = 0.05 for below) is materially worse
    own = [t for t in chosen if t["says"].startswith("FWVPO was still very stable") and t["decides"]]
    assert [t["env"] for t in own] == [f"CartPole-v1, {n}" for n in names[1:]]
    for t in own:
        assert t["budget"] == "long" and t["at_horizon"] and t["verdict"] == "does not hold", t
        assert "P(FWVPO on eval > FWVPO on eval on the original env) = 0.00" in t["text"] and "0.05 for below" in t["text"]
    report = tmp_path / "R.md"
    reproduce.report(str(report), [a["long"], a["local"]], str(tmp_path))
    assert (
        "Stored without the variants' evaluation (trained without `--eval-variants`), so not compared: PPO on CartPole-v1 "
        f"(3 runs). Their comparisons need those trainings rerun with `--save-model --eval-variants`, about {three:.1f} "
        "core-hours." in report.read_text()
    )


def store_claim_runs(results, claim, budget, arm, level, extra=None):
    for r in runner.runs_of(claim, BUDGETS[budget], ["paper"]):
        if r.arm == arm:
            total = BUDGETS[budget].steps_for(claim.name, r.env_id)
            result = dict(spec=r.spec(), command=command(r), curve=curve(total, level, r.seed), **(extra or {}))
            runner.store(result, r, str(results))


def test_a_comparison_whose_horizon_the_paper_does_not_state_is_decided_at_the_longest_budget_stored(tmp_path):
    fig2 = CLAIMS["fig2"]
    says = "(reported) FWVPO against PPO"

    def rows(budget):
        fig = tmp_path / "fig2" / budget / "paper.png"
        fig.parent.mkdir(parents=True, exist_ok=True)
        a = reproduce.analyse(fig2, BUDGETS[budget], "paper", str(tmp_path), str(fig))
        return a, next(t for t in a["tests"] if t["says"] == says)

    for arm in ("PPO", "FWVPO"):
        store_claim_runs(tmp_path, fig2, "local", arm, lambda s: 800 if arm == "PPO" else 100)
    local, row = rows("local")
    # MuJoCo's total steps are not in the paper: with 300k the longest stored, 300k decides
    assert not row["stated"] and row["horizon"] == 300_000 and row["at_horizon"] and row["verdict"] == "does not hold"
    for arm in ("PPO", "FWVPO"):
        store_claim_runs(tmp_path, fig2, "long", arm, lambda s: 800)
    local, row = rows("local")
    assert row["horizon"] == 1_000_000 and not row["at_horizon"] and row["verdict"] == reproduce.LONGER
    long, at_long = rows("long")
    assert at_long["at_horizon"] and at_long["verdict"] == "inconclusive"  # level at 1M
    chosen = reproduce.decided([long, local])[("fig2", "paper")]
    assert next(t for t in chosen if t["says"] == says)["budget"] == "long"
    report = tmp_path / "R.md"
    reproduce.report(str(report), [long, local], str(tmp_path))
    text = report.read_text()
    assert "(horizon not stated by the paper; decided at 1M, the longest budget stored) (reported only) |" in text
    assert "decided at 1M, the longest budget stored; runs here of 300k steps) (reported only) |" in text
    # a convergence rate's horizon is its own 500k, stated whatever the env
    rate = next(t for t in fig2.tests if t.score == "auc")
    assert (
        rate.horizon("fig2", "Hopper-v4") == 500_000
        and next(t for t in fig2.tests if t.says == says).horizon("fig2", "Hopper-v4") is None
    )


def test_the_controls_summaries_are_stored_as_fig5s_control_arms(tmp_path):
    results = tmp_path / "results"
    terms = ["--alpha-old", "0", "--alpha-prior", "0", "--alpha-marginal", "0"]
    outputs = ["--save-model", "--eval-variants"]
    fixed = summary(
        tmp_path,
        "fwvpo_ppo.py",
        3_000_000,
        ["--base", "paper", *terms, "--learning-rate-sigma", "0", *outputs],
        lambda s: 480,
        "fwvpo_ppo_CartPole-v1_ctrl_fixednoise3m.json",
    )
    assert {(r.claim, r.arm) for r in adopt.adopt(fixed, BUDGETS["long"], str(results))[1]} == {("fig5", FIXED_NOISE.label)}
    learned = summary(
        tmp_path,
        "fwvpo_ppo.py",
        3_000_000,
        ["--base", "paper", *terms, *outputs],
        lambda s: 480,
        "fwvpo_ppo_CartPole-v1_l.json",
    )
    assert {(r.claim, r.arm) for r in adopt.adopt(learned, BUDGETS["long"], str(results))[1]} == {
        ("fig5", LEARNED_SIGMA.label)
    }
    # σ frozen with a term still on is neither
    partial = summary(
        tmp_path,
        "fwvpo_ppo.py",
        3_000_000,
        ["--base", "paper", "--alpha-old", "0", "--learning-rate-sigma", "0"],
        lambda s: 480,
        "fwvpo_ppo_CartPole-v1_p.json",
    )
    with pytest.raises(ValueError, match="is no run"):
        adopt.adopt(partial, BUDGETS["long"], str(results), claim="fig5")


def numbers(sigma, share):
    """A stored run's mechanism numbers: sigma's change `sigma` at 3M (spread sigma / 2), each term's share constant."""
    return dict(
        mechanism=dict(
            source="logged",
            sigma_change=[[1000, 0.0, 0.0], [3_000_000, sigma, sigma / 2]],
            share={name: [[1000, v], [3_000_000, v]] for name, v in share.items()},
        )
    )


def mechanism_report(tmp_path, analyses):
    report = tmp_path / "R.md"
    reproduce.report(str(report), analyses, str(tmp_path))
    text = report.read_text()
    return text[text.index("## The mechanism at 3M") : text.index("## Tuned and default values")]


def test_the_mechanism_comparisons_not_run_say_what_is_left_and_run_ones_their_statistic(tmp_path):
    store_runs(tmp_path, "long", "PPO", lambda s: 480 if s < 2_000_000 else 380)
    store_runs(tmp_path, "long", "FWVPO", lambda s: 470)
    text = mechanism_report(tmp_path, [analyse(tmp_path, "long")])
    hours = 3 * core_hours("fwvpo_ppo.py", "CartPole-v1", 3_000_000)
    assert (
        f"- {FIXED_NOISE.label}, seeds 1, 2, 3: about {hours:.1f} core-hours; `python benchmark/learning.py --script "
        "fwvpo_ppo.py --env-id CartPole-v1 --total-timesteps 3000000 --tag ctrl_fixednoise3m --seeds 1 2 3 --jobs 2 -- "
        "--base paper --alpha-old 0 --alpha-prior 0 --alpha-marginal 0 --learning-rate-sigma 0 --save-model --eval-variants`, "
        "then `python benchmark/adopt.py benchmark/results/fwvpo_ppo_CartPole-v1_ctrl_fixednoise3m.json --budget long`."
    ) in text
    assert f"| does weight noise alone keep the late level? | P({FIXED_NOISE.label} > PPO) on each 500k window's mean" in text
    assert text.count("| not run yet |") == 12  # six questions, two statistics each
    assert "- BNN-W-PPO, seeds 1, 2, 3" in text and "- fBNN-KL-PPO, seeds 1, 2, 3" in text
    assert (
        "- PPO, seeds 4 and 5" not in text and "- PPO, seeds 4, 5: about" in text and "--tag paper3m_s45 --seeds 4 5" in text
    )
    # fixed weight noise stored, level after 2M where PPO falls: its comparison with PPO is computed
    store_runs(tmp_path, "long", FIXED_NOISE.label, lambda s: 470)
    text = mechanism_report(tmp_path, [analyse(tmp_path, "long")])
    computed = [line for line in text.splitlines() if line.startswith("| does weight noise alone keep the late level? |")]
    assert len(computed) == 2 and all("= 1.00 [1.00, 1.00] (greater), 3 against 3 seeds" in line for line in computed)
    assert all("p = 0.05 for above" in line and line.endswith("| holds |") for line in computed)
    assert text.count("| not run yet |") == 8 and "--tag ctrl_fixednoise3m" not in text
    # FWVPO at 470 throughout, level with fixed weight noise: its comparison is computed, and not a "holds"
    together = [line for line in text.splitlines() if line.startswith("| do a learned sigma and the W terms together add")]
    assert len(together) == 2 and all("3 against 3 seeds" in line and not line.endswith("| holds |") for line in together)
    # PPO's and FWVPO's seeds at this budget are 1-5, the others' 1-3: PPO's seeds 4 and 5 stored, its comparisons
    # read 3 against 5 seeds and reach 1/56; FWVPO's 4 and 5 are still left, under their own tag
    assert {r.seed for r in runner.runs_of(FIG5, BUDGETS["long"], ["paper"]) if r.arm == "PPO"} == {1, 2, 3, 4, 5}
    assert {r.seed for r in runner.runs_of(FIG5, BUDGETS["long"], ["paper"]) if r.arm == "fBNN-KL-PPO"} == {1, 2, 3}
    store_runs(tmp_path, "long", "PPO", lambda s: 480 if s < 2_000_000 else 380, seeds=(4, 5))
    text = mechanism_report(tmp_path, [analyse(tmp_path, "long")])
    computed = [line for line in text.splitlines() if line.startswith("| does weight noise alone keep the late level? |")]
    assert len(computed) == 2 and all("3 against 5 seeds" in line and "p = 0.018 for above" in line for line in computed)
    assert "the least exact p of 5 seeds against 3 is 1/56, of 5 against 5 1/252" in text
    assert "- PPO, seeds" not in text and (
        "- FWVPO, seeds 4, 5: about" in text and "adopt.py benchmark/results/fwvpo_ppo_CartPole-v1_paper3m_s45.json" in text
    )


def test_what_each_arm_is_comes_from_its_stored_numbers(tmp_path):
    store_runs(tmp_path, "long", "PPO", lambda s: 480)
    store_claim_runs(tmp_path, FIG5, "long", FIXED_NOISE.label, lambda s: 470, numbers(0.0, {"old": 0.0}))
    store_claim_runs(tmp_path, FIG5, "long", "FWVPO", lambda s: 470, numbers(0.4, {"old": 0.2, "prior": 0.01}))
    store_runs(tmp_path, "long", "BNN-PPO", lambda s: 470)  # stored before the numbers existed
    # fig8's FWVPO is the same training (one summary adopted under both claims): listed once, under fig5
    fig8 = CLAIMS["fig8"]
    fig5_commands = {r.seed: command(r) for r in runner.runs_of(FIG5, BUDGETS["long"], ["paper"]) if r.arm == "FWVPO"}
    for r in runner.runs_of(fig8, BUDGETS["long"], ["paper"]):
        if r.arm == "FWVPO":
            result = dict(spec=r.spec(), command=fig5_commands[r.seed], curve=curve(3_000_000, lambda s: 470, r.seed))
            runner.store(result, r, str(tmp_path))
    store_claim_runs(tmp_path, fig8, "long", "no prior (alpha-prior 0)", lambda s: 470)
    fig = tmp_path / "fig8" / "long" / "paper.png"
    fig.parent.mkdir(parents=True, exist_ok=True)
    at_fig8 = reproduce.analyse(fig8, BUDGETS["long"], "paper", str(tmp_path), str(fig))
    report = tmp_path / "R.md"
    reproduce.report(str(report), [analyse(tmp_path, "long"), at_fig8], str(tmp_path))
    lines = report.read_text().splitlines()
    assert [line.split(" | ")[3] for line in lines if line.startswith("| `long` | fig8 |")] == ["no prior (alpha-prior 0)"]
    rows = {line.split(" | ")[3]: line for line in lines if line.startswith("| `long` | fig5 |")}
    assert rows[FIXED_NOISE.label].endswith("| 3 of 3 | 0% (0%) | old 0% | PPO with fixed weight noise |")
    assert rows["FWVPO"].endswith("| 5 of 5 | 40% (20%) | old 20%, prior 1% | as named |")  # fig5 holds 5 seeds of it
    assert rows["BNN-PPO"].endswith("| 0 of 3 | – | – | not measured |")
    assert rows["PPO"].endswith("| PPO: no Bayesian layer |")


def test_an_arm_compared_by_name_whose_numbers_say_otherwise_is_labelled_beside_the_verdicts(tmp_path):
    store_runs(tmp_path, "long", "PPO", lambda s: 480)
    store_claim_runs(tmp_path, FIG5, "long", FIXED_NOISE.label, lambda s: 470, numbers(0.0, {"old": 0.0}))
    store_claim_runs(tmp_path, FIG5, "long", "FWVPO", lambda s: 470, numbers(0.4, {"old": 0.2}))
    store_claim_runs(tmp_path, FIG5, "long", "BNN-W-PPO", lambda s: 460, numbers(0.86, {"w2": 0.03}))
    text = mechanism_report(tmp_path, [analyse(tmp_path, "long")])
    said = [line for line in text.splitlines() if line.startswith("By their stored numbers")]
    # the control's label is what it is run for, and FWVPO's terms act: only BNN-W-PPO is named
    assert said == [
        'By their stored numbers ("What each arm is"), BNN-W-PPO here is a learned posterior, its terms negligible: '
        "a comparison with it is one with that, not with its regulariser at work."
    ]
