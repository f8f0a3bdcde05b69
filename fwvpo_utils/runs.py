"""A run from start to stop: its folder and log, `--resume` and `--load-model`, signals and the stop line,
evaluation at the end, and the command line."""

import ast
import contextlib
import copy
import fcntl
import inspect
import itertools
import os
import random
import re
import signal
import socket
import sys
import textwrap
import threading
import time
import typing
import urllib.parse
import warnings
from dataclasses import asdict, dataclass, field, fields, make_dataclass
from typing import Annotated, Callable, Optional

import numpy as np
import torch
import tyro
from tensorboard.summary.writer.event_file_writer import _AsyncWriterThread
from torch.utils.tensorboard import SummaryWriter

from fwvpo_utils import flags, kernels
from fwvpo_utils.checkpoints import (
    env_state,
    finite,
    last_good,
    load_model,
    read_checkpoint,
    restore_env_state,
    restore_rng_state,
    rng_state,
    save_checkpoint,
    save_model,
    write_json,
)
from fwvpo_utils.envs import VARIANTS
from fwvpo_utils.flags import EVALUATION_FLAGS, base_flags, env_family, newer_env_version


@dataclass
class RunArgs(metaclass=flags.RecordsGiven):
    """The flags of a run that are no part of its algorithm: each script's Args extends these."""

    # Evaluation
    eval_episodes: int = 10
    """episodes of evaluation after training (0: none)"""
    eval_variants: bool = False
    """if toggled, also evaluate on each of the paper's environment variants (appendix G.3)"""

    # Run: logging, checkpoints, models
    torch_deterministic: bool = True
    """if toggled, `torch.backends.cudnn.deterministic=True`"""
    cuda: bool = False
    """if toggled, train on CUDA (an error if none is available)"""
    num_threads: int = 1
    """torch CPU threads; one is fastest for these small networks"""
    capture_video: bool = False
    """if toggled, record videos of the first env to `videos/<run_name>`"""
    track: bool = False
    """if toggled, track the run with Weights and Biases, the tensorboard scalars synced (WANDB_MODE=offline: no network)"""
    wandb_project_name: str = "fwvpo"
    """the Weights and Biases project"""
    wandb_entity: Optional[str] = None
    """the Weights and Biases entity (team; None: your default entity)"""
    save_model: bool = False
    """if toggled, save weights, observation statistics and args to `runs/<run_name>/<script>.model`"""
    load_model: Optional[str] = None
    """skip training: load this model file and only evaluate it (None: train)"""
    checkpoint_every: int = 10
    """write the whole training state to `runs/<run>/checkpoint.pt` every this many iterations and at the end (0: never)"""
    resume: Optional[str] = None
    """go on with the run in this folder from its checkpoint, with the run's own flags, in the same folder and log (None: a new run)"""

    family: tyro.conf.Suppress[Optional[str]] = None
    """set from the env: `classic` (discrete actions) or `mujoco` (continuous actions)"""


def new_run_dir(run_name: str) -> str:
    """A folder of the run's own under runs/: a run never writes into another's, not even into that of
    a run started in the same second (it takes the next free suffix)."""
    for k in itertools.count():
        run_dir = os.path.join("runs", run_name if k == 0 else f"{run_name}_{k}")
        try:
            os.makedirs(run_dir)
            return run_dir
        except FileExistsError:
            continue
        except OSError as e:  # a read-only or full disk
            raise SystemExit(f"error: the run folder {run_dir} cannot be made: {e.strerror or e}")


# The run folders this process holds, each by an open, flock-ed file: a lock lasts as long as its process.
_LOCKS = {}


def lock_run_dir(run_dir: str):
    """Holds the run folder for this process, so that no second run or resume writes into it at once;
    a folder another process holds is refused, naming that process."""
    key = os.path.realpath(run_dir)
    if key in _LOCKS:  # a run of this same process that ended by an exception
        return
    path = os.path.join(run_dir, ".lock")
    try:
        f = open(path, "a+")
    except OSError as e:
        raise SystemExit(f"error: the run folder {run_dir} cannot be written: {e.strerror or e}")
    try:
        fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        f.seek(0)
        holder = f.read().strip() or "?"
        f.close()
        raise SystemExit(f"error: {run_dir} is in use by process {holder} (a run or a resume of it); wait for it or stop it")
    f.seek(0)
    f.truncate()
    f.write(f"{os.getpid()}\n")
    f.flush()
    _LOCKS[key] = f


