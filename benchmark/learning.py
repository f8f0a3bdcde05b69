"""Learning check: train a script on an env for several seeds and report the mean return of the last
20 training episodes per seed, and mean ± sample std over seeds. A benchmark, not a test: it takes minutes.

    python benchmark/learning.py --script ppo.py --env-id CartPole-v1 --total-timesteps 300000
    python benchmark/learning.py --script fwvpo_ppo.py --env-id CartPole-v1 --jobs 2 -- --paper-obs-noise

Seeds run as separate processes, `--jobs` at a time. Flags after `--` go to the training script.
Each run keeps its tensorboard folder under runs/; the summary is printed and written as JSON to
benchmark/results/<script>_<env>_<tag>.json, with each run's learning curve (the step and return of every
training episode), its evaluation (eval.json) where it has one, and the commit and package versions
that finished it (which benchmark/adopt.py stores with the run).

A tag names one experiment, and a stopped one goes on: the summary is written after every seed
(`..._incomplete.json` until all are in), the same command again skips the seeds it holds and resumes
the others from their checkpoints (runs/<env>__learn_<script>_<tag>__<seed>__*). A new experiment
needs a new tag: a tag whose stored summary or stopped runs were made with other flags is refused.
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

from benchmark.mechanism import of_run_dir
from benchmark.runner import ROOT, die_with_parent, git_commit, lock_file, lock_name, package_versions, split_at_dashes
from benchmark.scalars import read_scalars


def episode_returns(run_dir):
    """The (step, return) of every training episode, (0, 2) when none ended."""
    episodes = read_scalars(run_dir).get("charts/episodic_return")
    if episodes is None:
        return np.zeros((0, 2))
    return np.array(episodes)


def main():
    argv = sys.argv[1:]
    argv, extra = split_at_dashes(argv)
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
    exp = f"learn_{opts.script[:-3]}_{opts.tag}"
    from fwvpo_utils.flags import SAFE_NAME

    # the tag names the summary's file and the runs' --exp-name: the scripts' rule for a name holds for both
    if not SAFE_NAME.fullmatch(opts.tag) or not SAFE_NAME.fullmatch(exp):
        raise SystemExit(
            f"error: --tag {opts.tag!r} must be 1-{100 - len(exp) + len(opts.tag)} letters, digits, '.', '_' or '-', "
            "not starting with '.' or '-' (it names the summary's file and the runs' folders)"
        )
    # one driver per tag, held until main returns: a second would train the first's seeds again
    _held = lock_file(
        lock_name("learning", f"{opts.script[:-3]}_{opts.env_id}_{opts.tag}"),
        f"the tag {opts.tag} of {opts.script} on {opts.env_id}",
    )
    env = dict(os.environ, OMP_NUM_THREADS="1")
    logs = os.path.join(ROOT, "benchmark", "results")
    os.makedirs(logs, exist_ok=True)
    path = os.path.join(logs, f"{opts.script[:-3]}_{opts.env_id}_{opts.tag}")
    runs = stored_seeds(path, opts.total_timesteps, extra)
    pending, running = [s for s in opts.seeds if s not in runs], []
    if runs:
        print(f"seeds {sorted(runs)} are stored in {os.path.relpath(path, ROOT)}*.json: not run again", flush=True)
    for seed in pending:
        refuse_other_flags(resumable(opts.env_id, exp, seed), command(opts, exp, seed, extra)[2:])
    if not runs:
        # the flags are on disk before any run starts: a stopped invocation is held to them
        write_summary(path, opts, extra, runs, complete=False)
    # A SIGTERM ends this driver as Ctrl-C does (its runs are stopped, and what finished is written),
    # and it exits as the training scripts do, 128 + the signal's number.
    stopped_by = [None]

    def stop(signum, frame):
        stopped_by[0] = signum
        raise KeyboardInterrupt

    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, stop)
    failure, last_report = None, time.time()
    try:
        while (pending or running) and failure is None:
            while pending and len(running) < opts.jobs:
                seed = pending.pop(0)
                cmd = command(opts, exp, seed, extra)
                stopped = resumable(opts.env_id, exp, seed)
                if stopped is not None:  # its own flags are in its checkpoint
                    cmd = [sys.executable, opts.script, "--resume", os.path.relpath(stopped, ROOT)]
                log_path = os.path.join(logs, f"{exp}_seed{seed}.log")
                with open(log_path, "a") as log:
                    proc = subprocess.Popen(
                        cmd, cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT, preexec_fn=die_with_parent()
                    )
                running.append((seed, proc, log_path))
                if stopped_by[0] is not None:  # it came during the fork: raised in an at-fork hook, Python ignores it
                    raise KeyboardInterrupt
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
                run_dir = run_dirs(opts.env_id, exp, seed)[-1]
                curve = episode_returns(run_dir)
                r = curve[:, 1]
                runs[seed] = dict(
                    run_dir=os.path.relpath(run_dir, ROOT),
                    episodes=len(r),
                    last=float(r[-opts.last :].mean()) if len(r) else None,
                    curve=[[int(step), float(ret)] for step, ret in curve],
                    mechanism=of_run_dir(run_dir),  # what the arm is: sigma's change, each term's share
                    # the code and packages that finished the seed (a resumed seed's earlier parts are not
                    # recorded: resume a tag's runs in one frozen checkout)
                    commit=git_commit(ROOT),
                    versions=package_versions(),
                )
                eval_path = os.path.join(run_dir, "eval.json")
                if os.path.isfile(eval_path):
                    with open(eval_path) as f:
                        runs[seed]["eval"] = json.load(f)
                if len(r):
                    print(f"seed {seed}: mean return of the last {opts.last} episodes {runs[seed]['last']:.1f}", flush=True)
                else:
                    print(f"seed {seed}: no episode ended in its {opts.total_timesteps} steps", flush=True)
                write_summary(path, opts, extra, runs, complete=not pending and not running)
    except KeyboardInterrupt:
        failure = signal.Signals(stopped_by[0] or signal.SIGINT)
    finally:
        for seed, proc, _ in running:  # no run outlives its driver
            proc.terminate()
        for seed, proc, _ in running:
            proc.wait()

    written, summary = write_summary(path, opts, extra, runs, complete=failure is None)
    finished = [s for s in sorted(runs) if runs[s]["last"] is not None]  # the summary's seeds, stored ones included
    lasts = np.array([runs[s]["last"] for s in finished])
    none = [s for s in sorted(runs) if runs[s]["last"] is None]
    what = f"{opts.script} {opts.env_id} {opts.total_timesteps} steps {' '.join(extra)}".rstrip()
    if len(lasts):
        spread = f" ± {summary['std']:.1f} (sample std)" if len(lasts) > 1 else ""
        print(
            f"{what}: {lasts.mean():.1f}{spread} over seeds {finished} ({', '.join(f'{x:.1f}' for x in lasts)})"
            + (f"; no episode ended in seeds {none}" if none else "")
        )
    elif none:
        print(f"{what}: no episode ended in seeds {none}, so there is no return to report")
    print(f"written to {os.path.relpath(written, ROOT)}")
    if isinstance(failure, signal.Signals):
        print(
            f"stopped by {failure.name}: the seeds that finished are in {os.path.relpath(written, ROOT)}, "
            "and the same command goes on with the others",
            flush=True,
        )
        raise SystemExit(128 + failure)
    if failure is not None:
        raise SystemExit(
            f"error: {failure}; the seeds that finished are in {os.path.relpath(written, ROOT)}, "
            "and the same command goes on with the others"
        )


def command(opts, exp, seed, extra):
    return [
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


def _same(value, given):
    """Whether the words `given` after a flag say `value`, the run's arg as its checkpoint holds it."""
    if isinstance(value, bool):
        return given in ([], ["True"], ["true"]) if value else given in (["False"], ["false"])
    if isinstance(value, (list, tuple)):
        return len(value) == len(given) and all(_same(v, [g]) for v, g in zip(value, given))
    if len(given) != 1:
        return False
    if value is None:
        return given[0] == "None"
    if isinstance(value, (int, float)):
        try:
            return float(given[0]) == value
        except ValueError:
            return False
    return str(value) == given[0]


