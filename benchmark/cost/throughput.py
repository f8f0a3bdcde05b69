"""Cost of a training script: its SPS and peak memory over a fixed number of steps, against the SPS
of random-action stepping through the same env wrappers, measured in the same run.

    python benchmark/cost/throughput.py --env-id Hopper-v4 --steps 20480
    python benchmark/cost/throughput.py --env-id CartPole-v1 --scripts ppo.py fwvpo_ppo.py

Each script trains in its own process (one torch thread, as the scripts default to), one after the
other, `--repeats` rounds in turn, so that a change in the machine's load falls on every script alike;
each figure is the median over the rounds, and later scripts are also reported as a ratio to the first.
Random stepping is measured at the start of every round, and `/ random` is the median of each round's
script SPS over that round's random stepping.
Extra training flags for every script go after `--`: `... --scripts ppo.py -- --num-envs 2`.

`--external NAME=COMMAND` adds a program from outside the project to the rounds, e.g. CleanRL's
file kept in a folder of its own (`{env_id}`, `{steps}` and `{seed}` are filled in; it runs in a
scratch folder with the torch threads it chooses):

    python benchmark/cost/throughput.py --env-id Hopper-v4 --repeats 3 --scripts ppo.py \
        --external "cleanrl=python ../cleanrl/ppo_continuous_action.py --env-id {env_id} --total-timesteps {steps} --seed {seed} --no-cuda" \
        -- --base cleanrl

A script may carry flags of its own, e.g. the speed-up of several envs: `--scripts ppo.py "ppo.py --num-envs 4"`.

Every row gives the SPS over the whole process (start-up included, `wall`) and per CPU-second
(`cpu`: user and system time of the process, so that a program using two threads is not credited
for it), the scripts' own `charts/SPS` (start-up excluded), and the peak memory. `--phases` then
prints where each script's time goes (benchmark/cost/phase_times.py).
"""

import argparse
import glob
import os
import shlex
import statistics
import subprocess
import sys
import tempfile
import time
import warnings

from benchmark.runner import ROOT, load_script, script_args, split_at_dashes
from benchmark.scalars import read_scalars


def random_action_sps(script_path, env_id, steps, seed, extra):
    """SPS of random actions through the script's own training wrappers (`make_vec_env`)."""
    module = load_script(script_path)
    args = module.resolve_args(script_args(module, ["--env-id", env_id, "--seed", str(seed), *extra]))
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
    return read_scalars(run_dir)[tag][-1][1]


def _measure(cmd, cwd, env):
    """Runs cmd to its end: (wall seconds, CPU seconds, peak RSS in MiB); a one-line error if it fails."""
    begin = time.perf_counter()
    proc = subprocess.Popen(cmd, cwd=cwd, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    _, status, usage = os.wait4(proc.pid, 0)
    wall = time.perf_counter() - begin
    stderr = proc.stderr.read()
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"error: {' '.join(cmd)} failed:\n{stderr[-2000:]}")
    return wall, usage.ru_utime + usage.ru_stime, usage.ru_maxrss / 1024


def external_cost(template, env_id, steps, seed):
    """An outside program's cost over `steps` steps, run in a scratch folder."""
    cmd = shlex.split(template.format(env_id=env_id, steps=steps, seed=seed))
    with tempfile.TemporaryDirectory() as scratch:
        wall, cpu, mem = _measure(cmd, scratch, dict(os.environ))
    return dict(sps=None, wall=steps / wall, cpu=steps / cpu, mem=mem)


def train_cost(script_path, env_id, steps, seed, extra):
    """Training SPS (the script's own `charts/SPS`, start-up excluded), SPS over the process's wall and
    CPU time, and peak RSS in MiB."""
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
    wall, cpu, mem = _measure(cmd, ROOT, dict(os.environ, OMP_NUM_THREADS="1"))
    run_dir = glob.glob(os.path.join(ROOT, "runs", f"{env_id}__{exp_name}__*"))[0]
    return dict(sps=last_scalar(run_dir, "charts/SPS"), wall=steps / wall, cpu=steps / cpu, mem=mem)


