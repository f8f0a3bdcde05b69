"""Runs of a claim: what each one is, how it is run (local processes or Ray tasks), and how its
compact result is stored under benchmark/results/<claim>/<budget>/.

A run is the training script started as a user would start it, in a folder of its own; its result
is read from what the script wrote (tensorboard's `charts/episodic_return`, `eval.json`, or
gmm_toy.py's `results.json`) and kept as one small JSON file with the exact command, the base,
the package versions and the git commit. A run whose result file exists (for the same command)
is not run again, nor one that is another claim's stored training (`shared`). An interrupted
local run leaves no result but its checkpoint: the next invocation goes on from it with
`--resume` (a Ray task runs in a temporary folder of its worker, so an interrupted task runs again
from its start).
"""

import contextlib
import fcntl
import glob
import hashlib
import json
import math
import os
import platform
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass
from typing import Callable, List, Optional, Tuple

from benchmark import ROOT
from benchmark.scalars import read_scalars

MAX_CURVE = 5000  # episodes kept per run; longer curves are averaged in consecutive blocks


@dataclass(frozen=True)
class Run:
    claim: str  # the claim that owns it (fig7 reads fig5's)
    budget: str
    base: str  # paper | cleanrl | none (gmm_toy.py)
    env_id: str
    arm: str
    arm_slug: str
    seed: int
    script: str
    args: Tuple[str, ...]  # everything after the script but --exp-name / --output-dir

    @property
    def name(self) -> str:
        return f"{self.base}__{self.env_id}__{self.arm_slug}__seed{self.seed}"

    @property
    def key(self) -> str:
        return hashlib.sha1(json.dumps([self.script, *self.args]).encode()).hexdigest()[:10]

    def path(self, results_dir: str) -> str:
        return os.path.join(results_dir, self.claim, self.budget, self.name + ".json")

    def command(self, exp_name: str) -> List[str]:
        if self.script == "gmm_toy.py":
            return ["python", self.script, *self.args, "--output-dir", os.path.join("runs", exp_name)]
        return ["python", self.script, *self.args, "--exp-name", exp_name]

    def spec(self) -> dict:
        return dict(
            claim=self.claim,
            budget=self.budget,
            base=self.base,
            env_id=self.env_id,
            arm=self.arm,
            seed=self.seed,
            script=self.script,
            args=list(self.args),
            key=self.key,
        )


def runs_of(claim, budget, bases) -> List[Run]:
    """Every run a claim needs at a budget and bases; a variants claim needs its source's runs."""
    from benchmark.claims import CLAIMS, envs_of

    owner = CLAIMS[claim.runs_from] if claim.runs_from else claim
    runs = []
    for base in bases:
        for env_id in envs_of(claim, budget):
            for arm_label in [a.label for a in claim.arms]:
                arm = owner.arm(arm_label)
                script = arm.script_for(env_id)
                for seed in budget.seeds_for(owner.name, arm_label):
                    if script == "gmm_toy.py":
                        args = ("--seed", str(seed), *budget.toy_flags)
                        run_base = "none"
                    else:
                        args = (
                            "--env-id",
                            env_id,
                            "--seed",
                            str(seed),
                            "--total-timesteps",
                            str(budget.steps_for(owner.name, env_id)),
                            *(("--base", base) if arm.base_flag else ()),
                            *arm.flags_for(env_id),
                            *owner.flags,
                            *budget.flags,
                            *budget.script_flags.get(script, ()),
                            *budget.claim_flags.get(owner.name, ()),
                        )
                        run_base = base
                    runs.append(Run(owner.name, budget.name, run_base, env_id, arm.label, arm.slug, seed, script, args))
    unique = {}
    for r in runs:
        unique.setdefault(r.name, r)
    return list(unique.values())


def result_problem(path: str) -> Optional[str]:
    """Why the file at `path` is not a stored result (cut short, edited by hand, a non-finite number in it),
    or None when it is one."""
    return _read_result(path)[1]


def read_result(path: str) -> Optional[dict]:
    """A stored result file, or None when it is not one (result_problem says why): a run whose file is not
    a result is made again by a driver, and the report refuses to be made from it."""
    result, problem = _read_result(path)
    return result if problem is None else None