def flag_differences(args, words):
    """The flags among a command's words (after its script) that a run with these args was not made with."""
    differ, i = [], 0
    while i < len(words):
        flag = words[i]
        given = []
        i += 1
        if "=" in flag:
            flag, value = flag.split("=", 1)
            given = [value]
        else:
            while i < len(words) and not words[i].startswith("--"):
                given.append(words[i])
                i += 1
        key = flag[2:].replace("-", "_")
        if key not in args and key.startswith("no_") and isinstance(args.get(key[3:]), bool) and not given:
            key, given = key[3:], ["False"]
        if key not in args:
            differ.append(f"{flag} (it has no such arg)")
        elif not _same(args[key], given):
            differ.append(f"{flag} {' '.join(given)}".rstrip() + f" (it has {args[key]!r})")
    return differ


def refuse_other_flags(run_dir, words):
    """Exits with one line when the stopped run a seed would resume was made with other flags than `words`:
    resuming it would file a run of those flags as this experiment."""
    if run_dir is None:
        return
    from fwvpo_utils.checkpoints import load_checkpoint_file

    path = os.path.relpath(os.path.join(run_dir, "checkpoint.pt"), ROOT)
    try:
        args = load_checkpoint_file(os.path.join(ROOT, path))["args"]
        if not isinstance(args, dict):
            raise TypeError("args is not a dict")
    except Exception as e:  # any file torch cannot read, or one without the run's args
        raise SystemExit(f"error: {path} holds no args to compare with this command ({type(e).__name__}); give another --tag")
    differ = flag_differences(args, words)
    if differ:
        raise SystemExit(
            f"error: {os.path.dirname(path)}, a stopped run of this tag, was not made with {', '.join(differ)}; "
            "give another --tag (or remove that folder to start it anew)"
        )


