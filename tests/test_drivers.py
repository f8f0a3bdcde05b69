"""The benchmark drivers (benchmark/learning.py, benchmark/reproduce.py, benchmark/tune.py) on what goes
wrong around them: a tag reused with other flags, a run that ends no episode, a signal or SIGKILL to the
driver, two drivers on one claim, an address where no Ray cluster answers, a results file cut short,
and the same stored results reported twice; how the timing drivers (cost/throughput.py, phase_times.py,
update_arithmetic.py, before_after.py) load a script; and update_arithmetic.py's pairs."""

import contextlib
import dataclasses
import glob
import hashlib
import io
import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from benchmark import reproduce, runner, tune

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


TRAIN = ["--num-steps", "128", "--update-epochs", "2", "--eval-episodes", "0", "--checkpoint-every", "1"]
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
RESULTS = os.path.join(ROOT, "benchmark", "results")


@pytest.fixture
def tag():
    """A tag of learning.py's own for the test, whose run folders, summaries and logs go after it."""
    tag = f"drivers{os.getpid()}_{time.time_ns() % 10**6}"
    try:
        yield tag
    finally:
        exp = f"learn_ppo_{tag}"
        for path in glob.glob(os.path.join(ROOT, "runs", f"*__{exp}__*")):
            shutil.rmtree(path, ignore_errors=True)
        for path in glob.glob(os.path.join(RESULTS, f"ppo_*_{tag}*.json")) + glob.glob(os.path.join(RESULTS, f"{exp}_seed*")):
            os.remove(path)


def _learning(tag, total, extra, *, env_id="CartPole-v1", timeout=120):
    cmd = [sys.executable, "benchmark/learning.py", "--script", "ppo.py", "--env-id", env_id, "--total-timesteps", str(total)]
    return subprocess.run(
        [*cmd, "--seeds", "1", "--tag", tag, "--", *extra], cwd=ROOT, capture_output=True, text=True, env=ENV, timeout=timeout
    )


def _one_line(text):
    lines = text.strip().splitlines()
    assert len(lines) == 1, text
    return lines[0]


def _start(cmd):
    return subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=ENV)


def _children(pid):
    """The PIDs of a process's children, whichever of its threads started them."""
    out = []
    for children in glob.glob(f"/proc/{pid}/task/*/children"):
        try:
            with open(children) as f:
                out += [int(c) for c in f.read().split()]
        except OSError:
            pass
    return out


def _alive(pid):
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"  # a zombie has ended
    except OSError:
        return False


def _first_child(proc, timeout=60):
    """The first training process a driver starts, once it runs."""
    end = time.time() + timeout
    while time.time() < end:
        kids = [c for c in _children(proc.pid) if _alive(c)]
        if kids:
            return kids[0]
        assert proc.poll() is None, proc.stdout.read()
        time.sleep(0.1)
    raise AssertionError("the driver started no run")


def _log_of(child, timeout=60):
    """The log a run writes to, once it has written its first line (its signal handlers are set by then).
    Until the forked child has put its log on its stdout, its stdout is the driver's (a pipe)."""
    path = None
    end = time.time() + timeout
    while time.time() < end and _alive(child):
        try:
            path = os.readlink(f"/proc/{child}/fd/1")
            if os.path.isfile(path) and os.path.getsize(path) > 0:
                return path
        except OSError:  # gone, or its fd table in the middle of the exec
            pass
        time.sleep(0.1)
    raise AssertionError(f"the run wrote nothing to {path}")


def _killed_hard_takes_its_run_with_it(proc):
    child = None
    try:
        child = _first_child(proc)
        log = _log_of(child)
        proc.kill()
        proc.wait()
        assert _wait_gone(child, 30), "the run outlived its driver"
        with open(log) as f:
            assert "SIGTERM" in f.read()  # stopped by the kernel's signal, not at its end
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        if child is not None and _alive(child):
            os.kill(child, signal.SIGKILL)
            _wait_gone(child, 10)


def _wait_gone(pid, timeout):
    end = time.time() + timeout
    while time.time() < end and _alive(pid):
        time.sleep(0.1)
    return not _alive(pid)


