"""The two PPO bases' machinery (their values are each script's Args and PRESETS; DESIGN.md, "PPO base") and the
flag checks every script shares."""

import math
import os
import re
from dataclasses import fields
from types import SimpleNamespace
from typing import Optional

import gymnasium as gym
import numpy as np
import torch

# The flags a PPO base sets, each script's values of them in its Args and PRESETS: printed at a run's start, and
# taken from a model file with its base. A continuous-action family's base also sets CONTINUOUS_FLAGS.
BASE_FLAGS = (
    "num_steps",
    "anneal_lr",
    "adam_eps",
    "advantage",
    "norm_returns",
    "bootstrap_truncation",
    "num_minibatches",
    "norm_adv",
    "clip_vloss",
    "ent_coef",
    "vf_coef",
    "max_grad_norm",
    "orthogonal_init",
    "norm_obs",
    "norm_reward",
)
CONTINUOUS_FLAGS = ("clip_action", "tanh_mean", "fixed_action_std")
BASES, FAMILIES = ("paper", "cleanrl"), ("classic", "mujoco")


def base_flags(family: str) -> tuple:
    return BASE_FLAGS + (CONTINUOUS_FLAGS if family == "mujoco" else ())


class RecordsGiven(type):
    """The metaclass of every script's Args: an instance remembers the fields its caller named (a command line
    names only the flags it gives, runs.parse_args), so that a preset applies where no flag was given, even
    where a given value equals Args' own default. `dataclasses.replace` names every field: a copy it makes
    takes no preset."""

    def __call__(cls, *args, **kwargs):
        obj = super().__call__(*args, **kwargs)
        obj.__dict__["given"] = frozenset(kwargs) | {f.name for f in fields(cls)[: len(args)]}
        return obj


def given_names(args) -> frozenset:
    return args.__dict__.get("given", frozenset())


# Diagonal noise covariances of the paper's appendix G.2, by env family.
PAPER_OBS_NOISE = {
    "CartPole": [1.0, 1.0, 1.0, 1.0],
    "Acrobot": [0.5, 0.5, 0.5, 0.5, 10.0, 15.0],
    "Hopper": 0.1,
    "Walker2d": 0.1,
    "Humanoid": 0.1,
    "HalfCheetah": 2.0,
}


# A run's name is part of a folder's path: no separators, no parent folders, nothing a shell misreads.
SAFE_NAME = re.compile(r"(?![.-])[A-Za-z0-9._-]{1,100}")


MAX_BATCH = 10**6
# Past these one update takes minutes: a typo, not an experiment (the paper's are 80 epochs, 10 function
# samples, 10 critic steps). Each applies to the scripts that have the flag; --num-minibatches is held
# to the batch it splits.
MAX_SIZES = dict(update_epochs=1000, num_function_samples=100, critic_steps=1000)
# The paper's largest is 15 (Acrobot); a variance past this drowns any observation and overflows float32 draws.
MAX_NOISE_VAR = 1e4


def env_family(env_id: str) -> str:
    return env_id.split("/")[-1].split("-")[0]


def action_family(env_id: str) -> Optional[str]:
    """`classic` for discrete actions, `mujoco` for a flat Box; None where the env cannot be made here."""
    try:
        probe = gym.make(env_id)
    except (ImportError, gym.error.Error):  # an unknown id, a missing extra: resolve_args says which
        return None
    space = probe.action_space
    probe.close()
    return "classic" if isinstance(space, gym.spaces.Discrete) else "mujoco" if isinstance(space, gym.spaces.Box) else None


def newer_env_version(env_id: str) -> Optional[str]:
    """The id of the newest registered version of this env, if it is newer than env_id."""
    spec = gym.spec(env_id)
    versions = [s for s in gym.registry.values() if (s.namespace, s.name) == (spec.namespace, spec.name) and s.version]
    newest = max(versions, key=lambda s: s.version, default=spec)
    return newest.id if spec.version is not None and newest.version > spec.version else None