def run_dirs(env_id, exp, seed):
    """The run folders of one seed of an experiment, oldest first."""
    return sorted(glob.glob(os.path.join(ROOT, "runs", f"{env_id}__{exp}__{seed}__*")), key=os.path.getmtime)


def resumable(env_id, exp, seed):
    """The newest run folder of this seed that a checkpoint lets go on, or None."""
    dirs = [d for d in run_dirs(env_id, exp, seed) if os.path.isfile(os.path.join(d, "checkpoint.pt"))]
    return dirs[-1] if dirs else None


def stored_seeds(path, total_timesteps, extra):
    """The seeds an earlier invocation of this experiment finished (path without `.json`)."""
    # an incomplete summary is the newer one: a finished experiment given more seeds writes it beside the old
    for name in (path + "_incomplete.json", path + ".json"):
        if os.path.isfile(name):
            try:
                with open(name) as f:
                    summary = json.load(f)
                seeds = {int(seed): run for seed, run in summary["seeds"].items()}
                total, flags = summary["total_timesteps"], summary["extra"]
                if not all(isinstance(run, dict) and "last" in run for run in seeds.values()):
                    raise ValueError("a seed without its return")
            except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
                raise SystemExit(
                    f"error: {os.path.relpath(name, ROOT)} is not a readable summary ({type(e).__name__}: {e}); "
                    "remove it (its seeds run again) or give another --tag"
                )
            if not seeds and not summary.get("complete"):
                # written before any seed finished: a command whose runs failed at once holds nothing to keep
                # (a stopped run it left is held to its flags by its checkpoint, refuse_other_flags)
                continue
            if total != total_timesteps or flags != extra:
                raise SystemExit(
                    f"error: {os.path.relpath(name, ROOT)} holds this tag's runs with --total-timesteps "
                    f"{total} and flags {flags}; give another --tag"
                )
            return seeds
    return {}


def write_summary(path, opts, extra, runs, complete):
    """The summary, whole or not at all, as <path>.json once every seed is in, else <path>_incomplete.json."""
    lasts = np.array([runs[s]["last"] for s in sorted(runs) if runs[s]["last"] is not None])
    summary = dict(
        script=opts.script,
        env_id=opts.env_id,
        total_timesteps=opts.total_timesteps,
        extra=extra,
        seeds={str(s): runs[s] for s in sorted(runs)},
        complete=complete,
        mean=float(lasts.mean()) if len(lasts) else None,
        std=float(lasts.std(ddof=1)) if len(lasts) > 1 else None,
    )
    name = path + (".json" if complete else "_incomplete.json")
    with open(name + ".tmp", "w") as f:
        json.dump(summary, f, indent=2)
    os.replace(name + ".tmp", name)
    if complete and os.path.isfile(path + "_incomplete.json"):
        os.remove(path + "_incomplete.json")
    return name, summary


def last_progress_line(log_path):
    """The newest progress line a run has printed, or where its log is."""
    with open(log_path, errors="replace") as f:
        lines = [line.strip() for line in f if line.startswith("step ")]
    return lines[-1] if lines else f"no progress yet ({os.path.relpath(log_path, ROOT)})"


if __name__ == "__main__":
    main()