class LogWriter:
    """A run's tensorboard writer, whose failed write (a full disk, a file-size limit, a folder made read-only)
    is one line naming the log and the checkpoint to go on from. The writer writes in a thread of its own and
    raises what failed there at the next call."""

    def __init__(self, writer: SummaryWriter, run_dir: str, last_good: Callable[[], str]):
        self.writer, self.dir, self.last_good = writer, run_dir, last_good

    def _checked(self, method, *args, **kwargs):
        try:
            return method(*args, **kwargs)
        except OSError as e:
            raise SystemExit(f"error: the log in {self.dir} cannot be written ({e.strerror or e}); {self.last_good()}")

    def add_scalar(self, *args, **kwargs):
        return self._checked(self.writer.add_scalar, *args, **kwargs)

    def add_text(self, *args, **kwargs):
        return self._checked(self.writer.add_text, *args, **kwargs)

    def flush(self):
        return self._checked(self.writer.flush)

    def close(self):
        return self._checked(self.writer.close)


_thread_excepthook = threading.excepthook


def _quiet_writer_thread(args):
    """The writer thread's failure goes untold here: the run's thread meets it at its next write (LogWriter)."""
    if not isinstance(args.thread, _AsyncWriterThread):
        _thread_excepthook(args)


threading.excepthook = _quiet_writer_thread


def flag_names(names) -> str:
    return ", ".join("--" + name.replace("_", "-") for name in names)


class Stopped(KeyboardInterrupt):
    """Ctrl-C or SIGTERM (what stops a run started in the background), raised between two steps of the
    run, so that the model is saved and the logs closed; it keeps the signal for the exit status."""


# The signal that asked the run to stop. The handler only records it: an exception raised in the
# handler lands wherever the run is, e.g. inside the tensorboard writer holding its lock, and the
# run could then never close its logs. `check_stop` raises it between steps.
STOP_SIGNAL = []


def stop_on_signal(signum, frame):
    STOP_SIGNAL.append(signum)


def check_stop():
    """Stops the run here, between two steps, once a signal asked it to."""
    if STOP_SIGNAL:
        raise Stopped(STOP_SIGNAL[0])


def signal_name(stop: KeyboardInterrupt) -> str:
    return signal.Signals(stop.args[0]).name if isinstance(stop, Stopped) else "SIGINT"


def given_flags(args, Args) -> dict:
    """The flags a command line (or, from Python, the caller) gave, with their values (flags.given_names)."""
    names = flags.given_names(args)
    return {f.name: getattr(args, f.name) for f in fields(args) if f.name in names}


def num_iterations(args) -> int:
    """The iterations a run's flags make, as a script's main counts them."""
    return args.total_timesteps // (args.num_envs * args.num_steps)