def resolve_base(args, family: str, presets: dict):
    """A fresh run's flags: the script's PRESETS for --base and this env's family where no flag gives a value
    (a resumed run's or a model's flags, resolved already, stay as they are); then the PPO flags checked."""
    if args.family is None:
        given = given_names(args)
        if family == "classic":
            wrong = [name for name in CONTINUOUS_FLAGS if name in given]
            if wrong:
                flag = "--" + wrong[0].replace("_", "-")
                raise SystemExit(f"error: {flag} applies to continuous actions; {args.env_id} has discrete ones")
        for name, value in presets.get((args.base, family), {}).items():
            if name not in given:
                setattr(args, name, value)
        if family == "classic":  # no Gaussian head: its flags have no value
            for name in CONTINUOUS_FLAGS:
                if hasattr(args, name):
                    setattr(args, name, None)
    args.family = family
    if args.norm_returns and args.advantage == "gae":
        raise SystemExit("error: --norm-returns needs --advantage mc; GAE's returns are the critic's own targets")
    if args.checkpoint_every < 0:
        raise SystemExit(f"error: --checkpoint-every must be >= 0, got {args.checkpoint_every}")
    if not 0 < args.adam_eps < 1:
        raise SystemExit(f"error: --adam-eps must be in (0, 1), got {args.adam_eps}")
    for name in ("ent_coef", "vf_coef", "max_grad_norm"):
        if not 0 <= getattr(args, name) < math.inf:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be >= 0 and finite, got {getattr(args, name)}")


def check_sizes_and_rates(args):
    """Bounds past which a flag is a typo, not an experiment: each gets a one-line error, not a crash,
    an allocation failure or a run that silently diverges."""
    if not 0 <= args.seed < 2**32:  # numpy's and the envs' seeds
        raise SystemExit(f"error: --seed must be in [0, 2^32), got {args.seed}")
    if args.num_threads > (os.cpu_count() or 1):
        raise SystemExit(f"error: --num-threads {args.num_threads} is more than this machine's {os.cpu_count()} cores")
    for name, most in (("total_timesteps", 10**10), ("num_envs", 1024), ("num_steps", 10**6), ("eval_episodes", 10**5)):
        if getattr(args, name) > most:
            raise SystemExit(f"error: --{name.replace('_', '-')} {getattr(args, name)} is past any sensible size ({most})")
    check(args, {name: most for name, most in MAX_SIZES.items() if hasattr(args, name)})
    for name in ("learning_rate_actor", "learning_rate_critic"):
        if not 0 < getattr(args, name) <= 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be in (0, 1], got {getattr(args, name)}")
    if not 0 < args.clip_coef <= 1:
        raise SystemExit(f"error: --clip-coef must be in (0, 1], got {args.clip_coef}")
    if args.target_kl is not None and not 0 < args.target_kl < math.inf:
        raise SystemExit(f"error: --target-kl must be positive and finite, got {args.target_kl}")


