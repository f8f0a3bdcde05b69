"""Cost of a training script: its SPS and peak memory over a fixed number of steps, against the SPS
of random-action stepping through the same env wrappers, measured in the same run.

    python benchmark/benchmark.py --env-id Hopper-v4 --steps 20480
    python benchmark/benchmark.py --env-id CartPole-v1 --scripts ppo.py fwvpo_ppo.py

Each script trains in its own process (one torch thread, as the scripts default to), one after the
other, `--repeats` rounds in turn, so that a change in the machine's load falls on every script alike;
each figure is the median over the rounds, and later scripts are also reported as a ratio to the first.
Extra training flags for every script go after `--`: `... --scripts ppo.py -- --num-envs 2`.
"""

import argparse
import glob
import importlib.util
import os
import shlex
import statistics
import subprocess
import sys
import time

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def load_script(path):
    spec = importlib.util.spec_from_file_location(os.path.basename(path)[:-3], path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def random_action_sps(script_path, env_id, steps, seed, extra):
    """SPS of random actions through the script's own training wrappers (`make_vec_env`)."""
    module = load_script(script_path)
    import tyro

    args = module.resolve_args(tyro.cli(module.Args, args=["--env-id", env_id, "--seed", str(seed), *extra]))
    envs = module.make_vec_env(args, "benchmark", seed, args.num_envs)
    envs.reset(seed=seed)
    envs.action_space.seed(seed)
    start = time.perf_counter()
    done = 0
    while done < steps:
        envs.step(envs.action_space.sample())
        done += args.num_envs
    sps = done / (time.perf_counter() - start)
    envs.close()
    return sps


def last_scalar(run_dir, tag):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return acc.Scalars(tag)[-1].value


def train_cost(script_path, env_id, steps, seed, extra):
    """Training SPS (the script's own `charts/SPS`, start-up excluded) and peak RSS in MiB."""
    exp_name = f"benchmark_{os.path.basename(script_path)[:-3]}_{int(time.time() * 1000)}"
    cmd = [
        sys.executable,
        script_path,
        "--env-id",
        env_id,
        "--total-timesteps",
        str(steps),
        "--seed",
        str(seed),
        "--exp-name",
        exp_name,
        "--eval-episodes",
        "0",
        *extra,
    ]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    proc = subprocess.Popen(cmd, cwd=ROOT, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    stderr = proc.stderr.read()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"error: {' '.join(cmd)} failed:\n{stderr[-2000:]}")
    run_dir = glob.glob(os.path.join(ROOT, "runs", f"{env_id}__{exp_name}__*"))[0]
    return last_scalar(run_dir, "charts/SPS"), usage.ru_maxrss / 1024


def main():
    argv = sys.argv[1:]
    extra = argv[argv.index("--") + 1 :] if "--" in argv else []
    argv = argv[: argv.index("--")] if "--" in argv else argv
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--env-id", default="Hopper-v4")
    parser.add_argument(
        "--scripts",
        nargs="+",
        default=["ppo.py"],
        help="training scripts, the first is the reference; one may carry flags of its own: 'ppo.py --checkpoint-every 1'",
    )
    parser.add_argument("--steps", type=int, default=20480, help="training steps per script")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--repeats", type=int, default=1, help="rounds of every script in turn; medians are reported")
    opts = parser.parse_args(argv)
    if opts.steps <= 0 or opts.repeats <= 0:
        raise SystemExit("error: --steps and --repeats must be positive")
    for s in opts.scripts:
        if not os.path.isfile(os.path.join(ROOT, shlex.split(s)[0])):
            raise SystemExit(f"error: no script {s}")

    rand = random_action_sps(os.path.join(ROOT, shlex.split(opts.scripts[0])[0]), opts.env_id, opts.steps, opts.seed, extra)
    print(f"{opts.env_id}, {opts.steps} steps, extra flags {extra or 'none'}, {opts.repeats} round(s)")
    print(f"random actions through the same wrappers: {rand:.0f} SPS")
    figures = {s: [] for s in opts.scripts}
    for round_ in range(opts.repeats):
        for s in opts.scripts:
            script, *own = shlex.split(s)
            figures[s].append(train_cost(os.path.join(ROOT, script), opts.env_id, opts.steps, opts.seed, [*extra, *own]))
            print(f"  round {round_ + 1}: {s} {figures[s][-1][0]:.0f} SPS", flush=True)
    print(f"{'script':<40}{'SPS':>8}{'/ random':>10}{'/ first':>9}{'peak MiB':>10}   (medians)")
    first = None
    for s in opts.scripts:
        sps, mem = statistics.median(f[0] for f in figures[s]), statistics.median(f[1] for f in figures[s])
        first = first or sps
        print(f"{s:<40}{sps:>8.0f}{sps / rand:>10.3f}{sps / first:>9.3f}{mem:>10.0f}", flush=True)


if __name__ == "__main__":
    main()
