"""One study and one driver tag at a time (issue 44, rows 1 and 2): a second process on the same
study or tag is one line naming the first, and leaves the first's work whole; a lock its holder left
by dying is taken over."""

import glob
import json
import os
import shutil
import subprocess
import sys
import time

import pytest

from benchmark import runner, tune

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from test_tune import ARM, ENV, FAKE  # noqa: E402

ENV_VARS = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")


@pytest.fixture
def fake(tmp_path):
    code = tmp_path / "code"
    code.mkdir()
    (code / "fake_train.py").write_text(FAKE)
    work = tmp_path / "work"
    work.mkdir()
    return dict(code_root=str(code), work_dir=str(work), results_dir=str(tmp_path / "results"))


def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()
    return proc.pid


def test_a_second_tune_on_a_running_study_is_refused_naming_the_first_and_the_first_loses_nothing(fake):
    budget = dict(name="test", steps=400, seeds=(101,), trials=2, window=5, grid=4, poll_s=0.02)
    first = subprocess.Popen(
        [sys.executable, "-c", f"import sys; sys.path.insert(0, {ROOT + '/tests'!r}); from benchmark import tune; "
         f"from test_tune import ARM, ENV; print('trials', len(tune.tune(ARM, ENV, tune.TuneBudget(**{budget!r}), "
         f"verbose=False, **{fake!r})['trials']), flush=True)"],
        env=dict(ENV_VARS, FAKE_DELAY="0.3"), stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    calls = os.path.join(fake["work_dir"], "calls.txt")
    try:
        while not os.path.isfile(calls):  # its first trial is running
            assert first.poll() is None, first.communicate()
            time.sleep(0.05)
        with pytest.raises(SystemExit, match=f"the study .*fake.journal.jsonl is in use by another process, PID {first.pid} "):
            tune.tune(ARM, ENV, tune.TuneBudget(**budget), verbose=False, **fake)
        out, err = first.communicate(timeout=60)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    assert first.returncode == 0 and out.strip() == "trials 2", err
    summary = json.load(open(tune.study_paths(fake["results_dir"], "test", "paper", ENV, "fake")[1]))
    assert len(summary["trials"]) == 2 and all(
        r["state"] in ("complete", "pruned") and not r["error"] for r in summary["trials"]
    )
    assert len(open(calls).read().splitlines()) == 2  # no trial ran twice


def test_a_lock_left_by_a_dead_process_is_taken_over(fake):
    budget = tune.TuneBudget("test", steps=400, seeds=(101,), trials=1, window=5, grid=4, poll_s=0.02)
    journal = tune.study_paths(fake["results_dir"], "test", "paper", ENV, "fake")[0]
    path = runner.lock_name("tune", os.path.abspath(journal))
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path, "w") as f:
        f.write(f"{_dead_pid()}\n")
    try:
        summary = tune.tune(ARM, ENV, budget, verbose=False, **fake)
        assert summary["complete"]
        assert open(path).read().strip() == str(os.getpid())  # it named its holder while it ran
    finally:
        os.remove(path)


def _learning(tag, *extra, **kw):
    cmd = [sys.executable, "benchmark/learning.py", "--script", "ppo.py", "--total-timesteps", "512", "--tag", tag, *extra]
    return subprocess.Popen(cmd, cwd=ROOT, env=ENV_VARS, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


@pytest.fixture
def tag():
    tag = f"faults{os.getpid()}"
    yield tag
    for path in glob.glob(os.path.join(ROOT, "runs", f"*__learn_ppo_{tag}__*")):
        shutil.rmtree(path, ignore_errors=True)
    results = os.path.join(ROOT, "benchmark", "results")
    for path in glob.glob(os.path.join(results, f"ppo_CartPole-v1_{tag}*")) + glob.glob(
        os.path.join(results, f"learn_ppo_{tag}_seed*.log")
    ):
        os.remove(path)
    for path in glob.glob(runner.lock_name("learning", f"ppo_CartPole-v1_{tag}")):
        os.remove(path)


def test_a_second_learning_driver_on_a_running_tag_is_refused_naming_the_first(tag):
    # the first driver's lock, as learning.py takes it, held by a process of its own
    path = runner.lock_name("learning", f"ppo_CartPole-v1_{tag}")
    first = subprocess.Popen(
        [sys.executable, "-c", f"import sys; from benchmark import runner; "
         f"held = runner.lock_file({path!r}, 'x'); print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert first.stdout.readline().strip() == "held"
        second = _learning(tag, "--seeds", "1", "--", "--num-steps", "128", "--update-epochs", "1", "--eval-episodes", "0")
        out, _ = second.communicate(timeout=60)
    finally:
        first.stdin.close()
        first.wait()
    assert second.returncode == 1
    assert out.strip().splitlines() == [
        f"error: the tag {tag} of ppo.py on CartPole-v1 is in use by another process, PID {first.pid} "
        f"(runs/learning_locks/ppo_CartPole-v1_{tag}.lock); wait for it to end, or stop it"
    ]
    assert not glob.glob(os.path.join(ROOT, "runs", f"CartPole-v1__learn_ppo_{tag}__*"))  # it trained nothing
    assert not glob.glob(os.path.join(ROOT, "benchmark", "results", f"ppo_CartPole-v1_{tag}*"))  # nor wrote
