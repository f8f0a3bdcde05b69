"""The training scripts' faults, tried as a user would meet them: each row runs ppo.py (or the script it
names) in a scratch folder and prints its exit status and the line it ended with.

    python benchmark/faults.py            # every row, about a minute
    python benchmark/faults.py --row lock # one

Rows: names (an --exp-name that escapes runs/), bounds (sizes and noise past sense), lock (a resume of
a run still running), finished (a resume of a finished run), seed (--seed given with its default on
resume), foreign (a checkpoint from other code), crafted (a checkpoint whose unpickling would run
code), full-disk (a checkpoint and a model past `ulimit -f`), stop (SIGTERM with no checkpoint due),
load-model (model files that do not fit), sizes (--update-epochs and other sizes past sense), log-full (the
log and the model past `ulimit -f`), bad-checkpoint (a NaN checkpoint, a negative normaliser variance), track (--track
with no key, or a server that does not answer), ray-http (--ray at a server that is not Ray). The tests hold each;
this shows them on the command line.
"""

import argparse
import glob
import os
import signal
import subprocess
import sys
import tempfile
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = ["--num-steps", "128", "--update-epochs", "1", "--eval-episodes", "0"]
ENV = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")


def run(args, cwd, script="ppo.py", env=ENV, **kw):
    return subprocess.run(
        [sys.executable, os.path.join(ROOT, script), *args], cwd=cwd, env=env, capture_output=True, text=True, **kw
    )


def last_line(out) -> str:
    lines = [line for line in (out.stdout + out.stderr).splitlines() if line.strip()]
    return lines[-1] if lines else ""


def show(row, what, out):
    print(f"{row:11s} {what:58s} exit {out.returncode}: {last_line(out)[:220]}", flush=True)


def trained(cwd, *flags) -> str:
    out = run(["--total-timesteps", "512", "--checkpoint-every", "1", *TINY, *flags], cwd)
    assert out.returncode == 0, out.stderr
    return sorted(glob.glob(os.path.join(cwd, "runs", "*")), key=os.path.getmtime)[-1]


def resumable(run_dir):
    """A finished run's checkpoint set back an iteration, as a run stopped there would have left it."""
    import torch

    path = os.path.join(run_dir, "checkpoint.pt")
    ckpt = torch.load(path, weights_only=False)
    ckpt["iteration"] = 1
    torch.save(ckpt, path)
    return ckpt


def row_names(cwd):
    for name in ["../../../../escaped", "a/b", "two\nlines"]:
        show("names", f"--exp-name {name!r}", run(["--exp-name", name, *TINY], cwd))


def row_bounds(cwd):
    for flags in (["--obs-noise-var", "1e308"], ["--num-envs", "1024", "--num-steps", "1000000"]):
        show("bounds", " ".join(flags), run(flags, cwd))
    for flags in (["--gp-lengthscale", "1e300"], ["--gp-jitter", "1e-300"]):
        show("bounds", "fwvpo_ppo.py " + " ".join(flags), run(flags, cwd, script="fwvpo_ppo.py"))


def row_lock(cwd):
    holder = subprocess.Popen(
        [sys.executable, os.path.join(ROOT, "ppo.py"), "--total-timesteps", "1000000", "--checkpoint-every", "1", *TINY],
        cwd=cwd, env=ENV, stdout=subprocess.DEVNULL,
    )  # fmt: skip
    try:
        while not glob.glob(os.path.join(cwd, "runs", "*", "checkpoint.pt")):  # a run still going, with a checkpoint
            time.sleep(0.5)
        (run_dir,) = glob.glob(os.path.join(cwd, "runs", "*"))
        show("lock", f"--resume of a run still running (PID {holder.pid})", run(["--resume", run_dir], cwd))
    finally:
        holder.terminate()
        holder.wait()


def row_finished(cwd):
    show("finished", "--resume of a finished run", run(["--resume", trained(cwd)], cwd))