def _read_result(path: str):
    try:
        result = read_finite_json(path)
    except NonFinite as e:
        return None, str(e)
    except (OSError, UnicodeDecodeError, ValueError) as e:
        return None, f"{type(e).__name__}: {e}"
    return result, _malformed(result)


class NonFinite(ValueError):
    def __str__(self):
        return f"a non-finite number ({self.args[0]}) in it"


def read_finite_json(path: str):
    """A JSON file's value; NonFinite (a ValueError) where it holds NaN, Infinity or a number past float's range."""
    with open(path) as f:
        return json.load(f, parse_constant=_refuse_non_finite, parse_float=_finite_float)


def _refuse_non_finite(word: str):
    raise NonFinite(word)  # NaN, Infinity, -Infinity: JSON has no such numbers, Python's json writes them


def _finite_float(word: str) -> float:
    value = float(word)
    if not math.isfinite(value):  # 1e999
        raise NonFinite(word)
    return value


def _malformed(result) -> Optional[str]:
    if not isinstance(result, dict) or not isinstance(result.get("spec"), dict):
        return "no spec"
    spec = result["spec"]
    if spec.get("script") == "gmm_toy.py":
        if not isinstance(result.get("toy"), list) or not all(isinstance(t, dict) for t in result["toy"]):
            return "no toy runs"
    elif not isinstance(result.get("curve"), list) or not all(
        isinstance(c, list) and len(c) == 2 and all(isinstance(x, (int, float)) for x in c) for c in result["curve"]
    ):
        return "no curve of [step, return] pairs"
    if not isinstance(result.get("versions") or {}, dict) or not isinstance(result.get("eval") or {}, dict):
        return "versions or eval not an object"
    if not isinstance(spec.get("seed"), int) or not isinstance(spec.get("args", []), list):
        return "a spec without its seed or args"
    return None


def load(run: Run, results_dir: str) -> Optional[dict]:
    """The stored result of this run, if there is one for the same command."""
    path = run.path(results_dir)
    if not os.path.isfile(path):
        return None
    result = read_result(path)
    return result if result is not None and result["spec"].get("key") == run.key else None


# Flags that only add outputs after the training (a saved model, the variants' evaluation) and change
# nothing the training computes: a run with them has the learning curve of the same run without them.
OUTPUT_ONLY_FLAGS = ("--save-model", "--eval-variants")


def _training_args(args) -> List[str]:
    return [a for a in args if a not in OUTPUT_ONLY_FLAGS]


def shared(run: Run, results_dir: str) -> Optional[dict]:
    """Another claim's stored result of the same training at the same budget (fig8's FWVPO arm is
    fig5's FWVPO), as this run's result: its spec is this run's, with `shared_from` naming the
    other claim. Only a stored run with every output-only flag this run asks for can stand in."""
    wanted = set(run.args) & set(OUTPUT_ONLY_FLAGS)
    for path in sorted(glob.glob(os.path.join(results_dir, "*", run.budget, run.name + ".json"))):
        if path == run.path(results_dir):
            continue
        other = read_result(path)
        if other is None:
            continue
        spec = other["spec"]
        if (
            spec.get("script") == run.script
            and _training_args(spec.get("args", [])) == _training_args(run.args)
            and wanted <= set(spec.get("args", []))
        ):
            return dict(other, spec=run.spec(), shared_from=spec["claim"])
    return None


def store(result: dict, run: Run, results_dir: str) -> str:
    path = run.path(results_dir)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(result, f, separators=(",", ":"), allow_nan=False)  # a NaN stored would stop the report
        f.write("\n")
    os.replace(path + ".tmp", path)
    return path


# ----------------------------------------------------------------------------- the drivers' command lines


def split_at_dashes(argv: List[str]) -> Tuple[List[str], List[str]]:
    """A driver's command line: its own flags, and those after `--` that it passes to the scripts as they are."""
    if "--" not in argv:
        return list(argv), []
    i = argv.index("--")
    return argv[:i], argv[i + 1 :]


