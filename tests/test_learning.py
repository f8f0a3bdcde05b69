"""benchmark/learning.py goes on where it stopped: the seeds it stored are not run again and a seed
stopped after a checkpoint resumes from it in its own run folder."""

import glob
import json
import os
import shutil
import subprocess
import sys

import torch

from benchmark import runner

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

TRAIN = ["--num-steps", "128", "--update-epochs", "2", "--eval-episodes", "0", "--checkpoint-every", "1"]


def _learning(tag, *seeds):
    cmd = [sys.executable, "benchmark/learning.py", "--script", "ppo.py", "--total-timesteps", "512", "--tag", tag]
    out = subprocess.run(
        [*cmd, "--seeds", *seeds, "--", *TRAIN],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert out.returncode == 0, out.stdout + out.stderr
    return out.stdout


def test_learning_skips_stored_seeds_and_resumes_a_stopped_one():
    tag = f"test{os.getpid()}"
    exp = f"learn_ppo_{tag}"
    result = os.path.join(ROOT, "benchmark", "results", f"ppo_CartPole-v1_{tag}")
    try:
        _learning(tag, "1")
        with open(result + ".json") as f:
            first = json.load(f)["seeds"]["1"]
        # Seed 2 went to its end (its last checkpoint written) but its driver stopped before storing it.
        subprocess.run(
            [sys.executable, "ppo.py", "--seed", "2", "--total-timesteps", "512", "--exp-name", exp, *TRAIN],
            cwd=ROOT,
            check=True,
            capture_output=True,
            env=dict(os.environ, OMP_NUM_THREADS="1"),
        )
        (run_dir,) = glob.glob(os.path.join(ROOT, "runs", f"CartPole-v1__{exp}__2__*"))
        out = _learning(tag, "1", "2")
        assert "seeds [1] are stored" in out and "started seed 1" not in out
        assert f"--resume runs/{os.path.basename(run_dir)}" in out
        with open(os.path.join(ROOT, "benchmark", "results", f"{exp}_seed2.log")) as f:
            assert "is finished (step 512, iteration 4 of 4); nothing to resume" in f.read()  # read as done
        with open(result + ".json") as f:
            summary = json.load(f)
        assert summary["complete"] and sorted(summary["seeds"]) == ["1", "2"]
        assert summary["seeds"]["1"] == first  # kept, not run again
        assert summary["seeds"]["2"]["run_dir"] == os.path.relpath(run_dir, ROOT)
        assert summary["seeds"]["2"]["commit"] == runner.git_commit(ROOT)  # what adopt.py stores with the run
        assert summary["seeds"]["2"]["versions"]["torch"] == torch.__version__
        assert not os.path.exists(result + "_incomplete.json")
    finally:
        for path in glob.glob(os.path.join(ROOT, "runs", f"*__{exp}__*")):
            shutil.rmtree(path, ignore_errors=True)
        for path in glob.glob(result + "*.json") + glob.glob(os.path.join(ROOT, "benchmark", "results", f"{exp}_seed*.log")):
            os.remove(path)
