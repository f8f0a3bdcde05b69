"""Tuning of the regularised arms' coefficients (issue 26), with Optuna: a TPE sampler and a
successive-halving pruner (asynchronous, as ASHA) fed the objective's running value while the
trainings log their episodes.

    python benchmark/tune.py FWVPO BNN-KL-PPO --budget local
    python benchmark/tune.py all --budget local --jobs 1
    python benchmark/tune.py FWVPO --env-id Hopper-v4 --budget local
    python benchmark/tune.py all --budget local --ray auto      # each seed a Ray task on a cluster
    python benchmark/tune.py --list

The objective, fixed before any run: a trial's score is the mean episodic return over the whole
run, its area under the curve, as claims.py's `auc` score computes it (the mean return of the last
`window` training episodes finished at or before each step of the budget's step grid, averaged
over the grid), averaged over the tuning seeds 101-103, which no verdict uses (claims.py's
evaluation seeds are 1-5, 1-10 at the paper budget), at the claim's budget (local: CartPole-v1 and
Acrobot-v1 100k steps, Hopper-v4 300k; smoke: 512 steps, seed 101, for the tests). Higher is
better. Every arm gets the same trials and the same steps per trial; its first trial is its
values before tuning (claims.py's `default` variant), the others TPE's. While a trial runs, its running
score after each grid step (the same average over the grid steps reached) goes to the pruner; a
trial below the best third of those that reached a rung (20 % and 60 % of the run) is stopped
there. The chosen values are those of the best trial that ran to its end.

Resumable: each study is an Optuna journal (JSON lines) under benchmark/results/tune/<budget>/;
trials stored there (finished, stopped by the pruner, or failed) are not run again, and a trial
left running by a stopped invocation (Ctrl-C, or a SIGTERM, which stops it the same way: its trainings
stopped, exit status 143) runs again from its start with the same values. Beside each
journal a summary (`<base>__<env>__<arm>.json`) holds the search space, the objective and every
trial's flags, score, seeds' scores and steps; `benchmark/tuned.py` reads the choice from it.
One invocation per study at a time: a second is refused, naming the first's PID (its lock is under
runs/tune_locks/, and a lock its holder left by dying is taken over).
"""

import argparse
import glob
import hashlib
import json
import math
import os
import shutil
import signal
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from typing import Dict, List, Optional, Sequence, Tuple

from benchmark import runner
from benchmark.scalars import read_scalars
from benchmark.tuned import TUNE_DIR, study_paths

TUNE_SEEDS = (101, 102, 103)  # no verdict uses them: claims.py's seeds are 1-10
OBJECTIVE = (
    "maximise the mean episodic return over the whole run (its area under the curve: the mean return of the "
    "last `window` training episodes finished at or before each step of a grid of `grid` steps, averaged over "
    "the grid, as claims.py's `auc`), averaged over the tuning seeds; the pruner sees the same average over "
    "the grid steps reached so far"
)


@dataclass(frozen=True)
class Param:
    """One flag searched log-uniformly in [low, high]; `default` is its value in claims.py's `default` variant
    (the scripts' default before any tuning)."""

    flag: str
    low: float
    high: float
    default: float

    @property
    def name(self) -> str:
        return self.flag.lstrip("-")


# The low ends put each term a thousand times below today's value, where its gradient is a small
# fraction of the surrogate's (benchmark/results/README.md, the gradient norms per term); the high
# ends 100 times above it. sigma's learning rate from frozen to ten times today's.
LR_SIGMA = Param("--learning-rate-sigma", 3e-6, 3e-2, 3e-3)
SPACES: Dict[str, Tuple[Param, ...]] = {
    "BNN-PPO": (LR_SIGMA,),
    "BNN-KL-PPO": (Param("--div-coef", 1e-4, 10.0, 0.1), LR_SIGMA),
    "BNN-W-PPO": (Param("--div-coef", 1e-3, 100.0, 1.0), LR_SIGMA),
    "fBNN-KL-PPO": (Param("--kl-coef", 1e-7, 1e-2, 1e-4), LR_SIGMA),
    "FWVPO": (
        Param("--alpha-old", 1e-4, 10.0, 0.1),
        Param("--alpha-prior", 1e-5, 1.0, 0.01),
        Param("--alpha-marginal", 1e-4, 10.0, 0.1),
        LR_SIGMA,
    ),
}