@dataclass
class Run:
    """One run's resolved flags, folder, log and device, and what `--resume` or `--load-model` brought."""

    script: str
    args: object
    dir: str
    name: str
    device: torch.device
    resumed: Optional[dict]
    loaded: Optional[object]
    # The state at the end of the last whole iteration, and the step of the checkpoint on disk.
    last_state: Optional[dict] = None
    written_step: Optional[int] = None
    writer: Optional[LogWriter] = None
    # The last 20 episodes' returns, for the progress line.
    recent_returns: list = field(default_factory=list)
    # The step training has reached (check_stop keeps it), for the stop line.
    global_step: int = 0

    @property
    def num_iterations(self) -> int:
        return num_iterations(self.args)

    def evaluate_loaded(self, evaluate: Callable):
        """--load-model: the model evaluated, nothing trained."""
        evaluate_all(self.loaded, self.args, self.open_log(), self.dir, self.device, 0, evaluate)
        self.close_logs()
        return self.loaded

    def begin(self, state: dict, envs, next_obs_raw: torch.Tensor):
        """Training's start. On --resume, each object of `state` (by its checkpoint key; None where this
        run has none) loads its `state_dict` from the checkpoint, and the envs and the RNGs theirs; then
        the log opens and the clock starts. Returns the step, the first iteration and the next observation
        to go on from: the checkpoint's, or a fresh run's (0, 1, `next_obs_raw`)."""
        global_step, first_iteration, resumed = 0, 1, self.resumed
        if resumed is not None:
            with self.restoring():
                for name, obj in state.items():
                    if obj is not None:
                        obj.load_state_dict(resumed[name])
                restore_env_state(envs, resumed["envs"])
                next_obs_raw, self.recent_returns = resumed["next_obs_raw"], resumed["recent_returns"]
                global_step, first_iteration = resumed["global_step"], resumed["iteration"] + 1
                restore_rng_state(resumed["rng"])
            print(f"resumed at step {global_step}, iteration {first_iteration} of {self.num_iterations}")
        self.global_step = global_step
        self.open_log()
        self.clock = dict(start=time.time(), start_step=global_step, last=time.time(), last_step=global_step)
        return global_step, first_iteration, next_obs_raw

    def log_episodes(self, final_info: dict, global_step: int):
        """The episodes a step of the vector env ended (its `final_info`): each one's return and length
        logged, the last 20 returns kept for the progress line."""
        episode = final_info.get("episode")
        if episode is None:
            return
        ended = final_info["_episode"]
        for r, length in zip(episode["r"][ended], episode["l"][ended]):
            self.writer.add_scalar("charts/episodic_return", r, global_step)
            self.writer.add_scalar("charts/episodic_length", length, global_step)
            self.recent_returns = (self.recent_returns + [float(r)])[-20:]

    def sps(self, global_step: int) -> int:
        """Steps per second since this process started training."""
        return int((global_step - self.clock["start_step"]) / (time.time() - self.clock["start"]))

    def progress(self, global_step: int, last_iteration: bool):
        """A progress line every 10 s and at the end, with the ETA from the speed since the previous line,
        which tracks a change in the machine's load."""
        now, clock, total = time.time(), self.clock, self.args.total_timesteps
        if now - clock["last"] <= 10 and not last_iteration:
            return
        recent_sps = (global_step - clock["last_step"]) / max(now - clock["last"], 1e-9)
        clock["last"], clock["last_step"] = now, global_step
        eta = (total - global_step) / max(recent_sps, 1)
        recent = f"{np.mean(self.recent_returns):.1f}" if self.recent_returns else "n/a"
        print(
            f"step {global_step}/{total} ({100 * global_step / total:.0f}%) "
            f"| SPS {recent_sps:.0f} | return (last 20) {recent} | ETA {eta / 60:.1f} min",
            flush=True,
        )

    def open_log(self) -> LogWriter:
        """The run's tensorboard log (and Weights and Biases run), opened once a resumed run's state is put
        back: a checkpoint that does not fit leaves nothing written."""
        args, run_dir, resumed = self.args, self.dir, self.resumed
        base_values = ", ".join(f"{k}={getattr(args, k)}" for k in base_flags(args.family))
        if args.track:
            import wandb

            # before the writer, so that its scalars sync; a resumed run goes on in the same wandb run
            wandb.init(
                project=args.wandb_project_name,
                entity=args.wandb_entity,
                sync_tensorboard=True,
                config=asdict(args),
                name=os.path.basename(run_dir),
                id=os.path.basename(run_dir),
                resume="allow",
                dir=run_dir,
            )
        # On resuming, the log goes on in the same folder; what it held past the checkpoint is dropped.
        try:
            writer = SummaryWriter(run_dir, purge_step=resumed["global_step"] + 1 if resumed is not None else None)
        except OSError as e:
            raise SystemExit(f"error: the log in {run_dir} cannot be written ({e.strerror or e}); {self.last_good()}")
        writer = LogWriter(writer, run_dir, self.last_good)
        if resumed is None:
            writer.add_text("base", f"{args.base}: {base_values}")
            writer.add_text(
                "hyperparameters",
                "|param|value|\n|-|-|\n%s" % ("\n".join([f"|{key}|{value}|" for key, value in asdict(args).items()])),
            )
        self.writer = writer
        return writer

    @property
    def checkpoint_path(self) -> str:
        return os.path.join(self.dir, "checkpoint.pt")

    @property
    def model_path(self) -> str:
        return os.path.join(self.dir, f"{self.script}.model")

    @contextlib.contextmanager
    def restoring(self):
        """Around putting a checkpoint's state back: state that does not fit this code is one line, not a traceback."""
        try:
            yield
        except (KeyError, TypeError, ValueError, RuntimeError) as e:
            raise SystemExit(
                f"error: {self.dir}'s checkpoint does not fit this {self.script}.py ({type(e).__name__}: "
                f"{str(e).splitlines()[0] if str(e) else e!r}); it was written by other code or other flags"
            )

    def last_good(self) -> str:
        return last_good(self.checkpoint_path)

    def check_rewards(self, rewards: torch.Tensor, global_step: int):
        """A rollout's rewards finite, or one line naming the env and the last good checkpoint."""
        if not torch.isfinite(rewards).all():
            raise SystemExit(
                f"error: {self.args.env_id} returned a non-finite reward before step {global_step}; {self.last_good()}"
            )

    def check_stop(self, global_step: int):
        """Stops the run here, between two steps, once a signal asked it to (`stopping` then writes its files)."""
        self.global_step = global_step
        check_stop()

    @contextlib.contextmanager
    def stopping(self, agent, envs):
        """Training's loop, which a signal stops at a check (check_stop, check_losses): the run's last words
        (`stopped`), then the stop goes on up to `cli`, which exits with the signal's status."""
        try:
            yield
        except KeyboardInterrupt as stop:
            self.stopped(stop, agent, self.global_step, envs)
            raise

    def check_losses(self, terms: dict, global_step: int):
        """A minibatch's stop check (check_stop), then every term of its loss finite, or one line naming the
        first that is not."""
        self.check_stop(global_step)
        bad = next((name for name, value in terms.items() if not torch.isfinite(value)), None)
        if bad is not None:
            raise SystemExit(f"error: non-finite {bad} at step {global_step}; {self.last_good()}")

    def log_update(self, global_step: int, optimizer, losses: dict, stats: dict, clipfracs: list, values, returns, charts):
        """An update's scalars as CleanRL logs them (the learning rates, each loss term, the KL estimates, the
        clip fraction, the critic's explained variance, the speed), and the script's own `charts` by tag."""
        y_pred, y_true = values.cpu().numpy(), returns.cpu().numpy()
        var_y = np.var(y_true)
        explained_var = np.nan if var_y == 0 else 1 - np.var(y_true - y_pred) / var_y
        writer = self.writer
        writer.add_scalar("charts/learning_rate_actor", optimizer.param_groups[0]["lr"], global_step)
        writer.add_scalar("charts/learning_rate_critic", optimizer.param_groups[1]["lr"], global_step)
        for name, value in losses.items():
            writer.add_scalar(f"losses/{name}", value.item(), global_step)
        writer.add_scalar("losses/old_approx_kl", stats["old_approx_kl"].item(), global_step)
        writer.add_scalar("losses/approx_kl", stats["approx_kl"].item(), global_step)
        writer.add_scalar("losses/clipfrac", np.mean(clipfracs), global_step)
        writer.add_scalar("losses/explained_variance", explained_var, global_step)
        writer.add_scalar("charts/SPS", self.sps(global_step), global_step)
        for tag, value in charts.items():
            writer.add_scalar(tag, value, global_step)

    def close_logs(self):
        if self.writer is None:
            return
        self.writer.close()
        if self.args.track:
            import wandb

            wandb.finish()

    def save_model(self, agent, global_step: int, finished: bool) -> bool:
        return save_model(self.model_path, self.script, agent, self.args, global_step, finished)

    def iteration_done(self, iteration: int, state: dict, envs, global_step: int, next_obs_raw):
        """The end of an iteration: the progress line, and everything --resume needs to go on from here bit
        for bit (`state`'s objects as `begin` takes them, the envs, the RNGs) kept for a stop before the
        next one, and written as the checkpoint every --checkpoint-every iterations and at the last."""
        self.progress(global_step, iteration == self.num_iterations)
        if self.args.checkpoint_every <= 0:
            return
        checkpoint = dict(iteration=iteration, global_step=global_step, envs=env_state(envs), next_obs_raw=next_obs_raw)
        checkpoint.update({name: None if obj is None else obj.state_dict() for name, obj in state.items()})
        checkpoint.update(recent_returns=self.recent_returns, rng=rng_state(), script=self.script, args=asdict(self.args))
        self.last_state = copy.deepcopy(checkpoint)
        if iteration % self.args.checkpoint_every == 0 or iteration == self.num_iterations:
            self.writer.flush()  # the log up to the checkpoint is on disk with it
            if save_checkpoint(self.checkpoint_path, self.last_state):
                self.written_step = global_step

    def stopped(self, stop: KeyboardInterrupt, agent, global_step: int, envs):
        """The run's last words on Ctrl-C or SIGTERM: the checkpoint of its last whole iteration, the model
        if asked, the logs closed, and the stop line naming the step --resume goes on from."""
        # A second signal while the files are written is ignored: they are written whole.
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        args = self.args
        state = self.last_state
        if state is not None and state["global_step"] != self.written_step and finite(state):
            self.writer.flush()  # a last state exists only once the log is open
            if save_checkpoint(self.checkpoint_path, state):
                self.written_step = state["global_step"]
        saved_model = args.save_model and self.save_model(agent, global_step, finished=False)
        self.close_logs()
        envs.close()
        saved = f", the model in {self.model_path}" if saved_model else ""
        if not args.save_model:
            saved += " (no model: --save-model was not given)"
        if self.written_step is not None:
            saved += f"; --resume {self.dir} goes on from step {self.written_step}, the checkpoint's"
        elif os.path.isfile(self.checkpoint_path):
            saved += f"; --resume {self.dir} goes on from its last checkpoint"
        print(f"stopped by {signal_name(stop)} at step {global_step}: the logs are in {self.dir}{saved}")
        stop.reported = True

    def finish(self, agent, global_step: int, envs, evaluate: Callable):
        """The end of training: the model saved if asked, the evaluations, the logs closed; a model asked for
        and not written ends the run with a non-zero status, once it is evaluated."""
        saved = not self.args.save_model or self.save_model(agent, global_step, finished=True)
        if saved and self.args.save_model:
            print(f"model saved to {self.model_path}")
        evaluate_all(agent, self.args, self.writer, self.dir, self.device, global_step, evaluate)
        envs.close()
        self.close_logs()
        if not saved:
            weights = (
                f"the trained weights are in {self.checkpoint_path}"
                if self.written_step == global_step
                else "free space and train it again"
            )
            raise SystemExit(f"error: --save-model: {self.model_path} is not written (the error above says why); {weights}")


