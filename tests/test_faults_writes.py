"""Every file a run writes is written whole or fails in one line with a non-zero status (issue 44, rows 11
and 17): the tensorboard log mid-run, eval.json, and the model --save-model asks for; a file-size limit
(errno 27, as a full disk's 28) stands in for the disk."""

import glob
import os
import resource
import subprocess
import sys

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TRAIN = ["--num-steps", "500", "--update-epochs", "1", "--checkpoint-every", "0"]


def _limited(cmd, cwd, kib):
    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (kib * 1024, kib * 1024))

    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    return subprocess.run(cmd, cwd=cwd, env=env, capture_output=True, text=True, preexec_fn=limit, timeout=120)


def _ppo(tmp_path, kib, *flags):
    out = _limited([sys.executable, os.path.join(ROOT, "ppo.py"), *TRAIN, *flags], tmp_path, kib)
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "*"))
    return out, run_dir


def test_a_log_that_cannot_be_written_mid_run_is_one_line_not_a_traceback(tmp_path):
    out, run_dir = _ppo(tmp_path, 8, "--total-timesteps", "50000", "--eval-episodes", "0")
    assert out.returncode == 1 and "Traceback" not in out.stderr + out.stdout
    name = os.path.relpath(run_dir, tmp_path)
    assert out.stderr.strip().splitlines() == [
        f"error: the log in {name} cannot be written (File too large); no checkpoint was written yet"
    ]


def test_a_model_asked_for_and_not_written_ends_the_run_non_zero_after_its_evaluation(tmp_path):
    out, run_dir = _ppo(tmp_path, 40, "--total-timesteps", "1000", "--eval-episodes", "2", "--save-model")
    assert out.returncode == 1 and "Traceback" not in out.stderr + out.stdout
    model = os.path.join(os.path.relpath(run_dir, tmp_path), "ppo.model")
    assert out.stderr.strip().splitlines() == [
        f"error: --save-model: {model} is not written (the error above says why); free space and train it again"
    ]
    files = os.listdir(run_dir)
    assert "eval.json" in files and "ppo.model" not in files and not [f for f in files if f.endswith(".tmp")]


def test_eval_json_that_cannot_be_written_is_one_line_and_leaves_no_partial_file(tmp_path):
    code = f"import sys; sys.path.insert(0, {ROOT!r}); from fwvpo_utils.checkpoints import write_json; "
    code += "write_json('eval.json', dict(returns=list(range(10000))))"
    out = _limited([sys.executable, "-c", code], tmp_path, 4)
    assert out.returncode == 1
    assert out.stderr.strip() == "error: eval.json could not be written: File too large"
    assert os.listdir(tmp_path) == []