def resolve_args(args, script: str, presets: dict, family_only: Optional[str] = None, other_script: Optional[str] = None):
    """The script's `presets` (its values by base and env family, as {(base, family): {flag: value}}) applied and
    the input checked, before any training. A script that trains one family names it (`family_only`) and the
    script that trains the other."""
    if not SAFE_NAME.fullmatch(args.exp_name):
        raise SystemExit(
            f"error: --exp-name {args.exp_name!r} must be 1-100 letters, digits, '.', '_' or '-' (it names a folder under runs/)"
        )
    if args.env_id not in gym.registry:
        raise SystemExit(f"error: unknown env id '{args.env_id}' (see gymnasium.registry for the ids)")
    try:
        probe = gym.make(args.env_id)
    except (ImportError, gym.error.Error) as e:  # registered, but its extra or its package is missing
        raise SystemExit(f"error: {args.env_id} cannot be made here: {str(e).splitlines()[0]}")
    obs_space, act_space = probe.observation_space, probe.action_space
    probe.close()
    if not (isinstance(obs_space, gym.spaces.Box) and len(obs_space.shape) == 1):
        raise SystemExit(f"error: {args.env_id} has observation space {obs_space}; only a flat Box is supported")
    if isinstance(act_space, gym.spaces.Box) and len(act_space.shape) == 1:
        family = "mujoco"
    elif isinstance(act_space, gym.spaces.Discrete):
        family = "classic"
    else:
        raise SystemExit(f"error: {args.env_id} has action space {act_space}; only Discrete or a flat Box is supported")
    if family_only is not None and family != family_only:
        kind = "continuous" if family == "mujoco" else "discrete"
        raise SystemExit(f"error: {args.env_id} has {kind} actions, which {script}.py does not train; use {other_script}.py")
    resolve_base(args, family, presets)

    for name in ("total_timesteps", "num_envs", "num_steps", "num_minibatches", "update_epochs", "num_threads"):
        if getattr(args, name) <= 0:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("learning_rate_actor", "learning_rate_critic", "clip_coef"):
        if not getattr(args, name) > 0:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    if not (0 < args.gamma <= 1 and 0 <= args.gae_lambda <= 1):
        raise SystemExit(f"error: need 0 < gamma <= 1 and 0 <= gae-lambda <= 1, got {args.gamma}, {args.gae_lambda}")
    if args.eval_episodes < 0:
        raise SystemExit(f"error: --eval-episodes must be >= 0, got {args.eval_episodes}")
    check_sizes_and_rates(args)
    batch_size = args.num_envs * args.num_steps
    if batch_size > MAX_BATCH:  # the rollout's buffers, several copies of it in the update
        raise SystemExit(
            f"error: a rollout of {batch_size} steps (num-envs x num-steps) is past any sensible size ({MAX_BATCH})"
        )
    if args.total_timesteps < batch_size:
        raise SystemExit(
            f"error: --total-timesteps {args.total_timesteps} is less than one rollout of {batch_size} steps "
            "(num-envs x num-steps)"
        )
    if batch_size % args.num_minibatches != 0:
        raise SystemExit(
            f"error: a batch of {batch_size} steps (num-envs x num-steps) does not split into "
            f"{args.num_minibatches} minibatches"
        )
    if args.cuda and not torch.cuda.is_available():
        raise SystemExit("error: --cuda was given but no CUDA device is available")
    obs_noise_variances(args, obs_space.shape[0])  # fails early on bad noise flags
    return args


def obs_noise_variances(args, obs_dim: int) -> Optional[np.ndarray]:
    """The per-dimension variances of the observation noise the flags ask for, or None."""
    if args.paper_obs_noise and args.obs_noise_var is not None:
        raise SystemExit("error: give either --paper-obs-noise or --obs-noise-var, not both")
    if args.paper_obs_noise:
        family = env_family(args.env_id)
        if family not in PAPER_OBS_NOISE:
            raise SystemExit(f"error: the paper gives no observation noise for {args.env_id}; use --obs-noise-var")
        var = PAPER_OBS_NOISE[family]
    elif args.obs_noise_var is not None:
        var = list(args.obs_noise_var)
    else:
        return None
    var = np.broadcast_to(np.asarray(var, dtype=np.float64), (obs_dim,)) if np.size(var) == 1 else np.asarray(var)
    if var.shape != (obs_dim,):
        raise SystemExit(f"error: {len(var)} noise variances given for a {obs_dim}-dimensional observation")
    if np.any(var < 0) or not np.all(var <= MAX_NOISE_VAR):
        raise SystemExit(f"error: noise variances must be in [0, {MAX_NOISE_VAR:g}], got {var.tolist()}")
    return var.copy()


def adopt_base(args, a: dict):
    """Evaluate a loaded model as it was trained: its base and every value that base set replace this
    run's, and so does its observation noise unless this command gives one."""
    if a.get("base") not in BASES or a.get("family") not in FAMILIES:
        raise ValueError(f"unknown base {a.get('base')!r} or family {a.get('family')!r}")
    for name in ["base", "family", *base_flags(a["family"])]:
        setattr(args, name, a[name])
    if not args.paper_obs_noise and args.obs_noise_var is None:
        args.paper_obs_noise, args.obs_noise_var = a["paper_obs_noise"], a["obs_noise_var"]


# The flags that apply to evaluating a loaded model; any other is the model's own.
EVALUATION_FLAGS = {
    "exp_name",
    "seed",
    "torch_deterministic",
    "cuda",
    "num_threads",
    "capture_video",
    "load_model",
    "env_id",
    "paper_obs_noise",
    "obs_noise_var",
    "eval_episodes",
    "eval_variants",
    "family",
}