def _learning_driver(tag):
    return _start(
        [
            sys.executable,
            "benchmark/learning.py",
            "--script",
            "ppo.py",
            "--total-timesteps",
            "1000000",
            "--seeds",
            "1",
            "--tag",
            tag,
            "--",
            *TRAIN,
        ]
    )


# ----------------------------------------------------------------------------- learning.py


def test_learning_refuses_a_stopped_run_of_its_tag_made_with_other_flags(tag):
    exp = f"learn_ppo_{tag}"
    # A run of the tag with 512 steps whose driver was killed before it stored it: its checkpoint is written.
    subprocess.run(
        [sys.executable, "ppo.py", "--seed", "1", "--total-timesteps", "512", "--exp-name", exp, *TRAIN],
        cwd=ROOT,
        check=True,
        capture_output=True,
        env=ENV,
    )
    (run_dir,) = glob.glob(os.path.join(ROOT, "runs", f"CartPole-v1__{exp}__1__*"))
    checkpoint = os.path.getmtime(os.path.join(run_dir, "checkpoint.pt"))
    for total, extra, named in ((256, TRAIN, "--total-timesteps 256"), (512, [*TRAIN, "--gamma", "0.9"], "--gamma 0.9")):
        out = _learning(tag, total, extra)
        assert out.returncode == 1, out.stdout + out.stderr
        line = _one_line(out.stderr)
        assert line.startswith("error: ") and named in line and os.path.basename(run_dir) in line and "--tag" in line
        assert "started seed" not in out.stdout
        assert not glob.glob(os.path.join(RESULTS, f"ppo_CartPole-v1_{tag}*.json"))  # nothing filed under the tag
    assert glob.glob(os.path.join(ROOT, "runs", f"CartPole-v1__{exp}__1__*")) == [run_dir]
    assert os.path.getmtime(os.path.join(run_dir, "checkpoint.pt")) == checkpoint  # not resumed


def test_learning_on_a_run_that_ends_no_episode_says_so(tag):
    # MountainCar-v0's episodes last 200 steps: 150 steps end none.
    out = _learning(tag, 150, TRAIN, env_id="MountainCar-v0")
    assert out.returncode == 0, out.stdout + out.stderr
    assert "seed 1: no episode ended in its 150 steps" in out.stdout
    assert "no episode ended in seeds [1]" in out.stdout
    with open(os.path.join(RESULTS, f"ppo_MountainCar-v0_{tag}.json")) as f:
        summary = json.load(f)
    assert summary["complete"] and summary["mean"] is None
    assert summary["seeds"]["1"]["episodes"] == 0 and summary["seeds"]["1"]["last"] is None


def test_learning_stopped_by_sigterm_exits_143_with_its_stop_line(tag):
    proc = _learning_driver(tag)
    try:
        _first_child(proc)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 143, out
    assert "stopped by SIGTERM: " in out and "the same command goes on with the others" in out


