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

    stamp = int(time.time())
    exp = f"learn_{opts.script[:-3]}_{opts.tag}_{stamp}"
    env = dict(os.environ, OMP_NUM_THREADS="1")
    pending, running, runs = list(opts.seeds), [], {}
    logs = os.path.join(ROOT, "benchmark", "results")
    os.makedirs(logs, exist_ok=True)
    while pending or running:
        while pending and len(running) < opts.jobs:
            seed = pending.pop(0)
            cmd = [sys.executable, opts.script, "--env-id", opts.env_id, "--seed", str(seed),
                   "--total-timesteps", str(opts.total_timesteps), "--exp-name", exp, *extra]
            log = open(os.path.join(logs, f"{exp}_seed{seed}.log"), "w")
            running.append((seed, subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT), cmd))
            print("started:", " ".join(cmd), flush=True)
        time.sleep(5)
        for item in list(running):
            seed, proc, cmd = item
            if proc.poll() is not None:
                running.remove(item)
                if proc.returncode != 0:
                    raise SystemExit(f"error: seed {seed} failed (exit {proc.returncode}); see {logs}/{exp}_seed{seed}.log")
                run_dir = glob.glob(os.path.join(ROOT, "runs", f"{opts.env_id}__{exp}__{seed}__*"))[0]
                curve = episode_returns(run_dir)
                r = curve[:, 1]
                runs[seed] = dict(run_dir=os.path.relpath(run_dir, ROOT), episodes=len(r), last=float(r[-opts.last :].mean()),
                                  curve=[[int(step), float(ret)] for step, ret in curve])
                eval_path = os.path.join(run_dir, "eval.json")
                if os.path.isfile(eval_path):
                    with open(eval_path) as f:
                        runs[seed]["eval"] = json.load(f)
                print(f"seed {seed}: mean return of the last {opts.last} episodes {runs[seed]['last']:.1f}", flush=True)

    lasts = np.array([runs[s]["last"] for s in opts.seeds])
    summary = dict(script=opts.script, env_id=opts.env_id, total_timesteps=opts.total_timesteps, extra=extra,
                   seeds=runs, mean=float(lasts.mean()), std=float(lasts.std(ddof=1)) if len(lasts) > 1 else 0.0)
    path = os.path.join(logs, f"{opts.script[:-3]}_{opts.env_id}_{opts.tag}.json")
    with open(path, "w") as f:
        json.dump(summary, f, indent=2)
    print(f"{opts.script} {opts.env_id} {opts.total_timesteps} steps {' '.join(extra)}: "
          f"{summary['mean']:.1f} ± {summary['std']:.1f} (sample std) over seeds {opts.seeds} ({', '.join(f'{x:.1f}' for x in lasts)})")
    print(f"written to {os.path.relpath(path, ROOT)}")


if __name__ == "__main__":
    main()
