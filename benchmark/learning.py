"""Learning check: train a script on an env for several seeds and report the mean return of the last
20 training episodes per seed, and mean ± sample std over seeds. A benchmark, not a test: it takes minutes.

    python benchmark/learning.py --script ppo.py --env-id CartPole-v1 --total-timesteps 300000
    python benchmark/learning.py --script fwvpo_ppo.py --env-id CartPole-v1 --jobs 2 -- --paper-obs-noise

Seeds run as separate processes, `--jobs` at a time. Flags after `--` go to the training script.
Each run keeps its tensorboard folder under runs/; the summary is printed and written as JSON to
benchmark/results/<script>_<env>_<tag>.json, with each run's learning curve (the step and return of every
training episode) and its evaluation (eval.json) where it has one.
"""

import argparse
import glob
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def episode_returns(run_dir):
    """The (step, return) of every training episode."""
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return np.array([(e.step, e.value) for e in acc.Scalars("charts/episodic_return")])


def main():
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", default="ppo.py")
    parser.add_argument("--env-id", default="CartPole-v1")
    parser.add_argument("--total-timesteps", type=int, default=300_000)
    parser.add_argument("--seeds", type=int, nargs="+", default=[1, 2, 3])
    parser.add_argument("--jobs", type=int, default=1, help="seeds trained at once")
    parser.add_argument("--last", type=int, default=20, help="episodes averaged at the end of each run")
    parser.add_argument("--tag", default="default", help="names the result file, e.g. 'noise'")
    opts = parser.parse_args(argv)
    if opts.total_timesteps <= 0 or opts.jobs <= 0 or opts.last <= 0:
        raise SystemExit("error: --total-timesteps, --jobs and --last must be positive")
    if not os.path.isfile(os.path.join(ROOT, opts.script)):
        raise SystemExit(f"error: no script {opts.script}")

    if len(set(opts.seeds)) != len(opts.seeds):
        raise SystemExit(f"error: --seeds has a seed twice: {opts.seeds}")

    stamp = int(time.time())
    exp = f"learn_{opts.script[:-3]}_{opts.tag}_{stamp}"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    pending, running, runs = list(opts.seeds), [], {}
    logs = os.path.join(ROOT, "benchmark", "results")
    os.makedirs(logs, exist_ok=True)
    # A SIGTERM ends this driver as Ctrl-C does: its runs are stopped, and what finished is written.
    signal.signal(signal.SIGTERM, signal.default_int_handler)
    failure, last_report = None, time.time()
    try:
        while (pending or running) and failure is None:
            while pending and len(running) < opts.jobs:
                seed = pending.pop(0)
                cmd = [
                    sys.executable,
                    opts.script,
                    "--env-id",
                    opts.env_id,
                    "--seed",
                    str(seed),
                    "--total-timesteps",
                    str(opts.total_timesteps),
                    "--exp-name",
                    exp,
                    *extra,
                ]
                log_path = os.path.join(logs, f"{exp}_seed{seed}.log")
                with open(log_path, "w") as log:
                    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)
                running.append((seed, proc, log_path))
                print(f"started seed {seed} (log {os.path.relpath(log_path, ROOT)}):", " ".join(cmd), flush=True)
            time.sleep(5)
            if time.time() - last_report > 60:
                last_report = time.time()
                for seed, _, log_path in running:
                    print(f"  seed {seed}: {last_progress_line(log_path)}", flush=True)
            for item in list(running):
                seed, proc, log_path = item
                if proc.poll() is None:
                    continue
                running.remove(item)
                if proc.returncode != 0:
                    failure = f"seed {seed} failed (exit {proc.returncode}); see {os.path.relpath(log_path, ROOT)}"
                    break
                run_dir = glob.glob(os.path.join(ROOT, "runs", f"{opts.env_id}__{exp}__{seed}__*"))[0]
                curve = episode_returns(run_dir)
                r = curve[:, 1]
                runs[seed] = dict(
                    run_dir=os.path.relpath(run_dir, ROOT),
                    episodes=len(r),
                    last=float(r[-opts.last :].mean()),
                    curve=[[int(step), float(ret)] for step, ret in curve],
                )
                eval_path = os.path.join(run_dir, "eval.json")
                if os.path.isfile(eval_path):
                    with open(eval_path) as f:
                        runs[seed]["eval"] = json.load(f)
                print(f"seed {seed}: mean return of the last {opts.last} episodes {runs[seed]['last']:.1f}", flush=True)
    except KeyboardInterrupt:
        failure = "stopped"
    finally:
        for seed, proc, _ in running:  # no run outlives its driver
            proc.terminate()
        for seed, proc, _ in running:
            proc.wait()

    finished = [s for s in opts.seeds if s in runs]
    lasts = np.array([runs[s]["last"] for s in finished])
    summary = dict(
        script=opts.script,
        env_id=opts.env_id,
        total_timesteps=opts.total_timesteps,
        extra=extra,
        seeds=runs,
        complete=failure is None,
        mean=float(lasts.mean()) if len(lasts) else None,
        std=float(lasts.std(ddof=1)) if len(lasts) > 1 else None,
    )
    suffix = "" if failure is None else "_incomplete"
    path = os.path.join(logs, f"{opts.script[:-3]}_{opts.env_id}_{opts.tag}{suffix}.json")
    with open(path + ".tmp", "w") as f:
        json.dump(summary, f, indent=2)
    os.replace(path + ".tmp", path)
    if len(lasts):
        spread = f" ± {summary['std']:.1f} (sample std)" if len(lasts) > 1 else ""
        print(
            f"{opts.script} {opts.env_id} {opts.total_timesteps} steps {' '.join(extra)}: "
            f"{lasts.mean():.1f}{spread} over seeds {finished} ({', '.join(f'{x:.1f}' for x in lasts)})"
        )
    print(f"written to {os.path.relpath(path, ROOT)}")
    if failure is not None:
        raise SystemExit(f"error: {failure}; the seeds that finished are in {os.path.relpath(path, ROOT)}")


def last_progress_line(log_path):
    """The newest progress line a run has printed, or where its log is."""
    with open(log_path, errors="replace") as f:
        lines = [line.strip() for line in f if line.startswith("step ")]
    return lines[-1] if lines else f"no progress yet ({os.path.relpath(log_path, ROOT)})"


if __name__ == "__main__":
    main()
