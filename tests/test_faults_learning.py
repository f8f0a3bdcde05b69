"""benchmark/learning.py's tag (issue 44, rows 14 and 15): a tag that cannot name a file is one line, and a
command that failed before any seed finished does not hold the tag to its flags."""

import glob
import os
import shutil
import subprocess
import sys
from types import SimpleNamespace

import pytest

from benchmark import learning

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
RESULTS = os.path.join(ROOT, "benchmark", "results")


TRAIN = ["--num-steps", "128", "--update-epochs", "1", "--eval-episodes", "0"]


@pytest.mark.parametrize("tag", ["../x", "a/b", "two\nlines", "", "-x", "x" * 100])
def test_a_tag_that_cannot_name_a_file_is_one_line_and_writes_nothing(tag, monkeypatch, capsys):
    before = sorted(os.listdir(RESULTS))
    monkeypatch.setattr(sys, "argv", ["learning.py", f"--tag={tag}", "--total-timesteps", "128"])
    with pytest.raises(SystemExit) as e:
        learning.main()
    assert str(e.value.code).startswith(f"error: --tag {tag!r} must be 1-") and "\n" not in str(e.value.code).replace(
        repr(tag), ""
    )
    assert sorted(os.listdir(RESULTS)) == before


@pytest.fixture
def tag():
    tag = f"faults{os.getpid()}"
    yield tag
    for path in glob.glob(os.path.join(ROOT, "runs", f"*__learn_ppo_{tag}__*")):
        shutil.rmtree(path, ignore_errors=True)
    for path in glob.glob(os.path.join(RESULTS, f"ppo_CartPole-v1_{tag}*")) + glob.glob(
        os.path.join(RESULTS, f"learn_ppo_{tag}_seed*.log")
    ):
        os.remove(path)
    for path in glob.glob(os.path.join(ROOT, "runs", "learning_locks", f"ppo_CartPole-v1_{tag}.lock")):
        os.remove(path)


def _learning(tag, *extra):
    return subprocess.run(
        [sys.executable, "benchmark/learning.py", "--total-timesteps", "128", "--seeds", "1", "--tag", tag, "--", *extra],
        cwd=ROOT,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
        capture_output=True,
        text=True,
    )


def test_a_command_whose_runs_failed_at_once_leaves_the_tag_to_the_corrected_command(tag):
    # what `... -- --no-such-flag 3` leaves: its flags on disk, and no seed (ppo.py refused the flag)
    wrong = SimpleNamespace(script="ppo.py", env_id="CartPole-v1", total_timesteps=128)
    learning.write_summary(os.path.join(RESULTS, f"ppo_CartPole-v1_{tag}"), wrong, [*TRAIN, "--no-such-flag", "3"], {}, False)
    right = _learning(tag, *TRAIN)
    assert right.returncode == 0, right.stdout + right.stderr
    assert os.path.isfile(os.path.join(RESULTS, f"ppo_CartPole-v1_{tag}.json"))
    assert not os.path.exists(os.path.join(RESULTS, f"ppo_CartPole-v1_{tag}_incomplete.json"))
