"""--track that cannot reach Weights and Biases (issue 44, row 16): with no key, or a key and a server
that does not answer, one line saying what to do, within seconds, and no run folder left. The check starts no
wandb service process (its log would be under HOME): a service's teardown at exit can wait on the server."""

import os
import subprocess
import sys
import time

import pytest

pytest.importorskip("wandb")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--total-timesteps", "256", "--num-steps", "128", "--update-epochs", "1", "--eval-episodes", "0"]


def _track(tmp_path, **env):
    clean = {k: v for k, v in os.environ.items() if not k.startswith("WANDB_")}
    env = dict(clean, HOME=str(tmp_path), OMP_NUM_THREADS="1", **env)  # no ~/.netrc: no key stored
    begin = time.time()
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "ppo.py"), "--track", *TINY],
        cwd=tmp_path, env=env, stdin=subprocess.DEVNULL, capture_output=True, text=True, timeout=100,
    )  # fmt: skip
    took = time.time() - begin
    assert not os.path.exists(tmp_path / ".cache" / "wandb"), "the check started wandb's service"
    return out, took


def test_track_with_no_key_is_one_line_and_leaves_no_run_folder(tmp_path):
    out, _ = _track(tmp_path)
    assert out.returncode == 1 and "Traceback" not in out.stderr
    (line,) = out.stderr.strip().splitlines()
    assert line == (
        "error: --track: no Weights and Biases API key (run `wandb login` or set WANDB_API_KEY), or set "
        "WANDB_MODE=offline to log to the run folder and `wandb sync` it later"
    )
    assert not os.path.exists(tmp_path / "runs")


def test_track_with_a_server_that_does_not_answer_fails_fast_and_leaves_no_run_folder(tmp_path):
    out, took = _track(tmp_path, WANDB_API_KEY="a" * 40, WANDB_BASE_URL="http://127.0.0.1:9")
    assert out.returncode == 1 and "Traceback" not in out.stderr
    assert out.stderr.strip().splitlines()[-1] == (
        "error: --track: http://127.0.0.1:9 cannot be reached (Connection refused); check the network, or set "
        "WANDB_MODE=offline to log to the run folder and `wandb sync` it later"
    )
    assert took < 60 and not os.path.exists(tmp_path / "runs")


def test_track_with_a_malformed_key_says_so_in_one_line(tmp_path):
    out, _ = _track(tmp_path, WANDB_API_KEY="abc", WANDB_BASE_URL="http://127.0.0.1:9")
    assert out.returncode == 1 and "Traceback" not in out.stderr
    (line,) = out.stderr.strip().splitlines()
    assert line == "error: --track: WANDB_API_KEY invalid: API key must have 40+ characters, has 3."
    assert not os.path.exists(tmp_path / "runs")
