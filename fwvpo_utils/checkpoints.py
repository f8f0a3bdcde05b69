"""Checkpoints (everything a run needs to go on bit for bit) and model files, each written whole or not at all."""

import collections
import copy
import json
import os
import pickle
import random
from dataclasses import asdict

import gymnasium as gym
import mujoco
import numpy as np
import torch
from gymnasium.wrappers.utils import RunningMeanStd

from fwvpo_utils.flags import adopt_base

# Attributes of an env or wrapper that are its make-up, not its state: a checkpoint leaves them out.
NOT_ENV_STATE = {
    "env",
    "_saved_kwargs",
    "_action_space",
    "_observation_space",
    "action_space",
    "observation_space",
    "_metadata",
    "metadata",
    "_cached_spec",
    "spec",
    "render_mode",
    "model",
    "data",
    "mujoco_renderer",
    "func",
    "_update_running_mean",
}


def plain(value):
    """A copy of an env attribute in types a weights-only load accepts: numpy's generators, gymnasium's
    running statistics and deques become tagged dicts of their state; arrays and scalars stay."""
    if isinstance(value, np.random.Generator):
        return {"__numpy_generator__": value.bit_generator.state}
    if isinstance(value, RunningMeanStd):
        return {"__running_mean_std__": plain(vars(value))}
    if isinstance(value, collections.deque):
        return {"__deque__": [plain(v) for v in value], "maxlen": value.maxlen}
    if isinstance(value, dict):
        return {k: plain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(plain(v) for v in value)
    return copy.deepcopy(value)


def unplain(value):
    """The object `plain` made a copy of."""
    if isinstance(value, dict) and "__numpy_generator__" in value:
        state = value["__numpy_generator__"]
        generator = np.random.Generator(getattr(np.random, state["bit_generator"])())
        generator.bit_generator.state = state
        return generator
    if isinstance(value, dict) and "__running_mean_std__" in value:
        rms = RunningMeanStd.__new__(RunningMeanStd)
        rms.__dict__.update(unplain(value["__running_mean_std__"]))
        return rms
    if isinstance(value, dict) and "__deque__" in value:
        return collections.deque((unplain(v) for v in value["__deque__"]), maxlen=value["maxlen"])
    if isinstance(value, dict):
        return {k: unplain(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return type(value)(unplain(v) for v in value)
    return copy.deepcopy(value)


# What a checkpoint may hold besides tensors and Python's own types: numpy's arrays, scalars and dtypes
# (the envs' state, MuJoCo's, numpy's RNG state). Anything else, a crafted file's code included, is refused.
SAFE_GLOBALS = [
    np.ndarray,
    np.dtype,
    np._core.multiarray._reconstruct,
    np._core.multiarray.scalar,
    *(getattr(np.dtypes, name) for name in np.dtypes.__all__),
]


def load_checkpoint_file(path: str):
    """A checkpoint file, loaded weights-only with SAFE_GLOBALS: loading one never runs code from it."""
    with torch.serialization.safe_globals(SAFE_GLOBALS):
        return torch.load(path, weights_only=True)


def env_state(envs) -> list:
    """What each env needs to go on exactly where it is: the attributes of every wrapper and of the env
    itself (step counters, running statistics, random generators, CartPole's state), MuJoCo's whole
    integration state, and the action space's generator."""
    states = []
    for env in envs.envs:
        layers, layer = [], env
        while layer is not None:
            layers.append({k: plain(v) for k, v in vars(layer).items() if k not in NOT_ENV_STATE and not callable(v)})
            layer = getattr(layer, "env", None)
        base, physics = env.unwrapped, None
        if hasattr(base, "model") and hasattr(base, "data"):
            physics = np.empty(mujoco.mj_stateSize(base.model, mujoco.mjtState.mjSTATE_INTEGRATION))
            mujoco.mj_getState(base.model, base.data, physics, mujoco.mjtState.mjSTATE_INTEGRATION)
        states.append(dict(layers=layers, physics=physics, action_rng=plain(env.action_space.np_random)))
    return states


def restore_env_state(envs, states: list):
    """Puts back what env_state took, into envs made and reset as the run first made them."""
    for env, state in zip(envs.envs, states):
        layer = env
        for saved in state["layers"]:
            for k, v in saved.items():
                setattr(layer, k, unplain(v))
            layer = getattr(layer, "env", None)
        if state["physics"] is not None:
            base = env.unwrapped
            mujoco.mj_setState(base.model, base.data, state["physics"], mujoco.mjtState.mjSTATE_INTEGRATION)
        env.action_space._np_random = unplain(state["action_rng"])


def rng_state() -> dict:
    return dict(python=random.getstate(), numpy=np.random.get_state(), torch=torch.get_rng_state())


def restore_rng_state(state: dict):
    random.setstate(state["python"])
    np.random.set_state(state["numpy"])
    torch.set_rng_state(state["torch"])


def finite(state: dict) -> bool:
    return _non_finite(state) is None


# Not a run's numbers: the envs' attributes hold infinities by design (Hopper's healthy z range is (0.7, inf)).
NOT_NUMBERS = {"envs", "rng", "args", "script"}


def _non_finite(state: dict):
    """What of a checkpoint (or a model's weights) no run can go on from, as `non-finite NAME` or `a negative
    variance, NAME` (a normaliser's), the agent's names as its state_dict gives them; None where all is sound."""
    for name, value in _arrays(state, ""):
        if not torch.isfinite(value).all():
            return f"non-finite {name}"
        if name.rsplit(".", 1)[-1] == "var" and (value < 0).any():
            return f"a negative variance, {name}"
    return None


def _arrays(value, name: str):
    """The floating tensors and arrays in a checkpoint's state, with their names; the agent's unprefixed."""
    if isinstance(value, np.ndarray) and np.issubdtype(value.dtype, np.floating):
        value = torch.from_numpy(value)
    if isinstance(value, torch.Tensor):
        if value.is_floating_point():
            yield name, value
    elif isinstance(value, dict):
        for k, v in value.items():
            if not name and k in NOT_NUMBERS:
                continue
            yield from _arrays(v, k if name in ("", "agent") else f"{name}.{k}")
    elif isinstance(value, (list, tuple)):
        for k, v in enumerate(value):
            yield from _arrays(v, f"{name}.{k}")


def save_checkpoint(path: str, state: dict):
    """The whole training state, written to a temporary file and renamed, and only while every parameter
    is finite: the checkpoint on disk is always one a run can go on from."""
    bad = _non_finite(state)
    if bad is not None:
        raise SystemExit(f"error: {bad} at step {state['global_step']}; {last_good(path)}")
    try:
        torch.save(state, path + ".tmp")
        os.replace(path + ".tmp", path)
    except (OSError, RuntimeError) as e:  # torch reports a full disk as a RuntimeError from its writer
        _remove(path + ".tmp")
        print(f"error: the checkpoint at step {state['global_step']} could not be written ({_reason(e)}); {last_good(path)}")
        return False
    return True


def _remove(path: str):
    try:
        os.remove(path)
    except OSError:
        pass


def _reason(e: Exception) -> str:
    if isinstance(e, OSError):
        return e.strerror or str(e)
    # torch's writer reports a write cut short (a full disk, a file-size limit) as its own RuntimeError
    return f"the write stopped part way: a full disk or a file-size limit? ({str(e).splitlines()[0][:80]})"


def read_checkpoint(run_dir: str, script: str) -> dict:
    """A run folder's checkpoint, written by `script`."""
    path = os.path.join(run_dir, "checkpoint.pt")
    if not os.path.isfile(path):
        raise SystemExit(f"error: no checkpoint in {run_dir} (it is written every --checkpoint-every iterations)")
    try:
        ckpt = load_checkpoint_file(path)
    except pickle.UnpicklingError:  # a crafted file: refused, never run
        raise SystemExit(f"error: {path} holds objects other than a checkpoint's state (tensors, arrays, numbers); refused")
    except Exception as e:  # a file torch cannot read is a user error, not a crash
        raise SystemExit(f"error: {path} is not a checkpoint ({type(e).__name__})")
    if not isinstance(ckpt, dict) or ckpt.get("script") != script:
        raise SystemExit(f"error: {path} was not written by {script}.py")
    missing = sorted(CHECKPOINT_KEYS - ckpt.keys())
    if missing or not isinstance(ckpt["args"], dict):
        raise SystemExit(f"error: {path} lacks {', '.join(missing) or 'its flags'}; it was written by other code")
    bad = _non_finite(ckpt)
    if bad is not None:  # a run writes none such: it was changed, or written by other code
        raise SystemExit(f"error: {path} holds {bad}; no run can go on from it: start the run anew")
    return ckpt


# What every script's checkpoint holds; a script's own state (critics, pool) comes beside it.
CHECKPOINT_KEYS = {"script", "args", "iteration", "global_step", "agent", "optimizer", "envs", "rng"}


def last_good(checkpoint_path: str) -> str:
    """Where a stopped run can go on from, for its last line."""
    if not os.path.isfile(checkpoint_path):
        return "no checkpoint was written yet"
    try:
        ckpt = load_checkpoint_file(checkpoint_path)
        step, bad = ckpt["global_step"], _non_finite(ckpt)
    except Exception:
        return f"the checkpoint in {os.path.dirname(checkpoint_path)} cannot be read"
    if bad is not None:
        return f"the checkpoint in {os.path.dirname(checkpoint_path)} (step {step}) holds {bad}: no run can go on from it"
    return f"the last good checkpoint (step {step}) goes on with --resume {os.path.dirname(checkpoint_path)}"


def save_model(path: str, script: str, agent, args, global_step: int, finished: bool):
    """Written to a temporary file in the same folder, then renamed: a model file is whole or absent."""
    model = dict(
        script=script,
        env_id=args.env_id,
        args=asdict(args),
        model=agent.state_dict(),
        global_step=global_step,
        finished=finished,
    )
    try:
        torch.save(model, path + ".tmp")
        os.replace(path + ".tmp", path)
    except (OSError, RuntimeError) as e:  # a full disk: say so, leave no partial file, and let the run go on
        _remove(path + ".tmp")
        print(f"error: the model could not be written to {path}: {_reason(e)}")
        return False
    return True


def write_json(path: str, data):
    """JSON written whole or not at all, as save_model writes a model; one line where it cannot be."""
    try:
        with open(path + ".tmp", "w") as f:
            json.dump(data, f, indent=2)
        os.replace(path + ".tmp", path)
    except OSError as e:
        _remove(path + ".tmp")
        raise SystemExit(f"error: {path} could not be written: {_reason(e)}")


def load_model(path: str, args, device, script: str, make_agent):
    """An agent from a model file written by `script` for this env, built by make_agent(obs_dim,
    action_space, model_args); a one-line error otherwise."""
    if not os.path.isfile(path):
        raise SystemExit(f"error: no model file at {path}")
    try:
        ckpt = torch.load(path, map_location=device, weights_only=True)
    except Exception as e:  # a file torch cannot read is a user error, not a crash
        raise SystemExit(f"error: {path} is not a model file ({type(e).__name__})")
    if not isinstance(ckpt, dict) or ckpt.get("script") != script:
        raise SystemExit(
            f"error: {path} was written by {ckpt.get('script') if isinstance(ckpt, dict) else 'something else'}.py, not {script}.py"
        )
    missing = {"env_id", "args", "model", "global_step", "finished"} - ckpt.keys()
    if missing:
        raise SystemExit(f"error: {path} lacks {', '.join(sorted(missing))}; it was written by an older {script}.py")
    if ckpt["env_id"] != args.env_id:
        raise SystemExit(f"error: {path} was trained on {ckpt['env_id']}, not {args.env_id}")
    probe = gym.make(args.env_id)
    obs_dim, action_space = probe.observation_space.shape[0], probe.action_space
    probe.close()
    a = ckpt["args"]
    if not isinstance(a, dict) or "base" not in a:
        raise SystemExit(f"error: {path} predates --base or holds no flags; retrain it")
    try:
        agent = make_agent(obs_dim, action_space, a).to(device)
        adopt_base(args, a)
    except (KeyError, TypeError, ValueError) as e:
        raise SystemExit(f"error: {path}'s flags are not {script}.py's ({type(e).__name__}: {e}); retrain it")
    try:
        agent.load_state_dict(ckpt["model"])
    except (RuntimeError, TypeError, AttributeError) as e:
        raise SystemExit(f"error: {path}'s weights do not fit its own flags: {str(e).splitlines()[0]}")
    bad = _non_finite(dict(agent=agent.state_dict()))
    if bad is not None:
        raise SystemExit(
            f"error: {path} holds {bad.replace('non-finite ', 'non-finite weights: ')}; it cannot be evaluated, retrain it"
        )
    state = "finished" if ckpt["finished"] else "stopped before the end"
    print(f"loaded {path}: trained {ckpt['global_step']} steps ({state}), base {a['base']}")
    return agent
