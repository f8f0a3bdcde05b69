"""benchmark/reproduce.py end to end at the smoke budget, through the local runner and through a
local Ray instance, and its statistics against hand-checked values."""

import contextlib
import glob
import io
import json
import os
import shutil
import subprocess
import sys

import numpy as np
import pytest

from benchmark import reproduce, stats

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


CLAIMS = ["fig1", "fig6"]
# fig6 holds a third arm once FWVPO's tuning study is finished (claims.py's `tuned` variants)
FIG6_RUNS = len(reproduce.runs_of(reproduce.CLAIMS["fig6"], reproduce.BUDGETS["smoke"], ["paper"]))
RUNS = 1 + FIG6_RUNS


def _stored(results):
    return {p: os.path.getmtime(p) for p in glob.glob(str(results / "*" / "smoke" / "*__seed*.json"))}


def _check_written(results, n_runs):
    stored = _stored(results)
    assert len(stored) == n_runs
    for path in stored:
        with open(path) as f:
            res = json.load(f)
        assert res["command"].startswith("python ") and res["versions"]["torch"] and res["commit"]
        assert res["spec"]["budget"] == "smoke"
        if res["spec"]["script"] == "gmm_toy.py":
            assert {(t["loss"], t["start_name"]) for t in res["toy"]} == {("kl", "a"), ("kl", "b"), ("w1", "a"), ("w1", "b")}
        else:
            assert res["spec"]["base"] == "paper" and len(res["curve"]) > 0 and "original" in res["eval"]
    for claim in CLAIMS:
        png = glob.glob(str(results / claim / "smoke" / "*.png"))
        assert len(png) == 1 and os.path.getsize(png[0]) > 10_000
    report = (results / "REPRODUCTION.md").read_text()
    for claim in CLAIMS:
        assert f"## {claim}:" in report
    assert "budget `smoke`" in report
    # what was not run is named, with its command: fig5 under both bases, fig6 under the other
    assert "Not run at budget `smoke`: fig5 under base paper (" in report
    assert (
        f"fig6 under base cleanrl ({FIG6_RUNS} runs: `python benchmark/reproduce.py fig6 --budget smoke --base cleanrl`)"
        in report
    )
    assert "P(FWVPO > PPO) on final = " in report  # the probability of improvement and its interval
    assert "| CartPole-v1 | FWVPO | 1 |" in report  # its IQM row
    assert "| algorithm | CartPole-v1 noise |" in report and "| FWVPO | " in report  # the results grid
    verdicts = ("**holds**", "**does not hold**", "**inconclusive**", f"**{reproduce.NOT_TESTED}**", f"**{reproduce.LONGER}**")
    for line in report.splitlines():
        if line.startswith("| fig") and " | Figure " in line:  # the verdict table's rows
            assert any(v in line for v in verdicts), line
    # 512 steps are far below every horizon: nothing is decided, nothing reads "does not hold"
    assert "| fig6 | Figure 6 | paper | **not tested at the paper's horizon** |" in report
    return stored


def _main(results, *extra):
    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        rc = reproduce.main(
            [
                *CLAIMS,
                "--budget",
                "smoke",
                "--results-dir",
                str(results),
                "--report",
                str(results / "REPRODUCTION.md"),
                "--progress-every",
                "5",
                *extra,
            ]
        )
    assert rc == 0, out.getvalue()
    return out.getvalue()


@pytest.fixture(scope="module")
def local_run(tmp_path_factory):
    """The first invocation, through the local runner: (results folder, what it printed)."""
    results = tmp_path_factory.mktemp("reproduce_local")
    try:
        yield results, _main(results)
    finally:
        for path in glob.glob(str(results / "*" / "smoke" / "*__seed*.json")):  # the run folders left in runs/
            with open(path) as f:
                res = json.load(f)
            spec = res["spec"]
            shutil.rmtree(os.path.join(ROOT, res["run_dir"]), ignore_errors=True)
            log = os.path.join(ROOT, "runs", "reproduce_logs", spec["claim"], "smoke", os.path.basename(path)[:-5] + ".log")
            if os.path.isfile(log):
                os.remove(log)