def start_run(args, Args, script: str, resolve: Callable, make_agent: Callable) -> Run:
    """Everything before a script's first env step: `--resume` and `--load-model` read and checked, the
    flags resolved by the script's `resolve`, printed and seeded, the run folder and its log.
    `make_agent(obs_dim, action_space, model_args)` builds the agent a model file holds."""
    given = given_flags(args, Args)
    resumed = None
    if args.resume is not None:
        resumed = read_checkpoint(args.resume, script)
        extra = [k for k in given if k != "resume"]
        if extra:
            raise SystemExit(f"error: --resume goes on with the run's own flags; drop {flag_names(extra)}")
        unknown = sorted(set(resumed["args"]) - {f.name for f in fields(Args)})
        if unknown:
            raise SystemExit(
                f"error: {args.resume}'s checkpoint has flags {script}.py does not know ({flag_names(unknown)}); "
                "it was written by other code"
            )
        args = Args(**dict(resumed["args"], resume=args.resume))
    if args.load_model is not None:
        extra = [k for k in given if k not in EVALUATION_FLAGS]
        if extra:
            raise SystemExit(f"error: --load-model evaluates the model as it was trained; drop {flag_names(extra)}")
    args = resolve(args)
    if resumed is not None:
        iterations = num_iterations(args)
        if resumed["iteration"] >= iterations:  # not an error: a driver may resume every folder it finds
            print(
                f"the run in {args.resume} is finished (step {resumed['global_step']}, iteration "
                f"{resumed['iteration']} of {iterations}); nothing to resume"
            )
            raise SystemExit(0)
    # Argument checks on every distribution built in the hot loops cost more than the networks.
    torch.distributions.Distribution.set_default_validate_args(False)
    run_name = f"{args.env_id}__{args.exp_name}__{args.seed}__{int(time.time())}"
    base_values = ", ".join(f"{k}={getattr(args, k)}" for k in base_flags(args.family))
    print(f"{script}.py on {args.env_id}, base {args.base}")
    print("flags given: " + (", ".join(f"{flag_names([k])} {v}" for k, v in given.items()) or "none"))
    print(f"base {args.base}: {base_values}")
    newer = newer_env_version(args.env_id)
    if newer is not None:
        print(f"note: gymnasium also has {newer}; this project's results use {args.env_id} (README, 'Env versions')")

    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.backends.cudnn.deterministic = args.torch_deterministic
    torch.set_num_threads(args.num_threads)
    # as many for scipy's OpenBLAS (kernels.largest_eigh), which reads this when it loads, later: by default it
    # takes every core, and at one torch thread its spinning workers doubled the kernel's CPU time
    os.environ.setdefault("OPENBLAS_NUM_THREADS", str(args.num_threads))
    kernels.keep_freed_memory()
    device = torch.device("cuda" if args.cuda else "cpu")

    if args.track:
        check_tracking()
    # A model that cannot be loaded is refused before anything is written.
    loaded = load_model(args.load_model, args, device, script, make_agent) if args.load_model else None
    run_dir = args.resume if resumed is not None else new_run_dir(run_name)
    lock_run_dir(run_dir)
    print(f"run folder {run_dir} (tensorboard --logdir runs)")
    return Run(script, args, run_dir, run_name, device, resumed, loaded)