def load_script(path: str, name: Optional[str] = None):
    """A training script imported as a module, with the `fwvpo_utils` of its own checkout (cost/before_after.py
    loads two checkouts' scripts in one process), kept in sys.modules under `name` (its file's name by
    default) because tyro reads Args' docstrings through it."""
    import importlib.util

    name = name or os.path.basename(path)[:-3]
    checkout = os.path.dirname(os.path.abspath(path))
    for mod in [m for m in sys.modules if m == "fwvpo_utils" or m.startswith("fwvpo_utils.")]:
        del sys.modules[mod]  # the script's own imports bind it to its checkout's package
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[name] = module
    sys.path.insert(0, checkout)
    try:
        spec.loader.exec_module(module)
    finally:
        sys.path.remove(checkout)
    return module


def script_args(module, argv: List[str]):
    """A loaded script's Args from a command line, as `python <script>.py` parses it: by the parse_args of its
    own checkout's fwvpo_utils.runs (reached through the script's `cli`: cost/before_after.py holds two
    checkouts' packages at once), which records the flags named, so that --base's presets fill the others."""
    return module.cli.__globals__["parse_args"](module.Args, argv)


# ----------------------------------------------------------------------------- executing one run


def package_versions() -> dict:
    """The versions of python and of the packages a run's numbers depend on."""
    from importlib import metadata

    out = {"python": platform.python_version()}
    for pkg in ("torch", "gymnasium", "mujoco", "numpy", "tyro", "tensorboard"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = None
    return out


def git_commit(code_root: str) -> Optional[str]:
    """HEAD of the code the run used, with `+dirty` when its scripts differ from HEAD."""
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"], cwd=code_root, capture_output=True, text=True, check=True
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no", "--", "*.py"],
            cwd=code_root,
            capture_output=True,
            text=True,
        ).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return os.environ.get("FWVPO_GIT_COMMIT")


def _episode_curve(run_dir: str) -> List[List[float]]:
    curve = [[int(s), round(float(v), 3)] for s, v in read_scalars(run_dir).get("charts/episodic_return", [])]
    if len(curve) > MAX_CURVE:  # blocks of consecutive episodes: their last step and mean return
        k = -(-len(curve) // MAX_CURVE)
        curve = [
            [curve[min(i + k, len(curve)) - 1][0], round(sum(c[1] for c in curve[i : i + k]) / len(curve[i : i + k]), 3)]
            for i in range(0, len(curve), k)
        ]
    return curve


def execute(
    spec: dict, code_root: str, work_dir: str, log_path: str, on_start: Optional[Callable] = None, exp: Optional[str] = None
) -> dict:
    """Runs one training script to its end in work_dir and returns its compact result. `exp` names
    its run folder: a folder of that name left with a checkpoint is resumed (default: a new name).

    Raises RuntimeError (with the log's tail) when the script fails."""
    exp = exp or f"repro_{spec['claim']}_{spec['key']}_{int(time.time() * 1000) % 10**9}"
    run = Run(
        spec["claim"],
        spec["budget"],
        spec["base"],
        spec["env_id"],
        spec["arm"],
        "",
        spec["seed"],
        spec["script"],
        tuple(spec["args"]),
    )
    cmd = run.command(exp)
    argv = [sys.executable, os.path.join(code_root, cmd[1]), *cmd[2:]]
    pattern = os.path.join(work_dir, "runs", f"{spec['env_id']}__{exp}__{spec['seed']}__*")
    before = set(glob.glob(pattern))
    # A run stopped part-way (the driver stopped, the machine went down) goes on from its checkpoint.
    resumable = sorted((d for d in before if os.path.isfile(os.path.join(d, "checkpoint.pt"))), key=os.path.getmtime)
    if spec["script"] != "gmm_toy.py" and resumable:
        argv = [sys.executable, os.path.join(code_root, cmd[1]), "--resume", resumable[-1]]
    env = dict(os.environ, OMP_NUM_THREADS="1", PYTHONUNBUFFERED="1")
    begin = time.time()
    os.makedirs(os.path.dirname(log_path), exist_ok=True)
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            argv,
            cwd=work_dir,
            env=env,
            stdout=log,
            stderr=subprocess.STDOUT,
            start_new_session=True,
            preexec_fn=die_with_parent(),
        )
        if on_start is not None:
            on_start(proc)
        try:
            rc = proc.wait()
        except BaseException:  # the driver or the task was stopped: so is the run
            _stop(proc)
            raise
    if rc != 0:
        with open(log_path, errors="replace") as f:
            tail = f.read()[-2000:]
        raise RuntimeError(f"{' '.join(cmd)} exited with {rc}:\n{tail}")
    result = dict(
        spec=spec,
        command=" ".join(cmd),
        cwd_relative=True,
        wall_s=round(time.time() - begin, 1),
        finished=time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        host=platform.node(),
        versions=package_versions(),
        commit=git_commit(code_root),
    )
    if spec["script"] == "gmm_toy.py":
        with open(os.path.join(work_dir, "runs", exp, "results.json")) as f:
            toy = json.load(f)
        for r in toy["runs"]:  # the path, thinned to at most 100 points
            step = max(1, len(r["path"]) // 100)
            r["path"] = [[round(x, 3) for x in p] for p in r["path"][::step]] + [r["end"]]
        result["toy"] = toy["runs"]
        result["run_dir"] = os.path.join("runs", exp)
        return result
    found = [argv[-1]] if "--resume" in argv else sorted(set(glob.glob(pattern)) - before)
    if len(found) != 1:
        raise RuntimeError(f"{' '.join(cmd)}: expected one run folder, found {found}")
    result["run_dir"] = os.path.relpath(found[0], work_dir)
    result["curve"] = _episode_curve(found[0])
    # imported here, from the code that ran: on a Ray worker this module came by value, and the shipped code is the
    # worker's working folder, first on its path
    from benchmark.mechanism import of_run_dir

    result["mechanism"] = of_run_dir(found[0])  # what the arm is: sigma's change, each term's share
    eval_path = os.path.join(found[0], "eval.json")
    if os.path.isfile(eval_path):
        with open(eval_path) as f:
            result["eval"] = json.load(f)
    return result


_PR_SET_PDEATHSIG = 1


def die_with_parent() -> Optional[Callable]:
    """A preexec_fn that has the kernel send the child SIGTERM when the thread that starts it dies, so
    that a driver killed with SIGKILL leaves no training behind; None where the kernel cannot (not Linux)."""
    if not sys.platform.startswith("linux"):
        return None
    import ctypes

    # loaded here, before the fork, so the child only calls it; and not kept in a module global, which
    # would stop this module from being pickled by value for Ray's workers
    libc, parent = ctypes.CDLL(None, use_errno=True), os.getpid()

    def preexec():
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)
        if os.getppid() != parent:  # the driver died before the call above: nobody is left to stop it
            os.kill(os.getpid(), signal.SIGTERM)

    return preexec