def row_seed(cwd):
    run_dir = trained(cwd, "--seed", "2")
    resumable(run_dir)
    show("seed", "--resume D --seed 1 (its default) on a run of seed 2", run(["--resume", run_dir, "--seed", "1"], cwd))


def row_foreign(cwd):
    import torch

    run_dir = trained(cwd)
    ckpt = resumable(run_dir)
    path = os.path.join(run_dir, "checkpoint.pt")
    torch.save({k: v for k, v in ckpt.items() if k != "args"}, path)
    show("foreign", "--resume of a checkpoint with no args", run(["--resume", run_dir], cwd))
    torch.save(dict(ckpt, args=dict(ckpt["args"], critic_size=128)), path)
    show("foreign", "--resume of a checkpoint with a flag this code lacks", run(["--resume", run_dir], cwd))
    agent = dict(ckpt["agent"], **{"critic.0.weight": torch.zeros(3, 3)})
    torch.save(dict(ckpt, agent=agent), path)
    before = sorted(os.listdir(run_dir))
    out = run(["--resume", run_dir], cwd)
    show(
        "foreign",
        "--resume of another critic size (files before == after: " + str(before == sorted(os.listdir(run_dir))) + ")",
        out,
    )


class Crafted:
    def __reduce__(self):
        return (os.system, ("touch crafted_code_ran",))


def row_crafted(cwd):
    import torch

    run_dir = trained(cwd)
    ckpt = resumable(run_dir)
    torch.save(dict(ckpt, envs=[Crafted()]), os.path.join(run_dir, "checkpoint.pt"))
    out = run(["--resume", run_dir], cwd)
    show(
        "crafted",
        f"--resume of a crafted checkpoint (its code ran: {os.path.exists(os.path.join(cwd, 'crafted_code_ran'))})",
        out,
    )


def row_full_disk(cwd):
    # A run whose checkpoint and model files pass `ulimit -f` (as a full disk would refuse them), then evaluates.
    cmd = (
        f"ulimit -f 20; exec {sys.executable} {os.path.join(ROOT, 'ppo.py')} --env-id Hopper-v4 --total-timesteps 256 "
        "--num-steps 128 --update-epochs 1 --eval-episodes 1 --save-model --checkpoint-every 1"
    )
    out = subprocess.run(["bash", "-c", cmd], cwd=cwd, env=ENV, capture_output=True, text=True)
    errors = [line for line in out.stdout.splitlines() if line.startswith("error:")]
    tmp = glob.glob(os.path.join(cwd, "runs", "*", "*.tmp"))
    print(
        f"full-disk   ulimit -f 20 (KiB) with --save-model: exit {out.returncode}; {len(errors)} error lines, e.g. {errors[:1]}"
    )
    print(f"            .tmp files left: {len(tmp)}; evaluated: {'eval Hopper-v4' in out.stdout}")