@dataclass(frozen=True)
class TuneArm:
    label: str
    script: str
    flags: Tuple[str, ...]  # the arm's own (claims.py), before the searched ones
    space: Tuple[Param, ...]

    @property
    def slug(self) -> str:
        return "".join(c if c.isalnum() else "-" for c in self.label).strip("-").lower()


@dataclass(frozen=True)
class TuneBudget:
    name: str
    steps: int
    seeds: Tuple[int, ...]
    trials: int
    window: int
    grid: int
    flags: Tuple[str, ...] = ()  # after the searched flags: the budget's (smoke's short rollouts)
    poll_s: float = 5.0  # how often a running trial's logs are read


def tune_arm(label: str, env_id: str) -> TuneArm:
    from benchmark.claims import ALL_SIX

    arm = next(a for a in ALL_SIX if a.label == label)
    return TuneArm(label, arm.script_for(env_id), arm.flags, SPACES[label])


def tune_budget(name: str, env_id: str, arm: TuneArm, trials: Optional[int] = None) -> TuneBudget:
    """The claims' budget of that name: its steps, window, grid and flags, on the tuning seeds."""
    from benchmark.claims import BUDGETS, family

    b = BUDGETS[name]
    seeds = TUNE_SEEDS if name != "smoke" else TUNE_SEEDS[:1]
    default_trials = {"local": 12, "smoke": 2}[name]
    flags = (*b.flags, *b.script_flags.get(arm.script, ()))
    trials = default_trials if trials is None else trials
    return TuneBudget(name, b.steps[family(env_id)], seeds, trials, b.window, b.grid, flags)


def grid_steps(budget: TuneBudget) -> List[int]:
    return [int(round(budget.steps * (i + 1) / budget.grid)) for i in range(budget.grid)]


def score_at(curve: Sequence[Sequence[float]], step: float, window: int) -> float:
    """stats.score_at (its rliable import is not needed here, nor on a Ray worker)."""
    returns = [r for s, r in curve if s <= step]
    return sum(returns[-window:]) / len(returns[-window:]) if returns else float("nan")


def running_auc(curve, grid: Sequence[int], window: int) -> float:
    """The mean of the grid scores that are not NaN (reproduce.py's nanmean), NaN if none is."""
    scores = [x for x in (score_at(curve, t, window) for t in grid) if not math.isnan(x)]
    return sum(scores) / len(scores) if scores else float("nan")


def _fmt(v: float) -> str:
    return f"{v:.3g}"


# ----------------------------------------------------------------------------- reading a running training


def read_progress(run_dirs: Sequence[str]) -> Tuple[List[List[float]], int]:
    """The episodes logged so far and the largest step of any scalar: every episode at or before
    that step has been logged (the writer writes in order)."""
    curve, last = [], -1
    for d in run_dirs:
        try:
            scalars = read_scalars(d)
        except Exception:  # a file being written: read it next time
            continue
        for events in scalars.values():
            if events:
                last = max(last, int(events[-1][0]))
        if "charts/episodic_return" in scalars:
            curve = [[int(s), float(v)] for s, v in scalars["charts/episodic_return"]]
    return curve, last


def _total_steps(spec: dict) -> int:
    return int(spec["args"][spec["args"].index("--total-timesteps") + 1])


def _run_dirs(work_dir: str, spec: dict, exp: str) -> List[str]:
    return sorted(glob.glob(os.path.join(work_dir, "runs", f"{spec['env_id']}__{exp}__{spec['seed']}__*")))