# The GP prior's flags: past these bounds its kernel overflows, vanishes, or loses positive definiteness in
# float64 (a lengthscale of 1e300 makes every state the same point; a jitter of 1e-300 adds nothing).
GP_BOUNDS = dict(gp_lengthscale=(1e-6, 1e6), gp_variance=(1e-6, 1e6), gp_jitter=(1e-10, 1e3))


def check_gp_flags(args):
    for name, (low, high) in GP_BOUNDS.items():
        value = getattr(args, name)
        if value is not None and not low <= value <= high:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be in [{low:g}, {high:g}], got {value}")


def only(args, names) -> SimpleNamespace:
    """The flags `names` of `args` and no other, for a function that reads those alone (a script's
    `ppo_loss`): it can then be read, and called, without a whole Args, and reading another flag fails."""
    return SimpleNamespace(**{name: getattr(args, name) for name in names})


def check(args, rules: dict):
    """Each named flag against its rule, in order, the first that fails one line; a None value is a flag left
    to its default. A rule is "positive", "positive and finite", ">= 0 and finite", an interval such as
    "(0, 10]", an int n (past it is past any sensible size), or a tuple of these."""
    for name, rule in rules.items():
        value, flag = getattr(args, name), "--" + name.replace("_", "-")
        for r in rule if isinstance(rule, tuple) else (rule,):
            if value is None:
                continue
            if isinstance(r, int):
                if value > r:
                    raise SystemExit(f"error: {flag} {value} is past any sensible size ({r})")
                continue
            if r == "positive":
                ok = value > 0
            elif r == "positive and finite":
                ok = 0 < value < math.inf
            elif r == ">= 0 and finite":
                ok = 0 <= value < math.inf
            else:  # an interval
                low, high = (float(x) for x in r[1:-1].split(","))
                ok = (low <= value if r[0] == "[" else low < value) and (value <= high if r[-1] == "]" else value < high)
                r = f"in {r}"
            if not ok:
                raise SystemExit(f"error: {flag} must be {r}, got {value}")


def check_fwvpo_flags(args):
    """FWVPO's own flags (fwvpo_ppo.py, fwvpo_continuous.py) after resolve_args: each within its domain, the
    measurement sets within the pool and the rollout, and the GP prior's (check_gp_flags)."""
    if not 1 <= args.bnn_layers <= 3:
        raise SystemExit(f"error: --bnn-layers must be 1, 2 or 3, got {args.bnn_layers}")
    positive = "positive and finite"
    # sigma_init is a fraction of the prior's scale: past 10 the network is noise
    # a sigma learning rate of 0 freezes sigma at sigma_init (Adam's step is then exactly 0): PPO with fixed weight noise
    rules = dict(num_function_samples="positive", sigma_init="(0, 10]", learning_rate_sigma=">= 0 and finite")
    rules.update(dict.fromkeys(("alpha_old", "alpha_prior", "alpha_marginal", "entropy_hinge_coef"), ">= 0 and finite"))
    rules.update(dict.fromkeys(("entropy_rho", "critic_lr", "gp_variance", "gp_jitter", "gp_lengthscale"), positive))
    rules.update(critic_steps="positive", critic_width=("positive", 4096), regularise_every="positive")
    check(args, dict(rules, measurement_size=("positive", 10_000), pool_capacity=10**7))
    if not args.measurement_size <= args.pool_size <= args.pool_capacity:
        raise SystemExit(
            f"error: need measurement-size <= pool-size <= pool-capacity, got "
            f"{args.measurement_size}, {args.pool_size}, {args.pool_capacity}"
        )
    if args.num_envs * args.num_steps < args.measurement_size:
        raise SystemExit(
            f"error: a rollout of {args.num_envs * args.num_steps} steps cannot give the {args.measurement_size} "
            "rollout states of a measurement set; lower --measurement-size"
        )
    if args.entropy_hinge_coef > 0 and args.num_function_samples < 2:
        raise SystemExit("error: the entropy hinge needs --num-function-samples >= 2 (a spread across draws)")
    check_gp_flags(args)
    return args