def main():
    # gymnasium warns at every make of an older env version; the scripts say it once, plainly
    warnings.filterwarnings("ignore", message=".*is out of date.*", category=DeprecationWarning)
    argv = sys.argv[1:]
    argv, extra = split_at_dashes(argv)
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
    parser.add_argument(
        "--external",
        action="append",
        default=[],
        metavar="NAME=COMMAND",
        help="a program from outside the project, in the rounds with the scripts; {env_id}, {steps}, {seed} filled in",
    )
    parser.add_argument(
        "--phases", action="store_true", help="then where each script's time goes (benchmark/cost/phase_times.py)"
    )
    opts = parser.parse_args(argv)
    externals = {}
    for e in opts.external:
        name, sep, template = e.partition("=")
        if not sep or not name or not template.strip():
            raise SystemExit(f"error: --external takes NAME=COMMAND, got {e!r}")
        externals[name] = template
    if opts.steps <= 0 or opts.repeats <= 0:
        raise SystemExit("error: --steps and --repeats must be positive")
    for s in opts.scripts:
        if not os.path.isfile(os.path.join(ROOT, shlex.split(s)[0])):
            raise SystemExit(f"error: no script {s}")

    print(f"{opts.env_id}, {opts.steps} steps, extra flags {extra or 'none'}, {opts.repeats} round(s)")
    first_script = os.path.join(ROOT, shlex.split(opts.scripts[0])[0])
    figures = {s: [] for s in [*opts.scripts, *externals]}
    rand = []  # random stepping in every round, so that a script is compared with the env at the same moment
    for round_ in range(opts.repeats):
        rand.append(random_action_sps(first_script, opts.env_id, opts.steps, opts.seed, extra))
        print(f"  round {round_ + 1}: random actions through the same wrappers: {rand[-1]:.0f} SPS", flush=True)
        for s in figures:
            if s in externals:
                figures[s].append(external_cost(externals[s], opts.env_id, opts.steps, opts.seed))
            else:
                script, *own = shlex.split(s)
                figures[s].append(train_cost(os.path.join(ROOT, script), opts.env_id, opts.steps, opts.seed, [*extra, *own]))
            f = figures[s][-1]
            own_sps = "" if f["sps"] is None else f"{f['sps']:.0f} SPS, "
            print(
                f"  round {round_ + 1}: {s}: {own_sps}{f['wall']:.0f} wall, {f['cpu']:.0f} cpu, peak {f['mem']:.0f} MiB",
                flush=True,
            )
    print(f"random actions through the same wrappers: {statistics.median(rand):.0f} SPS (median)")
    print(
        f"{'script':<40}{'SPS':>7}{'/ random':>9}{'wall':>7}{'cpu':>7}{'wall / first':>13}{'cpu / first':>12}{'peak MiB':>9}"
        "   (medians)"
    )
    first = None
    for s, rounds in figures.items():
        med = {k: None if rounds[0][k] is None else statistics.median(r[k] for r in rounds) for k in rounds[0]}
        first = first or med
        to_random = None if med["sps"] is None else statistics.median(r["sps"] / x for r, x in zip(rounds, rand))
        own = ("–", "–") if med["sps"] is None else (f"{med['sps']:.0f}", f"{to_random:.3f}")
        print(
            f"{s:<40}{own[0]:>7}{own[1]:>9}{med['wall']:>7.0f}{med['cpu']:>7.0f}{med['wall'] / first['wall']:>13.3f}"
            f"{med['cpu'] / first['cpu']:>12.3f}{med['mem']:>9.0f}",
            flush=True,
        )
    if opts.phases:
        for s in opts.scripts:
            script = shlex.split(s)[0]
            cmd = [
                sys.executable,
                os.path.join(ROOT, "benchmark", "cost", "phase_times.py"),
                "--script",
                script,
                "--env-id",
                opts.env_id,
            ]
            cmd += ["--steps", str(opts.steps), "--", *extra, *shlex.split(s)[1:]]
            subprocess.run(cmd, env=dict(os.environ, OMP_NUM_THREADS="1"), check=True)


if __name__ == "__main__":
    main()
