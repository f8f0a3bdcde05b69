"""tune.py's input (issue 44, rows 9 and 8): a trial count or job count that is not positive and an env id
gymnasium does not know are one line before anything runs, and a study whose every trial failed exits non-zero;
a journal cut short, garbled or binary is one line."""

import os

import pytest

from benchmark import tune

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

from test_tune import ARM, ENV  # noqa: E402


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


@pytest.mark.parametrize("spoil", ["cut", "garbled", "binary"])
def test_a_journal_cut_short_garbled_or_binary_is_one_line_naming_it(tmp_path, spoil):
    journal, _ = tune.study_paths(str(tmp_path), "test", "paper", ENV, "fake")
    budget = tune.TuneBudget("test", steps=400, seeds=(101,), trials=1, window=5, grid=4, poll_s=0.02)
    os.makedirs(os.path.dirname(journal))
    with open(os.path.join(tune.TUNE_DIR, "local", "paper__CartPole-v1__fwvpo.journal.jsonl"), "rb") as f:
        text = f.read()
    spoilt = dict(
        cut=text[: len(text) // 2], garbled=text[:1000] + b'{"op_code": 9, "x"}\n' + text[1000:], binary=bytes(range(256))
    )
    with open(journal, "wb") as f:
        f.write(spoilt[spoil])
    with pytest.raises(SystemExit) as e:
        tune.tune(ARM, ENV, budget, results_dir=str(tmp_path), verbose=False)
    assert str(e.value.code).startswith(f"error: {journal} is not a readable Optuna journal (")
    assert "\n" not in str(e.value.code)