def row_stop(cwd):
    proc = subprocess.Popen(
        [sys.executable, os.path.join(ROOT, "ppo.py"), "--total-timesteps", "100000", "--num-steps", "256", "--update-epochs", "1"],
        cwd=cwd, env=ENV, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    time.sleep(8)
    proc.send_signal(signal.SIGTERM)
    out, _ = proc.communicate()
    print(
        f"stop        SIGTERM before the first checkpoint (every 10 iterations): exit {proc.returncode}: {out.strip().splitlines()[-1]}"
    )


def row_load_model(cwd):
    import torch

    run_dir = trained(cwd, "--save-model")
    path = os.path.join(run_dir, "ppo.model")
    good = torch.load(path, weights_only=True)
    changes = {
        "a missing flag": lambda m: m["args"].pop("norm_obs"),
        "an unknown base": lambda m: m["args"].update(base="other"),
        "args a list": lambda m: m.update(args=[1, 2]),
        "NaN weights": lambda m: m["model"]["critic.0.weight"].fill_(float("nan")),
    }
    for what, change in changes.items():
        model = {k: (dict(v) if isinstance(v, dict) else v) for k, v in good.items()}
        model["model"] = {k: v.clone() for k, v in good["model"].items()}
        change(model)
        torch.save(model, path)
        show(
            "load-model", f"--load-model of a model file with {what}", run(["--load-model", path, "--eval-episodes", "1"], cwd)
        )


def row_sizes(cwd):
    show("sizes", "--update-epochs 1000000", run(["--update-epochs", "1000000"], cwd))
    show("sizes", "fwvpo_ppo.py --num-function-samples 1000", run(["--num-function-samples", "1000"], cwd, "fwvpo_ppo.py"))


def limited(kib, flags, cwd):
    cmd = f"ulimit -f {kib}; exec {sys.executable} {os.path.join(ROOT, 'ppo.py')} {' '.join(flags)}"
    return subprocess.run(["bash", "-c", cmd], cwd=cwd, env=ENV, capture_output=True, text=True)


def row_log_full(cwd):
    # the tensorboard log past `ulimit -f` mid-run, then --save-model's file past it at the end
    flags = ["--total-timesteps", "50000", "--num-steps", "500", "--update-epochs", "1", "--checkpoint-every", "0"]
    show("log-full", "ulimit -f 8 (KiB): the log mid-run", limited(8, [*flags, "--eval-episodes", "0"], cwd))
    flags[1] = "1000"
    out = limited(40, [*flags, "--eval-episodes", "2", "--save-model"], cwd)
    show("log-full", f"ulimit -f 40 with --save-model (evaluated: {'eval CartPole-v1' in out.stdout})", out)


def row_bad_checkpoint(cwd):
    import torch

    run_dir = trained(cwd, "--save-model")
    ckpt = resumable(run_dir)
    ckpt["agent"]["obs_normalizer.mean"].fill_(float("nan"))
    torch.save(ckpt, os.path.join(run_dir, "checkpoint.pt"))
    show("bad-checkpoint", "--resume of a checkpoint with NaN in obs_normalizer.mean", run(["--resume", run_dir], cwd))
    path = os.path.join(run_dir, "ppo.model")
    model = torch.load(path, weights_only=True)
    model["model"]["obs_normalizer.var"].fill_(-1.0)
    torch.save(model, path)
    show("bad-checkpoint", "--load-model of a model with a negative variance", run(["--load-model", path], cwd))


def row_track(cwd):
    env = {k: v for k, v in ENV.items() if not k.startswith("WANDB_")}
    for what, extra in (
        ("no key", {}),
        ("a key, a server that refuses", dict(WANDB_API_KEY="a" * 40, WANDB_BASE_URL="http://127.0.0.1:9")),
    ):
        begin = time.time()
        out = run(["--track", *TINY], cwd, env=dict(env, HOME=cwd, **extra), stdin=subprocess.DEVNULL)
        left = os.path.isdir(os.path.join(cwd, "runs"))
        show("track", f"--track with {what} ({time.time() - begin:.0f} s, run folder left: {left})", out)


def row_ray_http(cwd):
    import http.server
    import threading

    class Quiet(http.server.BaseHTTPRequestHandler):
        def log_message(self, *args):
            pass

    server = http.server.HTTPServer(("127.0.0.1", 0), Quiet)
    threading.Thread(target=server.serve_forever, daemon=True).start()
    begin = time.time()
    out = run(["fig6", "--budget", "smoke", "--ray", f"127.0.0.1:{server.server_port}", "--results-dir", "r", "--report", "R.md"],
              cwd, "benchmark/reproduce.py")  # fmt: skip
    show("ray-http", f"reproduce.py --ray at an HTTP server ({time.time() - begin:.0f} s)", out)
    server.shutdown()


ROWS = {name[4:].replace("_", "-"): f for name, f in globals().items() if name.startswith("row_")}


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--row", choices=sorted(ROWS), nargs="*", default=sorted(ROWS))
    opts = parser.parse_args()
    for name in opts.row:
        with tempfile.TemporaryDirectory() as cwd:
            ROWS[name](cwd)


if __name__ == "__main__":
    main()
