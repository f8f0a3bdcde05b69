"""tune.py's command line (issue 44, row 9): a trial count or job count that is not positive and an env id
gymnasium does not know are one line before anything runs, and a study whose every trial failed exits non-zero."""

import os
import sys

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "benchmark"))

import tune  # noqa: E402


@pytest.mark.parametrize(
    "flags, message",
    [
        (["--trials", "0"], "--trials must be positive, got 0"),
        (["--trials", "-1"], "--trials must be positive, got -1"),
        (["--jobs", "0"], "--jobs must be positive, got 0"),
        (["--env-id", "NoSuchEnv-v0"], "unknown --env-id 'NoSuchEnv-v0'"),
    ],
)
def test_a_count_that_is_not_positive_or_an_unknown_env_is_one_line_before_anything_runs(
    flags, message, tmp_path, capsys, monkeypatch
):
    monkeypatch.setattr(tune, "tune", lambda *a, **k: pytest.fail("a study ran"))
    with pytest.raises(SystemExit) as e:
        tune.main(["FWVPO", "--budget", "smoke", "--results-dir", str(tmp_path), *flags])
    assert e.value.code == 2
    assert f"error: {message}" in capsys.readouterr().err.strip().splitlines()[-1]


def test_a_study_whose_every_trial_failed_exits_non_zero_naming_the_error(tmp_path, capsys, monkeypatch):
    arm = tune.TuneArm("FWVPO", "no_such_script.py", (), (tune.Param("--coef", 1e-3, 10.0, 1.0),))
    monkeypatch.setattr(tune, "tune_arm", lambda label, env_id: arm)
    monkeypatch.setattr(tune, "tune_budget", lambda *a: tune.TuneBudget("smoke", 100, (101,), 2, 5, 4, poll_s=0.02))
    assert tune.main(["FWVPO", "--budget", "smoke", "--results-dir", str(tmp_path)]) == 1
    line = capsys.readouterr().err.strip().splitlines()[-1]
    assert line.startswith("error: FWVPO on CartPole-v1: no trial completed (2 failed; the first error: ")
    assert "no_such_script.py" in line