@contextlib.contextmanager
def sigterm_as_ctrl_c():
    """Within it a SIGTERM stops the driver as Ctrl-C does (KeyboardInterrupt in the main thread), so
    that `kill` stops a driver started in the background, where SIGINT is ignored, as cleanly. Yields a
    one-item list: the signal that stopped it (SIGINT unless a SIGTERM came)."""
    stopped_by = [signal.SIGINT]

    def stop(signum, frame):
        stopped_by[0] = signum
        raise KeyboardInterrupt

    previous = signal.signal(signal.SIGTERM, stop)
    try:
        yield stopped_by
    finally:
        signal.signal(signal.SIGTERM, previous)


def _stop(proc):
    if proc.poll() is None:
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=60)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            try:
                os.killpg(proc.pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
            proc.wait()


# ----------------------------------------------------------------------------- progress


class Progress:
    def __init__(self, total: int, parallel: int, every: float = 30.0):
        self.total, self.parallel, self.every = total, max(1, parallel), every
        self.done, self.failed, self.running = 0, 0, 0
        self.begin, self.last, self.walls = time.time(), 0.0, []

    def line(self) -> str:
        left = self.total - self.done - self.failed - self.running
        eta = "ETA unknown"
        if self.walls:
            per = sum(self.walls) / len(self.walls)
            remaining = (left + self.running * 0.5) * per / self.parallel
            eta = f"ETA {remaining / 60:.1f} min"
        failed = f", {self.failed} failed" if self.failed else ""
        return (
            f"[{time.time() - self.begin:6.0f} s] runs done {self.done}/{self.total}, running {self.running}, "
            f"left {left}{failed}, {eta}"
        )

    def show(self, force=False):
        if force or time.time() - self.last >= self.every:
            self.last = time.time()
            print(self.line(), flush=True)


# ----------------------------------------------------------------------------- local processes


def local_exp_name(run: Run, results_dir: str) -> str:
    """The same run for the same results folder gets the same run folder, so that it can be resumed."""
    return f"repro_{run.claim}_{run.key}_{hashlib.sha1(os.path.abspath(results_dir).encode()).hexdigest()[:6]}"


def run_local(
    todo: List[Run], results_dir: str, jobs: int, log_dir: str, progress_every: float = 30.0
) -> Tuple[int, List[str]]:
    """Runs `jobs` processes at a time in the repository (their folders land in runs/).
    Returns (runs stored, failures)."""
    progress = Progress(len(todo), jobs, progress_every)
    failures, stored = [], 0
    lock = threading.Lock()
    procs = {}
    pending = list(todo)

    def work(run):
        nonlocal stored
        log_path = os.path.join(log_dir, run.claim, run.budget, run.name + ".log")
        begin = time.time()
        try:
            result = execute(
                run.spec(),
                ROOT,
                ROOT,
                log_path,
                on_start=lambda p: procs.__setitem__(run.name, p),
                exp=local_exp_name(run, results_dir),
            )
            path = store(result, run, results_dir)
        except Exception as e:  # the script failed, or its logs could not be read: no result, run again next time
            with lock:
                first = (str(e).splitlines() or [type(e).__name__])[0]
                failures.append(f"{run.name}: {first} (log {os.path.relpath(log_path, ROOT)})")
                progress.failed += 1
                progress.running -= 1
            return
        finally:
            procs.pop(run.name, None)
        with lock:
            stored += 1
            progress.done += 1
            progress.running -= 1
            progress.walls.append(time.time() - begin)
            print(
                f"stored {os.path.relpath(path, ROOT) if path.startswith(ROOT) else path} ({result['wall_s']:.0f} s)",
                flush=True,
            )

    threads = []
    progress.show(force=True)
    try:
        while pending or any(t.is_alive() for t in threads):
            threads = [t for t in threads if t.is_alive()]
            while pending and len(threads) < jobs:
                run = pending.pop(0)
                with lock:
                    progress.running += 1
                t = threading.Thread(target=work, args=(run,), daemon=True)
                t.start()
                threads.append(t)
            progress.show()
            time.sleep(0.2)
    except KeyboardInterrupt:
        for proc in list(procs.values()):
            _stop(proc)
        raise
    progress.show(force=True)
    return stored, failures


# ----------------------------------------------------------------------------- one driver per claim


def lock_file(path: str, what: str):
    """Holds the lock file `path` for this process, as fwvpo_utils/runs.py holds a run folder: an flock on an
    open file, the holder's PID written in it. Held by another process, one line naming `what` and that PID;
    a lock left by a process that died is free (the kernel dropped its flock) and is taken over. Returns the
    open file: the lock lasts until it is closed or the process ends."""
    try:
        os.makedirs(os.path.dirname(path), exist_ok=True)
        f = open(path, "a+")
    except OSError as e:
        raise SystemExit(f"error: the lock {path} for {what} cannot be made: {e.strerror or e}")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        f.seek(0)
        pid = f.read().strip() or "unknown"
        f.close()
        shown = os.path.relpath(path, ROOT) if path.startswith(ROOT) else path
        raise SystemExit(f"error: {what} is in use by another process, PID {pid} ({shown}); wait for it to end, or stop it")
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    return f


@contextlib.contextmanager
def holding(path: str, what: str):
    f = lock_file(path, what)
    try:
        yield
    finally:
        f.close()


def lock_name(driver: str, *parts: str) -> str:
    """The path of a driver's lock under runs/<driver>_locks/ for what `parts` name (an absolute path among them
    is hashed: a results folder or a study reached by another path has the same lock)."""
    words = [hashlib.sha1(p.encode()).hexdigest()[:6] if os.path.isabs(p) else p.replace(os.sep, "-") for p in parts]
    return os.path.join(ROOT, "runs", f"{driver}_locks", "_".join(words) + ".lock")


def lock_claims(claims_budgets, results_dir: str) -> list:
    """Takes the lock of each (claim, budget) for this results folder, or exits with one line naming the
    PID that holds it: two drivers on one claim would each take the other's run folders for their own.
    The locks (open files) go with the process, however it ends; keep the list until the runs are done."""
    held = []
    try:
        for claim, budget in sorted(set(claims_budgets)):
            what = f"{claim} at budget {budget} (results in {results_dir})"
            held.append(lock_file(lock_name("reproduce", claim, budget, os.path.abspath(results_dir)), what))
    except SystemExit:
        for other in held:
            other.close()
        raise
    return held


# ----------------------------------------------------------------------------- Ray tasks

RAY_START = "start one with `ray start --head` on the head machine (and `ray start --address HEAD:6379` on each worker), then --ray auto; or --ray local"


def _host_port(address: str) -> Tuple[str, int]:
    default = 10001 if address.startswith("ray://") else 6379  # Ray client's port, the GCS's
    rest = address.split("://", 1)[-1].split("/", 1)[0]
    if rest.startswith("["):  # [IPv6]:port
        host, _, port = rest[1:].partition("]")
        port = port.lstrip(":")
    else:
        host, _, port = rest.rpartition(":") if ":" in rest else (rest, "", "")
    if not host or (port and not port.isdigit()):
        raise SystemExit(f"error: --ray {address} is not an address (host:port, ray://host:port, auto or local)")
    return host, int(port) if port else default


def _call_within(seconds: float, fn, *args):
    """fn(*args) in a thread given `seconds`: a resolver that never answers must not hold the driver."""
    out = {}

    def call():
        try:
            out["value"] = fn(*args)
        except BaseException as e:  # handed to the caller
            out["error"] = e

    t = threading.Thread(target=call, daemon=True)
    t.start()
    t.join(seconds)
    if t.is_alive():
        raise TimeoutError(f"no answer in {seconds:.0f} s")
    if "error" in out:
        raise out["error"]
    return out["value"]


def ray_address(address: str, timeout: float = 10.0) -> str:
    """The address ray.init is to connect to, once something is seen listening there; otherwise one line.
    ray.init itself waits on an address where nothing answers for longer than anyone waits."""
    if address == "auto":
        from ray._private import services

        try:
            found = services.get_ray_address_from_environment("auto", None)
        except ConnectionError:
            raise SystemExit(f"error: --ray auto found no running Ray cluster on this machine; {RAY_START}")
        if found in (None, "auto", "local"):
            raise SystemExit(f"error: --ray auto found no running Ray cluster on this machine; {RAY_START}")
        target = f"{found} (found by --ray auto)"
    else:
        found, target = address, address
    host, port = _host_port(found)
    try:
        infos = _call_within(timeout, socket.getaddrinfo, host, port, 0, socket.SOCK_STREAM)
    except (OSError, TimeoutError) as e:
        raise SystemExit(f"error: --ray: the host of {target} cannot be resolved ({e})")
    problem = None
    for family, kind, proto, _, sockaddr in infos:
        try:
            with socket.socket(family, kind, proto) as s:
                s.settimeout(timeout)
                s.connect(sockaddr)
        except OSError as e:
            problem = e
            continue
        not_ray = _not_ray(found, host, port, timeout)
        if not_ray is not None:
            raise SystemExit(
                f"error: --ray: what answers at {target} is not a Ray cluster ({not_ray}); give its head's GCS address "
                "(HOST:6379 unless `ray start --head --port` said otherwise) or its client server's (ray://HOST:10001)"
            )
        return address
    hint = f"; {RAY_START}" if address == "auto" else " (is the cluster up? `ray status` on its head says)"
    raise SystemExit(f"error: --ray: nothing answers at {target} ({problem}){hint}")


def _not_ray(address: str, host: str, port: int, timeout: float) -> Optional[str]:
    """Why what listens at host:port is not Ray (its GCS, or with ray:// its client server), or None: any
    server accepts a TCP connection, and ray.init retries on one that is not Ray's for minutes."""
    import grpc

    channel = grpc.insecure_channel(f"[{host}]:{port}" if ":" in host else f"{host}:{port}")
    try:
        if address.startswith("ray://"):
            try:
                grpc.channel_ready_future(channel).result(timeout=timeout)
            except grpc.FutureTimeoutError:
                return f"no gRPC server, as Ray's client server is, answered in {timeout:.0f} s"
            return None
        from ray.core.generated import gcs_service_pb2, gcs_service_pb2_grpc

        try:
            stub = gcs_service_pb2_grpc.NodeInfoGcsServiceStub(channel)
            stub.GetClusterId(gcs_service_pb2.GetClusterIdRequest(), timeout=timeout)
        except grpc.RpcError as e:
            if e.code() in (grpc.StatusCode.UNAUTHENTICATED, grpc.StatusCode.PERMISSION_DENIED):
                return None  # a GCS that wants a token: Ray's
            return f"no Ray GCS answered: {e.code().name}"
        return None
    finally:
        channel.close()


def _ray_task(spec: dict) -> dict:
    """A Ray task: the run in a temporary folder of the worker, its compact result returned."""
    code_root = os.getcwd()  # Ray's runtime_env working_dir: the code, shipped to the worker
    work_dir = tempfile.mkdtemp(prefix="fwvpo_run_")
    try:
        return execute(spec, code_root, work_dir, os.path.join(work_dir, "run.log"))
    finally:
        shutil.rmtree(work_dir, ignore_errors=True)


def ray_start(address: str, code_root: str, local_cpus: int, task_module):
    """Ray started for this project's tasks: `address` a cluster's (or `auto`), or `local` for an instance
    started here with `local_cpus` CPUs. The code under `code_root` travels as the job's working_dir and
    `task_module` (whose functions are the tasks) goes by value, so the workers import nothing of
    benchmark/ and need no shared filesystem."""
    import ray
    import ray.cloudpickle

    ray.cloudpickle.register_pickle_by_value(task_module)
    runtime_env = {
        "working_dir": code_root,
        "excludes": ["runs/", ".venv/", ".git/", "benchmark/results/", "videos/", "*.model", "__pycache__/"],
        "env_vars": {"OMP_NUM_THREADS": "1", "FWVPO_GIT_COMMIT": git_commit(code_root) or ""},
    }
    if address == "local":
        # A new instance on this machine, whatever RAY_ADDRESS or a running cluster say. Ray binds
        # the node's address; run this in a network namespace with only loopback to keep it there.
        ray.init(
            address="local",
            num_cpus=local_cpus,
            include_dashboard=False,
            runtime_env=runtime_env,
            log_to_driver=False,
            configure_logging=False,
        )
    else:
        ray.init(address=ray_address(address), runtime_env=runtime_env, log_to_driver=False)


def run_ray(
    todo: List[Run], results_dir: str, address: str, progress_every: float = 30.0, local_cpus: int = 1
) -> Tuple[int, List[str]]:
    """Each run a Ray task of one CPU; `address` a cluster's (or `auto`), or `local` for an instance
    started here with `local_cpus` CPUs. The code travels as the job's working_dir, so the
    workers need the same Python packages but no shared filesystem."""
    import ray

    ray_start(address, ROOT, local_cpus, sys.modules[__name__])
    try:
        task = ray.remote(num_cpus=1, max_retries=2)(_ray_task)  # a lost worker: the run again
        cpus = int(ray.cluster_resources().get("CPU", 1))
        progress = Progress(len(todo), min(cpus, len(todo)), progress_every)
        refs = {task.remote(run.spec()): run for run in todo}
        progress.running = min(cpus, len(todo))
        started = {ref: time.time() for ref in refs}
        failures, stored = [], 0
        progress.show(force=True)
        pending = list(refs)
        try:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1, timeout=1.0)
                for ref in ready:
                    run = refs[ref]
                    try:
                        result = ray.get(ref)
                    except Exception as e:  # the task's RuntimeError, wrapped by Ray
                        failures.append(f"{run.name}: {str(e).strip().splitlines()[-1][:300]}")
                        progress.failed += 1
                    else:
                        path = store(result, run, results_dir)
                        stored += 1
                        progress.done += 1
                        progress.walls.append(result["wall_s"])
                        print(
                            f"stored {os.path.relpath(path, ROOT) if path.startswith(ROOT) else path} "
                            f"({result['wall_s']:.0f} s, on {result['host']})",
                            flush=True,
                        )
                    progress.running = min(cpus, len(pending))
                    started.pop(ref, None)
                progress.show()
        except KeyboardInterrupt:
            for ref in pending:
                ray.cancel(ref, force=True)
            raise
        progress.show(force=True)
        return stored, failures
    finally:
        ray.shutdown()