OFFLINE = "or set WANDB_MODE=offline to log to the run folder and `wandb sync` it later"


def check_tracking(timeout: float = 5.0):
    """--track, before anything is written: wandb's key found (never asked for without a terminal) and its
    server reachable within `timeout`, unless WANDB_MODE keeps the run offline; else one line. wandb.init
    itself retries for minutes on a server it cannot reach."""
    try:
        import wandb
    except ImportError:
        raise SystemExit("error: --track needs the wandb package (pip install wandb)")
    if os.environ.get("WANDB_MODE") in ("offline", "disabled", "dryrun"):
        return
    from wandb.sdk import wandb_setup
    from wandb.sdk.lib import wbauth

    # wandb.setup and wandb.login start wandb's service process (login asks it for the user's name from the
    # server), whose teardown at exit can wait on a server that does not answer: the check starts neither
    base_url = wandb_setup.singleton().settings.base_url  # with WANDB_BASE_URL, as wandb.init reads it
    try:
        key = wbauth.authenticate_session(host=base_url, source="--track", prompt=False, update_session=False)
    except wandb.errors.AuthenticationError as e:
        raise SystemExit(f"error: --track: {e}")
    if key is None:  # the environment, ~/.netrc and wandb's settings, where wandb.init looks
        raise SystemExit(f"error: --track: no Weights and Biases API key (run `wandb login` or set WANDB_API_KEY), {OFFLINE}")
    url = urllib.parse.urlsplit(base_url)
    answer = {}

    def connect():
        try:
            socket.create_connection((url.hostname, url.port or (443 if url.scheme == "https" else 80)), timeout).close()
            answer["ok"] = True
        except OSError as e:
            answer["error"] = e.strerror or str(e)

    thread = threading.Thread(target=connect, daemon=True)  # a resolver that never answers holds only this thread
    thread.start()
    thread.join(timeout)
    if "ok" not in answer:
        reason = answer.get("error", f"no answer in {timeout:.0f} s")
        raise SystemExit(f"error: --track: {url.geturl()} cannot be reached ({reason}); check the network, {OFFLINE}")