class LocalRun:
    """One training as runner.execute runs it here, its logs read while it runs."""

    def __init__(self, spec: dict, code_root: str, work_dir: str, log_path: str, exp: str):
        self.spec, self.work_dir, self.exp = spec, work_dir, exp
        self.curve, self.last_step, self.done, self.error, self.result = [], -1, False, None, None
        self._proc, self._stopping = None, False
        self._thread = threading.Thread(target=self._work, args=(code_root, log_path), daemon=True)
        self._thread.start()

    def _work(self, code_root, log_path):
        try:
            self.result = runner.execute(self.spec, code_root, self.work_dir, log_path, self._started, self.exp)
        except Exception as e:  # the script failed (or was stopped by the pruner)
            self.error = e

    def _started(self, proc):
        self._proc = proc
        if self._stopping:
            runner._stop(proc)

    def poll(self):
        finished = not self._thread.is_alive()
        if finished and self.result is not None:
            self.curve, self.last_step = self.result["curve"], _total_steps(self.spec)
        else:
            self.curve, self.last_step = read_progress(_run_dirs(self.work_dir, self.spec, self.exp))
        self.done = finished

    def stop(self):
        self._stopping = True
        if self._proc is not None:
            runner._stop(self._proc)
        self._thread.join()


def _ray_seed_task(spec: dict, exp: str, poll_s: float):
    """A Ray generator task: the training in a temporary folder of the worker; yields the new
    episodes and the last step as they are logged, then the compact result. Cancelled (the
    pruner), it stops the training."""
    code_root = os.getcwd()  # Ray's runtime_env working_dir: the code, shipped to the worker
    # runner from the shipped code, not by value: its module state (a loaded libc) does not pickle
    from benchmark import runner as shipped

    work_dir = tempfile.mkdtemp(prefix="fwvpo_tune_")
    box, procs = {}, []

    def work():
        try:
            box["result"] = shipped.execute(spec, code_root, work_dir, os.path.join(work_dir, "run.log"), procs.append, exp)
        except Exception as e:
            box["error"] = e

    thread = threading.Thread(target=work, daemon=True)
    thread.start()
    sent, last_sent = 0, -1
    try:
        while thread.is_alive():
            thread.join(poll_s)
            curve, last = read_progress(_run_dirs(work_dir, spec, exp))
            if len(curve) > sent or last > last_sent:
                yield ("progress", curve[sent:], last)
                sent, last_sent = len(curve), last
        if "error" in box:
            raise box["error"]
        yield ("result", box["result"])
    finally:
        for proc in procs:
            shipped._stop(proc)
        thread.join(timeout=60)
        shutil.rmtree(work_dir, ignore_errors=True)


class RayRun:
    def __init__(self, task, spec: dict, exp: str, poll_s: float):
        self.spec = spec
        self.curve, self.last_step, self.done, self.error, self.result = [], -1, False, None, None
        self._gen = task.options(num_returns="streaming").remote(spec, exp, poll_s)

    def poll(self):
        import ray

        while not self.done:
            ready, _ = ray.wait([self._gen], timeout=0)
            if not ready:
                return
            try:
                item = ray.get(next(self._gen))
            except StopIteration:
                self.done = True
                return
            except Exception as e:  # the task's RuntimeError, wrapped by Ray
                self.error, self.done = e, True
                return
            if item[0] == "progress":
                self.curve = self.curve + item[1]
                self.last_step = max(self.last_step, item[2])
            else:
                self.result = item[1]
                self.curve, self.last_step = self.result["curve"], _total_steps(self.spec)

    def stop(self):
        import ray

        if self.done:
            return
        ray.cancel(self._gen)
        # until the task has stopped its training: a worker shut down first would leave it running
        deadline = time.time() + 120
        while time.time() < deadline:
            try:
                ray.get(next(self._gen), timeout=max(1.0, deadline - time.time()))
            except Exception:  # StopIteration, the cancellation, or the timeout
                break
        self.done = True


def ray_init(address: str, code_root: str, local_cpus: int = 1):
    """As runner.run_ray starts Ray: the code travels as the job's working_dir."""
    import ray

    runner.ray_start(address, code_root, local_cpus, sys.modules[__name__])  # the task's code; it imports runner there
    return ray.remote(num_cpus=1, max_retries=0)(_ray_seed_task)