def test_smoke_local_then_nothing_new(local_run):
    results, out = local_run
    assert f"{RUNS} runs, 0 stored, {RUNS} to run" in out and f"ran {RUNS} runs" in out
    stored = _check_written(results, RUNS)
    out = _main(results)
    assert f"{RUNS} runs, {RUNS} stored, 0 to run" in out and "ran 0 runs" in out
    assert _stored(results) == stored  # no result rewritten


def test_the_results_grid_is_written_between_the_readmes_markers(local_run, tmp_path):
    readme = tmp_path / "README.md"
    readme.write_text(f"# title\n\n{reproduce.GRID_START}\nold numbers\n{reproduce.GRID_END}\n\n## next\n")
    reproduce.update_readme(str(readme), reproduce.analyse_all(str(local_run[0]), str(tmp_path / "R.md")))
    text = readme.read_text()
    assert "old numbers" not in text and text.startswith("# title\n") and text.endswith("## next\n")
    grid = text.split(reproduce.GRID_START)[1].split(reproduce.GRID_END)[0]
    assert "| algorithm | CartPole-v1 noise |" in grid and "| PPO | " in grid and "base `paper`" in grid


def test_a_run_stopped_before_its_result_was_stored_goes_on_from_its_checkpoint(local_run, tmp_path):
    from benchmark import runner

    results = tmp_path / "results"
    shutil.copytree(local_run[0], results)
    (path,) = glob.glob(str(results / "fig6" / "smoke" / "*__ppo__seed1.json"))
    with open(path) as f:
        spec = json.load(f)["spec"]
    os.remove(path)
    (run,) = [r for r in reproduce.runs_of(reproduce.CLAIMS["fig6"], reproduce.BUDGETS["smoke"], ["paper"]) if r.arm == "PPO"]
    exp = runner.local_exp_name(run, str(results))
    # The run itself went to its end (its last checkpoint written), but the driver stopped before storing it.
    subprocess.run(
        [sys.executable, spec["script"], *spec["args"], "--exp-name", exp],
        cwd=ROOT,
        check=True,
        capture_output=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    (run_dir,) = glob.glob(os.path.join(ROOT, "runs", f"{spec['env_id']}__{exp}__1__*"))
    try:
        out = _main(results)
        assert f"{RUNS} runs, {RUNS - 1} stored, 1 to run" in out and "ran 1 runs" in out
        with open(path) as f:
            assert json.load(f)["run_dir"] == os.path.relpath(run_dir, ROOT)  # the same folder, not a new one
        log = os.path.join(ROOT, "runs", "reproduce_logs", "fig6", "smoke", os.path.basename(path)[:-5] + ".log")
        with open(log) as f:
            log_text = f.read()  # its checkpoint at the end: taken up, with nothing left to train
            assert "resumed at step 512" in log_text or "is finished (step 512" in log_text
    finally:
        shutil.rmtree(run_dir, ignore_errors=True)


def _loopback_only():
    """A prefix that runs a command in a network namespace of its own with only loopback up, so
    the Ray instance it starts can be reached from nowhere else; None where that is not allowed."""
    prefix = ["unshare", "-rn", "sh", "-c", 'ip link set lo up && exec "$0" "$@"']
    try:
        ok = subprocess.run(prefix + ["true"], capture_output=True, timeout=20).returncode == 0
    except (OSError, subprocess.TimeoutExpired):
        ok = False
    return prefix if ok else None


def test_smoke_ray_runs_what_is_missing(local_run, tmp_path):
    pytest.importorskip("ray")
    prefix = _loopback_only()
    if prefix is None:
        pytest.skip("no network namespace here (unshare -rn) to keep the test's Ray instance on loopback")
    results = tmp_path / "results"
    shutil.copytree(local_run[0], results)
    # One run of each claim is missing: the Ray tasks make them and return them to the driver.
    missing = glob.glob(str(results / "fig1" / "smoke" / "*seed1.json")) + glob.glob(
        str(results / "fig6" / "smoke" / "*__ppo__seed1.json")
    )
    assert len(missing) == 2
    for p in missing:
        os.remove(p)
    cmd = [
        sys.executable,
        os.path.join(ROOT, "benchmark", "reproduce.py"),
        *CLAIMS,
        "--budget",
        "smoke",
        "--results-dir",
        str(results),
        "--report",
        str(results / "REPRODUCTION.md"),
        "--ray",
        "local",
    ]
    proc = subprocess.run(
        prefix + cmd,
        capture_output=True,
        text=True,
        timeout=120,
        cwd=ROOT,
        env=dict(os.environ, OMP_NUM_THREADS="1", RAY_ADDRESS=""),
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert f"{RUNS} runs, {RUNS - 2} stored, 2 to run" in proc.stdout and "ran 2 runs" in proc.stdout
    stored = _check_written(results, RUNS)
    for p in missing:  # made in a worker's temporary folder, gone now: only the returned result is here
        with open(p) as f:
            assert not os.path.exists(os.path.join(ROOT, json.load(f)["run_dir"]))
    out = _main(results, "--ray", "local")
    assert "0 to run" in out and "ran 0 runs" in out
    assert _stored(results) == stored


def test_pairwise_improvement_is_rliables_to_the_bit():
    # The bootstrap's statistic counted pair by pair must be rliable's Mann-Whitney one, float for
    # float: ties, equal columns, several tasks, unequal seed counts and NaN.
    from rliable import metrics

    rng = np.random.default_rng(0)
    for n_x, n_y, tasks in [(3, 3, 1), (5, 4, 2), (10, 7, 3), (2, 6, 1)]:
        for _ in range(20):
            x = rng.integers(0, 6, (n_x, tasks)).astype(float) / 3
            y = rng.integers(0, 6, (n_y, tasks)).astype(float) / 3
            assert stats.pairwise_improvement(x, y) == metrics.probability_of_improvement(x, y)
    same = rng.normal(size=(4, 2))
    assert stats.pairwise_improvement(same, same.copy()) == metrics.probability_of_improvement(same, same.copy()) == 0.5
    x, y = rng.normal(size=(4, 1)), rng.normal(size=(4, 1))
    x[1, 0] = np.nan
    assert np.isnan(stats.pairwise_improvement(x, y)) and np.isnan(metrics.probability_of_improvement(x, y))


def test_interquartile_mean_is_scipys_to_the_bit():
    # The IQM written out must give scipy's trim_mean (and rliable's aggregate_iqm) float for float,
    # over every axis the bootstrap uses, seed counts 1-40, and with NaN.
    import scipy.stats
    from rliable import metrics

    rng = np.random.default_rng(1)
    for n in range(1, 41):
        for cols in (1, 3, 20):
            s = rng.normal(size=(n, cols)) * rng.uniform(1, 500)
            assert np.array_equal(stats.interquartile_mean(s, axis=0), scipy.stats.trim_mean(s, 0.25, axis=0))
            assert stats.interquartile_mean(s) == metrics.aggregate_iqm(s)
    s[2, 1] = np.nan
    assert np.array_equal(stats.interquartile_mean(s, axis=0), scipy.stats.trim_mean(s, 0.25, axis=0), equal_nan=True)


def test_an_interval_does_not_move_when_arms_are_added_beside_it(tmp_path):
    # Each bootstrap is seeded by what it measures: fig8 without its "no old posterior" arms gives
    # the other arms' intervals and the other comparisons' exactly as the whole claim does.
    from dataclasses import replace

    from benchmark import runner

    claim, budget = reproduce.CLAIMS["fig8"], replace(reproduce.BUDGETS["local"], reps=300)
    rng = np.random.default_rng(0)
    for r in reproduce.runs_of(claim, budget, ["paper"]):
        steps = np.arange(1, 201) * 500
        curve = [[int(t), float(v)] for t, v in zip(steps, np.cumsum(rng.normal(1.0, 8.0, steps.size)))]
        runner.store(dict(spec=r.spec(), command="python fwvpo_ppo.py ...", curve=curve, eval={}), r, str(tmp_path))
    dropped = "no old posterior (alpha-old 0)"
    smaller = replace(
        claim,
        arms=tuple(a for a in claim.arms if not a.label.startswith(dropped)),
        tests=tuple(t for t in claim.tests if not (t.x.startswith(dropped) or t.y.startswith(dropped))),
        panels=tuple(replace(p, arms=tuple(a for a in p.arms if not a.startswith(dropped))) for p in claim.panels),
    )
    whole = reproduce.analyse(claim, budget, "paper", str(tmp_path), str(tmp_path / "whole.png"))
    part = reproduce.analyse(smaller, budget, "paper", str(tmp_path), str(tmp_path / "part.png"))
    kept = [row for row in whole["rows"] if not row["arm"].startswith(dropped)]
    assert part["rows"] == kept and len(kept) >= 4
    tests = {row["text"] for row in whole["tests"]}
    assert part["tests"] and all(row["text"] in tests for row in part["tests"])  # each holds its P(X > Y) [interval]


def test_iqm_and_probability_of_improvement_by_hand():
    # IQM of 1..8: the middle half 3, 4, 5, 6, mean 4.5; of 1..4 and 100: a quarter of 5 runs cut from
    # each end, scipy's trim_mean cuts int(1.25) = 1 run: (2 + 3 + 4) / 3 = 3.
    est = stats.iqm_mean(np.arange(1, 9, dtype=float)[:, None], reps=200)
    assert est["iqm"][0] == pytest.approx(4.5) and est["mean"][0] == pytest.approx(4.5)
    assert est["iqm"][1] <= 4.5 <= est["iqm"][2]
    assert stats.iqm_mean(np.array([1.0, 2, 3, 4, 100])[:, None], reps=200)["iqm"][0] == pytest.approx(3.0)
    # P(X > Y) for X = 3, 4, 5 and Y = 1, 2, 4: of the 9 pairs X wins 7 and ties 1: 7.5 / 9.
    p, low, high = stats.probability_of_improvement(np.array([3.0, 4, 5]), np.array([1.0, 2, 4]), reps=500)
    assert p == pytest.approx(7.5 / 9)
    assert 0.0 <= low <= p <= high <= 1.0 and low < 0.7  # three seeds each: a wide interval
    # Every X above every Y: 1, and every resample says so too.
    assert stats.probability_of_improvement(np.array([5.0, 6]), np.array([1.0, 2]), reps=200) == (1.0, 1.0, 1.0)
    # The IQM over steps: each step its own stratum, the point that step's IQM.
    m = np.array([[1.0, 10], [2, 20], [3, 30], [4, 40]])
    over = stats.iqm_mean_over_steps(m, reps=200)
    assert over["iqm"][0] == pytest.approx([2.5, 25.0]) and over["mean"][0] == pytest.approx([2.5, 25.0])
    assert stats.sample_std([1.0, 2, 3, 4]) == pytest.approx(np.std([1, 2, 3, 4], ddof=1))


def test_verdicts_and_scores():
    assert stats.verdict("greater", 0.6, 0.9, 0.01, 1.0) == "holds"
    assert stats.verdict("greater", 0.1, 0.4, 1.0, 0.01) == "does not hold"
    assert stats.verdict("greater", 0.3, 0.9, 0.5, 0.5) == "inconclusive"
    assert stats.verdict("similar", 0.3, 0.7, 0.5, 0.5) == "holds"
    assert stats.verdict("similar", 0.1, 0.9, 0.5, 0.5) == "inconclusive"
    assert stats.verdict("not_less", 0.3, 0.9, 0.5, 0.5) == "holds"
    assert stats.combine(["holds", "inconclusive"]) == "inconclusive"
    assert stats.combine(["holds", "does not hold"]) == "does not hold"
    curve = [[10, 1.0], [20, 3.0], [30, 5.0], [40, 7.0]]
    assert np.isnan(stats.score_at(curve, 5, 2))
    assert stats.score_at(curve, 35, 2) == pytest.approx(4.0)  # the last two episodes by step 35


def test_a_claims_run_that_is_another_claims_training_is_copied_not_run_again(tmp_path):
    from benchmark import runner

    smoke = reproduce.BUDGETS["smoke"]
    fig5 = {r.arm: r for r in reproduce.runs_of(reproduce.CLAIMS["fig5"], smoke, ["paper"])}
    fig8 = {r.arm: r for r in reproduce.runs_of(reproduce.CLAIMS["fig8"], smoke, ["paper"])}
    source = fig5["FWVPO"]  # the same training, with a saved model and the variants' evaluation after it
    assert "--eval-variants" in source.args and "--eval-variants" not in fig8["FWVPO"].args
    result = dict(spec=source.spec(), command="python fwvpo_ppo.py ...", curve=[[128, 9.0], [512, 20.0]], eval={})
    runner.store(result, source, str(tmp_path))
    copy = runner.shared(fig8["FWVPO"], str(tmp_path))
    assert copy["curve"] == result["curve"] and copy["shared_from"] == "fig5"
    assert copy["spec"] == fig8["FWVPO"].spec()  # loads as fig8's own run once stored
    runner.store(copy, fig8["FWVPO"], str(tmp_path))
    assert runner.load(fig8["FWVPO"], str(tmp_path))["curve"] == result["curve"]
    # Another training (an ablated term) is not the same run; nor can a run without the variants'
    # evaluation stand in for one that needs it.
    assert runner.shared(fig8["no prior (alpha-prior 0)"], str(tmp_path)) is None
    os.remove(source.path(str(tmp_path)))
    assert runner.shared(source, str(tmp_path)) is None


def test_a_tuned_arm_is_drawn_in_its_defaults_colour_and_the_default_dashed_beside_it():
    from benchmark import plots

    arms = ["PPO", "BNN-PPO", "BNN-PPO (tuned)", "BNN-KL-PPO", "FWVPO", "FWVPO (tuned)"] + [f"A{i}" for i in range(5)]
    styles = plots._styles(arms)
    assert styles["BNN-PPO"]["color"] == styles["BNN-PPO (tuned)"]["color"]
    assert (styles["BNN-PPO"]["linestyle"], styles["BNN-PPO (tuned)"]["linestyle"]) == ("--", "-")
    assert styles["BNN-KL-PPO"]["linestyle"] == "-"  # no tuned variant drawn beside it
    # Eleven labels, nine arms: no two arms share a colour, which matplotlib's cycle of ten gave fig5.
    colours = {a.removesuffix(" (tuned)"): s["color"] for a, s in styles.items()}
    assert len(set(colours.values())) == len(colours) == 9


def test_what_is_stored_is_counted_once_in_core_hours_where_another_claim_shares_it(tmp_path):
    from benchmark import runner
    from benchmark.claims import core_hours

    local = reproduce.BUDGETS["local"]
    fig5 = next(r for r in reproduce.runs_of(reproduce.CLAIMS["fig5"], local, ["paper"]) if r.arm == "FWVPO")
    fig8 = next(
        r for r in reproduce.runs_of(reproduce.CLAIMS["fig8"], local, ["paper"]) if r.arm == "FWVPO" and r.seed == fig5.seed
    )
    runner.store(dict(spec=fig5.spec(), command="python fwvpo_ppo.py ...", curve=[[128, 9.0]], eval={}), fig5, str(tmp_path))
    runner.store(runner.shared(fig8, str(tmp_path)), fig8, str(tmp_path))
    rows = {
        line.split(" | ")[0].removeprefix("| "): line.split(" | ") for line in reproduce.left_table("local", str(tmp_path))
    }
    hours = core_hours(fig5.script, fig5.env_id, local.steps_for(fig5.claim, fig5.env_id))
    assert hours > 0.05
    assert rows["fig5"][2] == f"{hours:.1f}" and rows["fig8"][2] == "0.0"  # fig8's copy is fig5's training
    # Nothing stored: what is left is counted once too, fig8's FWVPO arms under fig5.
    fig5_trainings = [
        (r.script, *runner._training_args(r.args)) for r in reproduce.runs_of(reproduce.CLAIMS["fig5"], local, ["paper"])
    ]
    own = [
        r
        for r in reproduce.runs_of(reproduce.CLAIMS["fig8"], local, ["paper"])
        if (r.script, *runner._training_args(r.args)) not in fig5_trainings
    ]
    assert 0 < len(own) < len(reproduce.runs_of(reproduce.CLAIMS["fig8"], local, ["paper"]))
    empty = [line.split(" | ") for line in reproduce.left_table("local", str(tmp_path / "empty"))]
    assert next(row for row in empty if row[0] == "| fig8")[4] == f"{len(own) * hours:.1f}"