def episode_returns(envs, policy: Callable, episodes: int, seed: int) -> np.ndarray:
    """The returns of the first `episodes` episodes that `policy` (a batch of observations to a batch of
    actions, numpy) plays in the vector env `envs` from its reset with `seed`; `envs` is closed after."""
    obs, _ = envs.reset(seed=seed)
    returns = []
    while len(returns) < episodes:
        check_stop()
        obs, _, _, _, infos = envs.step(policy(obs))
        if "final_info" in infos and "episode" in infos["final_info"]:
            returns += [float(r) for r in infos["final_info"]["episode"]["r"][infos["final_info"]["_episode"]]]
    envs.close()
    return np.array(returns[:episodes])


def evaluate_all(agent, args, writer: LogWriter, run_dir: str, device, global_step: int, evaluate: Callable):
    """Evaluation on the env, then on each paper variant if asked; to tensorboard and eval.json.
    `evaluate(agent, args, episodes, device, variant, seed)` is the script's: it acts as the script acts."""
    results = {}
    if args.eval_episodes > 0:
        r = evaluate(agent, args, args.eval_episodes, device, seed=args.seed + 10_000)
        results["original"] = dict(mean=float(r.mean()), std=float(r.std()), returns=r.tolist())
        writer.add_scalar("eval/episodic_return_mean", r.mean(), global_step)
        writer.add_scalar("eval/episodic_return_std", r.std(), global_step)
        print(f"eval {args.env_id}: {r.mean():.1f} ± {r.std():.1f} over {len(r)} episodes")
        write_json(os.path.join(run_dir, "eval.json"), results)
    if args.eval_variants:
        family = env_family(args.env_id)
        if family not in VARIANTS:
            print(f"{args.env_id} has no variants in the paper; none evaluated")
        for i, (name, variant) in enumerate(VARIANTS.get(family, [])):
            r = evaluate(agent, args, max(args.eval_episodes, 1), device, variant, seed=args.seed + 20_000 + i)
            results[name] = dict(variant=variant, mean=float(r.mean()), std=float(r.std()), returns=r.tolist())
            writer.add_scalar("eval_variants/episodic_return_mean", r.mean(), i + 1)
            writer.add_scalar("eval_variants/episodic_return_std", r.std(), i + 1)
            print(f"eval variant {i + 1} ({name}): {r.mean():.1f} ± {r.std():.1f}")
            write_json(os.path.join(run_dir, "eval.json"), results)
    return results