# ----------------------------------------------------------------------------- the study


class RunFailed(Exception):
    pass


INTERRUPTED = "interrupted: run again with the same values"


def _interrupted(t) -> bool:
    """Stopped rather than failed: marked so, or failed with no error of its own (Optuna records a
    trial that a Ctrl-C stopped as failed; a training that fails always leaves its error)."""
    from optuna.trial import TrialState

    return t.user_attrs.get("error") == INTERRUPTED or (t.state == TrialState.FAIL and "error" not in t.user_attrs)


def _values(t) -> dict:
    """A trial's values: its parameters, or a waiting trial's queued ones."""
    return t.params or t.system_attrs.get("fixed_params")


def _spec(arm: TuneArm, env_id: str, budget: TuneBudget, base: str, seed: int, flags: Sequence[str]) -> dict:
    args = (
        "--env-id",
        env_id,
        "--seed",
        str(seed),
        "--total-timesteps",
        str(budget.steps),
        "--base",
        base,
        *arm.flags,
        *flags,
        *budget.flags,
    )
    key = hashlib.sha1(json.dumps([arm.script, *args]).encode()).hexdigest()[:10]
    return dict(
        claim="tune",
        budget=budget.name,
        base=base,
        env_id=env_id,
        arm=arm.label,
        seed=seed,
        script=arm.script,
        args=list(args),
        key=key,
    )


def summarise(study, arm: TuneArm, env_id: str, budget: TuneBudget, base: str, trials: int) -> dict:
    from optuna.trial import TrialState

    rows, stopped = [], set()
    for t in study.get_trials(deepcopy=False):
        if t.state in (TrialState.RUNNING, TrialState.WAITING):
            continue
        if _interrupted(t):
            stopped.add(t.number)
        rows.append(
            dict(
                number=t.number,
                state=t.state.name.lower(),
                flags=t.user_attrs.get("flags"),
                values={k: float(_fmt(v)) for k, v in t.params.items()},
                score=t.value if t.state == TrialState.COMPLETE else None,  # Optuna keeps a pruned trial's last report
                running_score=[[s, round(v, 3)] for s, v in sorted(t.intermediate_values.items())],
                seed_scores=t.user_attrs.get("seed_scores"),
                steps_run=t.user_attrs.get("steps_run"),
                wall_s=t.user_attrs.get("wall_s"),
                error=t.user_attrs.get("error"),
            )
        )
    done = [r for r in rows if r["state"] == "complete"]
    best = max(done, key=lambda r: r["score"]) if done else None
    # the `default` values' trial: trial 0, or the trial that ran its values again once it was stopped
    first = next((r for r in rows if r["number"] == 0), None)
    default = first and next((r for r in rows if r["values"] == first["values"] and r["number"] not in stopped), first)
    return dict(
        arm=arm.label,
        env_id=env_id,
        budget=budget.name,
        base=base,
        script=arm.script,
        arm_flags=list(arm.flags),
        budget_flags=list(budget.flags),
        objective=OBJECTIVE,
        seeds=list(budget.seeds),
        steps=budget.steps,
        window=budget.window,
        grid=budget.grid,
        space=[dict(flag=p.flag, low=p.low, high=p.high, default=p.default, scale="log") for p in arm.space],
        sampler=study.user_attrs.get("sampler"),
        pruner=study.user_attrs.get("pruner"),
        trials_target=trials,
        trials_stored=len(rows) - len(stopped),
        complete=len(rows) - len(stopped) >= trials and best is not None,
        best=None if best is None else dict(number=best["number"], score=best["score"], flags=best["flags"]),
        default=default and dict(number=default["number"], state=default["state"], score=default["score"]),
        trials=rows,
    )


def _write_json(path: str, obj: dict):
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=1)
        f.write("\n")
    os.replace(path + ".tmp", path)