# learning.py with its first run's start met by a SIGTERM, as the test above can meet it: the signal comes while
# subprocess.Popen forks, the handler's KeyboardInterrupt is raised inside an at-fork hook (logging's), and Python
# prints "Exception ignored" and goes on.
SIGTERM_IN_THE_FORK = """
import os, runpy, signal, subprocess, sys
real = subprocess.Popen
class Popen(real):
    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        try:
            os.kill(os.getpid(), signal.SIGTERM)
            for _ in range(10**6):  # the handler runs at the next bytecode
                pass
        except KeyboardInterrupt:
            pass
subprocess.Popen = Popen
sys.argv = sys.argv[1:]
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def test_learning_keeps_a_sigterm_that_came_while_it_started_a_run(tag):
    cmd = ["benchmark/learning.py", "--script", "ppo.py", "--total-timesteps", "1000000", "--seeds", "1", "--tag", tag]
    out = subprocess.run(
        [sys.executable, "-c", SIGTERM_IN_THE_FORK, *cmd, "--", *TRAIN],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=ENV,
        timeout=60,  # the run it started would go on for minutes
    )
    assert out.returncode == 143, out.stdout + out.stderr
    assert "stopped by SIGTERM: " in out.stdout
    assert not glob.glob(os.path.join(RESULTS, f"ppo_CartPole-v1_{tag}.json"))  # no seed finished


def test_learning_killed_hard_takes_its_runs_with_it(tag):
    _killed_hard_takes_its_run_with_it(_learning_driver(tag))


# ----------------------------------------------------------------------------- reproduce.py


@pytest.fixture
def smoke_results(tmp_path):
    """A results folder of the test's own for fig6 at the smoke budget; its run folders, logs and locks
    in runs/ go with it."""
    results = tmp_path / "results"
    try:
        yield results
    finally:
        where = hashlib.sha1(os.path.abspath(results).encode()).hexdigest()[:6]
        for path in glob.glob(os.path.join(ROOT, "runs", f"*__repro_fig6_*_{where}__*")):
            shutil.rmtree(path, ignore_errors=True)
        for path in glob.glob(os.path.join(ROOT, "runs", "reproduce_locks", f"*_{where}.lock")):
            os.remove(path)


def _reproduce(results, *extra):
    return [
        sys.executable,
        "benchmark/reproduce.py",
        "fig6",
        "--budget",
        "smoke",
        "--results-dir",
        str(results),
        "--report",
        str(results / "REPRODUCTION.md"),
        *extra,
    ]


def _stop(proc, child=None):
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=90)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    if child is not None and _alive(child):
        os.kill(child, signal.SIGKILL)
        _wait_gone(child, 10)


def test_reproduce_stopped_by_sigterm_exits_143_with_its_stop_line(smoke_results):
    proc = _start(_reproduce(smoke_results))
    try:
        _first_child(proc)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=90)
    finally:
        _stop(proc)
    assert proc.returncode == 143, out
    assert "stopped by SIGTERM: the runs that finished are stored" in out


def test_tune_stopped_by_sigterm_exits_143_and_its_trial_runs_again(tmp_path):
    import optuna
    from optuna.storages.journal import JournalFileBackend, JournalStorage

    results = tmp_path / "tune"
    journal = tune.study_paths(str(results), "smoke", "paper", "CartPole-v1", "bnn-ppo")[0]
    tag = hashlib.sha1(os.path.abspath(journal).encode()).hexdigest()[:6]
    cmd = [sys.executable, "benchmark/tune.py", "BNN-PPO", "--budget", "smoke", "--results-dir", str(results)]
    proc, child = _start(cmd), None
    try:
        child = _first_child(proc)
        _log_of(child)
        proc.send_signal(signal.SIGTERM)
        out, _ = proc.communicate(timeout=90)
        assert _wait_gone(child, 30), "the trial's training outlived its tuner"
        assert proc.returncode == 143, out
        assert "stopped by SIGTERM: the trials that ended are stored" in out
        storage = JournalStorage(JournalFileBackend(journal))
        (trial,) = optuna.load_study(study_name="paper__CartPole-v1__bnn-ppo__smoke", storage=storage).trials
        # marked as Ctrl-C marks it: the next invocation runs its values (the `default` ones) again
        assert trial.state == optuna.trial.TrialState.FAIL and trial.user_attrs["error"] == tune.INTERRUPTED
        again = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=ENV, timeout=300)
        assert again.returncode == 0, again.stdout + again.stderr
    finally:
        _stop(proc, child)
        for path in glob.glob(os.path.join(ROOT, "runs", f"*__tune_bnn-ppo_{tag}_*")):
            shutil.rmtree(path, ignore_errors=True)
        for path in glob.glob(os.path.join(ROOT, "runs", "tune_logs", f"tune_bnn-ppo_{tag}_*")):
            os.remove(path)
    with open(tune.study_paths(str(results), "smoke", "paper", "CartPole-v1", "bnn-ppo")[1]) as f:
        summary = json.load(f)
    rerun = next(r for r in summary["trials"] if r["number"] == 1)
    assert rerun["flags"] == trial.user_attrs["flags"] and rerun["state"] in ("complete", "pruned")
    assert summary["default"] == dict(number=1, state=rerun["state"], score=rerun["score"])
    assert summary["trials_stored"] == 2 and summary["complete"]


def test_reproduce_killed_hard_takes_its_runs_with_it(smoke_results):
    _killed_hard_takes_its_run_with_it(_start(_reproduce(smoke_results)))


def test_a_second_reproduce_driver_on_a_claim_is_refused_naming_the_first(smoke_results):
    first = _start(_reproduce(smoke_results))
    child = None
    try:
        child = _first_child(first)
        second = subprocess.run(_reproduce(smoke_results), cwd=ROOT, capture_output=True, text=True, env=ENV, timeout=60)
        assert second.returncode == 1, second.stdout + second.stderr
        line = _one_line(second.stderr)
        assert line.startswith("error: fig6 at budget smoke") and f"PID {first.pid}" in line
        assert first.poll() is None and _alive(child)  # the first goes on
    finally:
        _stop(first, child)


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# The free port is taken when the test runs, so that the collected names are the same in every
# pytest-xdist worker.
@pytest.mark.parametrize("address", ["127.0.0.1:<free port>", "no-such-host.invalid:6379"])
def test_reproduce_on_a_ray_address_where_nothing_answers_says_so_in_one_line(smoke_results, address):
    pytest.importorskip("ray")
    address = address.replace("<free port>", str(_free_port()))
    begin = time.time()
    try:
        out = subprocess.run(
            _reproduce(smoke_results, "--ray", address), cwd=ROOT, capture_output=True, text=True, env=ENV, timeout=30
        )
    except subprocess.TimeoutExpired:
        pytest.fail(f"--ray {address}: no answer within 30 s")
    assert out.returncode == 1 and time.time() - begin < 30, out.stdout + out.stderr
    line = _one_line(out.stderr)
    assert line.startswith("error: --ray") and address in line


def test_reproduce_ray_auto_without_a_cluster_says_how_to_start_one(smoke_results):
    pytest.importorskip("ray")
    from ray._private import services

    if services.find_gcs_addresses() or services.find_bootstrap_address(None):
        pytest.skip("a Ray cluster runs on this machine")
    env = {k: v for k, v in ENV.items() if k != "RAY_ADDRESS"}
    out = subprocess.run(
        _reproduce(smoke_results, "--ray", "auto"), cwd=ROOT, capture_output=True, text=True, env=env, timeout=60
    )
    assert out.returncode == 1, out.stdout + out.stderr
    line = _one_line(out.stderr)
    assert "no running Ray cluster" in line and "`ray start --head`" in line and "--ray auto" in line


# ----------------------------------------------------------------------------- stored results


@pytest.fixture
def fake_results(tmp_path, monkeypatch):
    """fig6's runs at the local budget (5 seeds) as made-up stored results; fewer resamples, for speed."""
    budget = dataclasses.replace(reproduce.BUDGETS["local"], reps=300)
    monkeypatch.setitem(reproduce.BUDGETS, "local", budget)
    results = tmp_path / "results"
    rng = np.random.default_rng(0)
    runs = reproduce.runs_of(reproduce.CLAIMS["fig6"], budget, ["paper"])
    for r in runs:
        total = budget.steps_for(r.claim, r.env_id)
        curve = [[int(s), round(float(rng.normal(50 + 20 * (r.arm == "FWVPO"), 15)), 3)] for s in np.linspace(100, total, 60)]
        result = dict(
            spec=r.spec(),
            command="python " + " ".join(r.command("fake")[1:]),
            finished="2026-01-01T00:00:00Z",
            versions={"torch": "0"},
            commit="0" * 40,
            curve=curve,
            run_dir="runs/fake",
        )
        runner.store(result, r, str(results))
    return results, runs