def _named_flags(argv) -> set:
    """The Args fields a command line names: `--x-y v`, `--x-y=v` and `--no-x-y` all name x_y."""
    names = set()
    for token in argv:
        if token.startswith("--"):
            name = token[2:].split("=", 1)[0].replace("-", "_")
            names |= {name, name[3:]} if name.startswith("no_") else {name}
    return names


def _class_sections(cls) -> list:
    """The fields a dataclass defines itself, by the section comments of its source, each `(title,
    [(field, docstring)])`: a line `    # Title: more` after a blank line opens a section."""
    lines = inspect.getsource(cls).splitlines()
    tree = ast.parse(textwrap.dedent("\n".join(lines)))
    body = tree.body[0].body
    sections, title = [], "options"
    field_at = {}
    for k, node in enumerate(body):
        if isinstance(node, ast.AnnAssign):
            nxt = body[k + 1] if k + 1 < len(body) else None
            doc = nxt.value.value if isinstance(nxt, ast.Expr) and isinstance(nxt.value, ast.Constant) else None
            doc = " ".join(doc.split()) if doc else doc  # one paragraph: --help wraps it to the terminal
            field_at[node.lineno] = (node.target.id, doc)
    for number, line in enumerate(lines, 1):
        if re.match(r"^    # \S", line) and (not lines[number - 2].strip() or lines[number - 2].startswith("class ")):
            title = line.strip()[2:].split(":")[0]
            sections.append((title, []))
        elif number in field_at:
            if not sections:
                sections.append((title, []))
            sections[-1][1].append(field_at[number])
    return sections


def _sections(Args) -> list:
    """Args' sections, each `(title, [(field, docstring)])`, with those of the dataclasses it extends
    (PPOArgs, RunArgs, ...; sections of one title joined, in the order of the bases): the bases' sections
    go in as one block at the first section of Args titled as one of them (or at the end), a section of
    both titles holding Args' fields and then the bases'."""
    own, joined = _class_sections(Args), {}
    for c in Args.__mro__[1:]:
        for title, members in _class_sections(c) if "__dataclass_fields__" in vars(c) else []:
            joined.setdefault(title, []).extend(members)
    base = list(joined.items())
    shared = {title for title, _ in base} & {title for title, _ in own}
    at = next((i for i, (title, _) in enumerate(own) if title in shared), len(own))
    mine = dict(own)
    block = [(title, mine.get(title, []) + members) for title, members in base]
    return own[:at] + block + [(title, members) for title, members in own[at:] if title not in shared]