def tune(arm: TuneArm, env_id: str, budget: TuneBudget, base: str = "paper", results_dir: str = TUNE_DIR, **kw) -> dict:
    """Runs the trials of this arm's study that are not stored yet (up to budget.trials) and
    returns its summary; `kw` as _tune takes them. One process at a time on a study: a second would take
    the first's running trial for one a stopped invocation left, and mark it failed."""
    journal = study_paths(results_dir, budget.name, base, env_id, arm.slug)[0]
    with runner.holding(runner.lock_name("tune", os.path.abspath(journal)), f"the study {journal}"):
        return _tune(arm, env_id, budget, base, results_dir, **kw)


def _tune(
    arm: TuneArm,
    env_id: str,
    budget: TuneBudget,
    base: str,
    results_dir: str,
    code_root: str = runner.ROOT,
    work_dir: str = runner.ROOT,
    ray_address: Optional[str] = None,
    jobs: int = 1,
    log_dir: Optional[str] = None,
    verbose: bool = True,
) -> dict:
    """The study's missing trials run, its summary written. `jobs`: trials at once (each runs its seeds side by side)."""
    import optuna
    from optuna.storages.journal import JournalFileBackend, JournalStorage
    from optuna.trial import TrialState

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # each trial's line is ours, below
    journal, summary_path = study_paths(results_dir, budget.name, base, env_id, arm.slug)
    os.makedirs(os.path.dirname(journal), exist_ok=True)
    grid = grid_steps(budget)
    rung = max(1, budget.grid // 5)  # the first rung at 20 % of the run
    sampler_cfg = dict(name="TPESampler", seed=0, multivariate=True, n_startup_trials=max(2, budget.trials // 3))
    pruner_cfg = dict(
        name="SuccessiveHalvingPruner", min_resource=grid[rung - 1], reduction_factor=3, min_early_stopping_rate=0
    )
    sampler = optuna.samplers.TPESampler(
        seed=sampler_cfg["seed"], multivariate=True, n_startup_trials=sampler_cfg["n_startup_trials"]
    )
    pruner = optuna.pruners.SuccessiveHalvingPruner(min_resource=grid[rung - 1], reduction_factor=3, min_early_stopping_rate=0)
    try:  # Optuna replays the whole journal here, and meets a line cut short, garbled or not text as it goes
        storage = JournalStorage(JournalFileBackend(journal))
        study = optuna.create_study(
            study_name=f"{base}__{env_id}__{arm.slug}__{budget.name}",
            storage=storage,
            load_if_exists=True,
            direction="maximize",
            sampler=sampler,
            pruner=pruner,
        )
    except (ValueError, AssertionError, KeyError, TypeError) as e:  # JSONDecodeError and UnicodeDecodeError among them
        raise SystemExit(
            f"error: {journal} is not a readable Optuna journal ({type(e).__name__}: {str(e)[:80]}); restore it from git, "
            "or move it away to start the study anew"
        )
    if not study.trials:
        study.set_user_attr("sampler", sampler_cfg)
        study.set_user_attr("pruner", pruner_cfg)
        study.set_user_attr("objective", OBJECTIVE)
        study.enqueue_trial({p.name: min(max(p.default, p.low), p.high) for p in arm.space})
    for t in study.get_trials(deepcopy=False, states=(TrialState.RUNNING,)):  # left by a stopped invocation
        storage.set_trial_user_attr(t._trial_id, "error", INTERRUPTED)
        storage.set_trial_state_values(t._trial_id, TrialState.FAIL)
    trials = study.get_trials(deepcopy=False)
    for t in trials:  # a stopped trial runs again with its values, once: unless a later trial holds them
        if _interrupted(t) and _values(t) and not any(u.number > t.number and _values(u) == _values(t) for u in trials):
            study.enqueue_trial(_values(t))
    stored = [t for t in study.get_trials(deepcopy=False) if t.state.is_finished() and not _interrupted(t)]
    left = budget.trials - len(stored)
    summary = lambda: summarise(study, arm, env_id, budget, base, budget.trials)  # noqa: E731
    lock = threading.Lock()
    if left <= 0:
        result = summary()
        _write_json(summary_path, result)
        return result
    log_dir = log_dir or os.path.join(work_dir, "runs", "tune_logs")
    task = ray_init(ray_address, code_root, max(1, jobs) * len(budget.seeds)) if ray_address else None
    tag = hashlib.sha1(os.path.abspath(journal).encode()).hexdigest()[:6]

    def objective(trial):
        values = {p.flag: trial.suggest_float(p.name, p.low, p.high, log=True) for p in arm.space}
        flags = [x for flag, v in values.items() for x in (flag, _fmt(v))]
        trial.set_user_attr("flags", flags)
        specs = [_spec(arm, env_id, budget, base, seed, flags) for seed in budget.seeds]
        # unique per trial: runner.execute would resume a folder of the same name from its checkpoint
        exp = f"tune_{arm.slug}_{tag}_t{trial.number}_{hashlib.sha1(' '.join(flags).encode()).hexdigest()[:6]}"
        begin = time.time()
        if task is not None:
            handles = [RayRun(task, s, exp, budget.poll_s) for s in specs]
        else:
            handles = [
                LocalRun(s, code_root, work_dir, os.path.join(log_dir, f"{exp}_seed{s['seed']}.log"), exp) for s in specs
            ]
        reported = 0
        try:
            while True:
                for h in handles:
                    h.poll()
                failed = [h for h in handles if h.error is not None]
                if failed:
                    lines = [x for x in str(failed[0].error).splitlines() if x.strip()] or ["failed"]
                    trial.set_user_attr("error", (lines[0][:300] + (" ... " + lines[-1][:300] if len(lines) > 1 else "")))
                    raise RunFailed(trial.user_attrs["error"])
                # a grid step is settled once every seed's log is past it (or its run ended)
                while reported < len(grid) and all(h.done or h.last_step > grid[reported] for h in handles):
                    reported += 1
                    value = sum(running_auc(h.curve, grid[:reported], budget.window) for h in handles) / len(handles)
                    if math.isnan(value):
                        continue
                    trial.report(value, grid[reported - 1])
                    if reported < len(grid) and trial.should_prune():
                        trial.set_user_attr("steps_run", [max(h.last_step, 0) for h in handles])
                        trial.set_user_attr("wall_s", round(time.time() - begin, 1))
                        raise optuna.TrialPruned()
                if all(h.done for h in handles):
                    break
                time.sleep(budget.poll_s)
        except KeyboardInterrupt:
            trial.set_user_attr("error", INTERRUPTED)
            raise
        finally:
            for h in handles:
                h.stop()
        seed_scores = {str(h.spec["seed"]): running_auc(h.curve, grid, budget.window) for h in handles}
        score = sum(seed_scores.values()) / len(seed_scores)
        trial.set_user_attr("seed_scores", {k: round(v, 3) for k, v in seed_scores.items()})
        trial.set_user_attr("steps_run", [budget.steps] * len(handles))
        trial.set_user_attr("wall_s", round(time.time() - begin, 1))
        if math.isnan(score):
            trial.set_user_attr("error", "no episode finished")
            raise RunFailed("no episode finished")
        return score

    def after_trial(study_, trial):
        with lock:
            _write_json(summary_path, summary())
        if verbose:
            score = f"{trial.value:.1f}" if trial.value is not None else "-"
            print(
                f"{arm.label} {env_id} trial {trial.number}: {trial.state.name.lower()}, score {score}, "
                f"{' '.join(trial.user_attrs.get('flags', []))}",
                flush=True,
            )

    try:
        study.optimize(objective, n_trials=left, n_jobs=max(1, jobs), callbacks=[after_trial], catch=(RunFailed,))
    finally:
        if task is not None:
            import ray

            ray.shutdown()
    result = summary()
    _write_json(summary_path, result)
    return result


def _table(summary: dict) -> str:
    lines = [
        f"{summary['arm']} on {summary['env_id']} ({summary['budget']}, base {summary['base']}): "
        f"{summary['trials_stored']}/{summary['trials_target']} trials"
    ]
    for r in summary["trials"]:
        score = f"{r['score']:.1f}" if r["score"] is not None else "-"
        last = f" (running score {r['running_score'][-1][1]:.1f} at {r['running_score'][-1][0]})" if r["running_score"] else ""
        lines.append(
            f"  {r['number']:3d} {r['state']:8} {score:>7} {' '.join(r['flags'] or [])}{last if r['state'] != 'complete' else ''}"
        )
    if summary["best"]:
        lines.append(f"  best: trial {summary['best']['number']}, {' '.join(summary['best']['flags'])}")
    return "\n".join(lines)


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("arms", nargs="*", help=f"{' '.join(SPACES)}, or all")
    parser.add_argument("--env-id", default="CartPole-v1")
    parser.add_argument("--budget", choices=["local", "smoke"], default="local")
    parser.add_argument("--trials", type=int, default=None, help="trials per arm (default: 12 at local, 2 at smoke)")
    parser.add_argument("--base", choices=["paper", "cleanrl"], default="paper")
    parser.add_argument("--jobs", type=int, default=1, help="trials at once, each running its seeds side by side")
    parser.add_argument(
        "--ray", metavar="ADDRESS", default=None, help="each seed a Ray task: a cluster's address, auto, or local"
    )
    parser.add_argument(
        "--results-dir",
        default=None,
        help="default benchmark/results/tune; for --budget smoke runs/tune_smoke, never committed",
    )
    parser.add_argument("--list", action="store_true", help="the spaces, then exit")
    opts = parser.parse_args(argv)
    if opts.list:
        for label, space in SPACES.items():
            print(
                f"{label}: "
                + ", ".join(f"{p.flag} log-uniform [{p.low:g}, {p.high:g}] (default variant {p.default:g})" for p in space)
            )
        return 0
    labels = list(SPACES) if opts.arms == ["all"] else opts.arms
    unknown = [a for a in labels if a not in SPACES]
    if not labels or unknown:
        parser.error(f"name arms among {', '.join(SPACES)} (or all); unknown: {unknown}")
    if opts.trials is not None and opts.trials <= 0:
        parser.error(f"--trials must be positive, got {opts.trials}")
    if opts.jobs <= 0:
        parser.error(f"--jobs must be positive, got {opts.jobs}")
    import gymnasium as gym

    if opts.env_id not in gym.registry:  # else every trial would fail on it, and be stored as failed
        parser.error(f"unknown --env-id {opts.env_id!r} (see gymnasium.registry for the ids)")
    results_dir = opts.results_dir or (os.path.join(runner.ROOT, "runs", "tune_smoke") if opts.budget == "smoke" else TUNE_DIR)
    unfinished = []
    try:
        with runner.sigterm_as_ctrl_c() as stopped_by:
            for label in labels:
                arm = tune_arm(label, opts.env_id)
                budget = tune_budget(opts.budget, opts.env_id, arm, opts.trials)
                summary = tune(
                    arm, opts.env_id, budget, opts.base, os.path.abspath(results_dir), ray_address=opts.ray, jobs=opts.jobs
                )
                print(_table(summary), flush=True)
                if summary["best"] is None:
                    unfinished.append(summary)
    except KeyboardInterrupt:
        print(
            f"stopped by {signal.Signals(stopped_by[0]).name}: the trials that ended are stored; "
            "the one running runs again from its start next time",
            flush=True,
        )
        return 128 + stopped_by[0]
    for summary in unfinished:  # a study with no completed trial has no choice: what was asked for was not made
        failed = [r for r in summary["trials"] if r["state"] == "fail" and r["error"] != INTERRUPTED]
        first = f"; the first error: {failed[0]['error']}" if failed else ""
        print(
            f"error: {summary['arm']} on {summary['env_id']}: no trial completed ({len(failed)} failed{first}); "
            f"the logs are in {os.path.relpath(os.path.join(runner.ROOT, 'runs', 'tune_logs'), os.getcwd())}",
            file=sys.stderr,
        )
    return 1 if unfinished else 0


if __name__ == "__main__":
    sys.exit(main())