def _no_run(results, report, *flags):
    out, err = io.StringIO(), io.StringIO()
    argv = ["fig6", "--budget", "local", "--results-dir", str(results), "--report", str(report), "--no-run", *flags]
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = reproduce.main(argv)
    assert rc == 0, out.getvalue() + err.getvalue()
    return out.getvalue(), err.getvalue()


def test_a_results_file_cut_short_or_malformed_is_named_in_one_line_and_counted_missing_when_asked(fake_results, tmp_path):
    # without --unreadable-as-missing the report refuses such a file (tests/test_faults_report.py)
    results, runs = fake_results
    cut, bad = runs[0].path(str(results)), runs[1].path(str(results))
    with open(cut) as f:
        text = f.read()
    with open(cut, "w") as f:
        f.write(text[: len(text) // 2])
    with open(bad, "w") as f:
        json.dump({"spec": [], "curve": 3}, f)
    out, err = _no_run(results, tmp_path / "R.md", "--unreadable-as-missing")
    for path in (cut, bad):
        (line,) = [line for line in err.splitlines() if path in line]
        assert "not a readable result" in line
    assert len(err.strip().splitlines()) == 2  # once each, though every run is looked up several times
    assert f"{len(runs)} runs, {len(runs) - 2} stored, 2 to run" in out
    assert f"{len(runs) - 2} of {len(runs)} runs stored" in (tmp_path / "R.md").read_text()


def test_the_same_stored_results_give_the_same_report_byte_for_byte(fake_results, tmp_path):
    results, _ = fake_results
    reports = []
    for i, name in enumerate(("first.md", "second.md")):
        np.random.seed(i)  # whatever state the process's generator is in
        _no_run(results, tmp_path / name)
        reports.append((tmp_path / name).read_bytes())
    assert b"[" in reports[0] and reports[0] == reports[1]


def test_a_script_loaded_by_the_timing_drivers_imports_the_package_of_its_own_checkout(tmp_path):
    # cost/before_after.py times two checkouts' scripts in one process: each must run on its own fwvpo_utils
    other = tmp_path / "other"
    shutil.copytree(os.path.join(ROOT, "fwvpo_utils"), other / "fwvpo_utils")
    shutil.copy(os.path.join(ROOT, "ppo.py"), other / "ppo.py")
    # the other tests of this worker keep the package they imported
    kept = {k: m for k, m in sys.modules.items() if k == "fwvpo_utils" or k.startswith("fwvpo_utils.")}
    try:
        before = runner.load_script(str(other / "ppo.py"), "before_ppo")
        after = runner.load_script(os.path.join(ROOT, "ppo.py"), "after_ppo")
        assert os.path.dirname(before.flags.__file__) == str(other / "fwvpo_utils")
        assert os.path.dirname(after.flags.__file__) == os.path.join(ROOT, "fwvpo_utils")
        assert sys.modules["after_ppo"] is after  # tyro reads Args' docstrings through it
        assert str(other) not in sys.path
    finally:
        for k in [k for k in sys.modules if k in ("before_ppo", "after_ppo") or k.startswith("fwvpo_utils")]:
            del sys.modules[k]
        sys.modules.update(kept)


def test_a_drivers_command_line_splits_at_its_first_double_dash():
    assert runner.split_at_dashes(["--seeds", "1", "--", "--base", "paper", "--", "x"]) == (
        ["--seeds", "1"],
        ["--base", "paper", "--", "x"],
    )
    assert runner.split_at_dashes(["--seeds", "1"]) == (["--seeds", "1"], [])


def test_update_arithmetic_counts_the_updates_products_and_pairs_each_with_its_update():
    # the machine's speed drifts within minutes: a ratio is only fair between an update and products timed together
    cmd = [sys.executable, "benchmark/cost/update_arithmetic.py", "--script", "ppo.py", "--iterations", "3"]
    out = subprocess.run(
        [*cmd, "--", "--num-steps", "128", "--update-epochs", "2"], cwd=ROOT, env=ENV, capture_output=True, text=True
    )
    assert out.returncode == 0, out.stderr[-2000:]
    # ppo.py's epoch: 6 forward products and 10 backward (the first layers' inputs take no gradient); none of the
    # rollout's 128 single-row steps
    assert "(32 products," in out.stdout
    line = next(line for line in out.stdout.splitlines() if "update / products" in line)
    pairs = re.findall(r"([0-9.]+) / ([0-9.]+) = ([0-9.]+)", line)
    assert len(pairs) == 3  # one an iteration, not one over the run
    ratios = sorted(float(r) for _, _, r in pairs)
    assert float(line.split()[3]) == pytest.approx(ratios[1], abs=0.006)  # the median pair's