def _grouped(Args, shown: dict):
    """A dataclass of one nested dataclass per section of Args, their flags unprefixed: the same flags as
    Args, in --help by section, with the defaults `shown` in place of Args' own."""
    types = typing.get_type_hints(Args, include_extras=True)
    defaults = {f.name: f for f in fields(Args)}
    groups = []
    for i, (title, members) in enumerate(_sections(Args)):
        spec = []
        for name, doc in members:
            annotation = types[name]
            if typing.get_origin(annotation) is typing.Annotated:
                if any(getattr(e, "__name__", "") == "Suppress" or "Suppress" in repr(e) for e in annotation.__metadata__):
                    continue
                annotation = typing.get_args(annotation)[0]
            default = shown.get(name, defaults[name].default)
            spec.append((name, Annotated[annotation, tyro.conf.arg(help=doc)], field(default=default)))
        group = make_dataclass(f"Group{i}", spec)
        spec_field = Annotated[group, tyro.conf.OmitArgPrefixes, tyro.conf.arg(name=title)]
        groups.append((f"group{i}", spec_field, field(default_factory=group)))
    return make_dataclass("Flags", groups)


def _preset_shown(Args, argv, presets: dict) -> dict:
    """What --help shows in place of Args' defaults: the preset of the --base and --env-id of the command
    line (a two-family script's MuJoCo values under --env-id Hopper-v4), none where the env cannot be made."""

    def given(flag: str, default: str) -> str:
        for i, token in enumerate(argv):
            if token == flag and i + 1 < len(argv):
                return argv[i + 1]
            if token.startswith(flag + "="):
                return token.split("=", 1)[1]
        return default

    defaults = Args()
    return presets.get((given("--base", defaults.base), flags.action_family(given("--env-id", defaults.env_id))), {})


def parse_args(Args, argv, description=None, presets: Optional[dict] = None):
    """Args from a command line, --help by section (env and budget, the algorithm's, PPO's, the run's),
    its defaults those `presets` (the script's PRESETS) give the command line's base and env."""
    shown = _preset_shown(Args, argv, presets) if presets and {"-h", "--help"} & set(argv) else {}
    parsed = tyro.cli(_grouped(Args, shown), args=argv, description=description)
    named = _named_flags(argv)
    values = {}
    for group in fields(parsed):
        for f in fields(getattr(parsed, group.name)):
            values[f.name] = getattr(getattr(parsed, group.name), f.name)
    # only the flags named: those not named are Args' defaults, and given_names tells the two apart
    return Args(**{name: value for name, value in values.items() if name in named})


@contextlib.contextmanager
def pipe_closed_quietly():
    """`--help | head`: a reader who closes the pipe, having read what they wanted, gets exit status 1 and no
    traceback."""
    try:
        yield
    except BrokenPipeError:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # Python's flush at exit would fail again
        raise SystemExit(1)


def cli(main: Callable, Args, presets: dict):
    """`python <script>.py ...`: the flags parsed (--help shows `presets`' values for the command line's base
    and env), Ctrl-C and SIGTERM caught between steps, and the exit status a shell gives a process its signal
    ended (128 + its number)."""
    # gymnasium warns, in colour, at every make of an older env version; main says it once, plainly
    warnings.filterwarnings("ignore", message=".*is out of date.*", category=DeprecationWarning)
    signal.signal(signal.SIGINT, stop_on_signal)
    signal.signal(signal.SIGTERM, stop_on_signal)
    try:
        with pipe_closed_quietly():
            args = parse_args(Args, sys.argv[1:], sys.modules[main.__module__].__doc__, presets)
        main(args)
    except KeyboardInterrupt as stop:
        if not getattr(stop, "reported", False):  # stopped while setting up or evaluating, not training
            print(f"stopped by {signal_name(stop)}; what was written is in runs/")
        raise SystemExit(128 + (stop.args[0] if isinstance(stop, Stopped) else signal.SIGINT))
