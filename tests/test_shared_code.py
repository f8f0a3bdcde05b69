"""The scripts duplicate shared code on purpose; this keeps the copies identical, so that a fix made
in one copy fails here until it is made in every copy."""

import ast
import importlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TRAINING = ["ppo.py", "bnn_kl_ppo.py", "fbnn_kl_ppo.py", "fwvpo_ppo.py", "fwvpo_continuous.py"]
BNN = TRAINING[1:]
FWVPO = ["fwvpo_ppo.py", "fwvpo_continuous.py"]
# The scripts that train both action spaces; each FWVPO script trains one (its family's).
BOTH = TRAINING[:3]
DISCRETE, CONTINUOUS = FWVPO

# Each top-level definition meant to be shared, and the scripts that hold an identical copy.
SHARED = {
    **{
        name: TRAINING
        for name in (
            "env_family",
            "obs_noise_variances",
            "GaussianObsNoise",
            "FiniteObservations",
            "layer_init",
            "linear_layers",
            "mlp_forward",
            "ObsNormalizer",
            "compute_gae",
            "compute_mc_returns",
            "check_sizes_and_rates",
            "adopt_base",
            "EVALUATION_FLAGS",
            "new_run_dir",
            "save_model",
            "NOT_ENV_STATE",
            "env_state",
            "restore_env_state",
            "rng_state",
            "restore_rng_state",
            "save_checkpoint",
            "read_checkpoint",
            "last_good",
            "write_json",
            "newer_env_version",
            "flag_names",
            "close_logs",
            "Stopped",
            "STOP_SIGNAL",
            "stop_on_signal",
            "check_stop",
            "signal_name",
            "evaluate_all",
        )
    },
    **{
        name: BNN
        for name in (
            "BayesianLinear",
            "BNNActor",
            "function_spread",
            "mean_weight_sigma",
            "log_sigma_std",
            "actor_grad_norms",
            "load_model",
            "evaluate",
        )
    },
    **{
        name: FWVPO
        for name in (
            "LipschitzCritics",
            "CRITICS",
            "GRADIENT_PENALTY",
            "active_critics",
            "make_critics",
            "StatePool",
            "random_policy_states",
            "MeasurementSet",
            "gp_prior_draws",
            "critic_inputs",
            "dual_gap",
            "train_critics",
            "critic_samples",
            "entropy_hinge",
            "functional_regulariser",
            "draw_measurement_set",
            "gp_prior_cholesky",
            "resolve_base",
            "resolve_args",
            "ppo_loss",
        )
    },
    # Family tables: the both-family scripts' copies here, the FWVPO scripts' by value below.
    **{name: BOTH for name in ("PAPER_OBS_NOISE", "VARIANTS", "BASE_DEFAULTS", "resolve_base")},
    # Family code: a FWVPO script holds the copy of its own family only.
    **{name: [*BOTH, DISCRETE] for name in ("CartPoleVariant", "make_base_env")},
    **{name: [*BOTH, CONTINUOUS] for name in ("action_std_at", "make_env", "make_vec_env", "model_head")},
    "mixture_log_prob": BNN,
    "draw_normal": [*BOTH, CONTINUOUS],
}


def top_level_definitions(script: str) -> dict:
    source = (ROOT / script).read_text()
    found = {}
    for node in ast.parse(source).body:
        if isinstance(node, (ast.FunctionDef, ast.ClassDef)):
            found[node.name] = ast.get_source_segment(source, node)
        elif isinstance(node, ast.Assign) and isinstance(node.targets[0], ast.Name):
            found[node.targets[0].id] = ast.get_source_segment(source, node)
    return found


DEFINITIONS = {script: top_level_definitions(script) for script in TRAINING}


@pytest.mark.parametrize("name", sorted(SHARED))
def test_shared_definition_is_identical_in_every_script_that_holds_it(name):
    scripts = SHARED[name]
    missing = [s for s in scripts if name not in DEFINITIONS[s]]
    assert not missing, f"{name} is missing from {missing}"
    reference = DEFINITIONS[scripts[0]][name]
    differing = [s for s in scripts[1:] if DEFINITIONS[s][name] != reference]
    assert not differing, f"{name} in {differing} differs from its copy in {scripts[0]}"


def _module(script):
    return importlib.import_module(script[: -len(".py")])


@pytest.mark.parametrize("name", ["PAPER_OBS_NOISE", "VARIANTS"])
def test_the_fwvpo_scripts_split_each_env_table_between_them(name):
    """Each env is in the table of exactly one FWVPO script, with the both-family scripts' value."""
    full = getattr(_module(BOTH[0]), name)
    parts = [getattr(_module(s), name) for s in FWVPO]
    assert not set(parts[0]) & set(parts[1])
    assert {**parts[0], **parts[1]} == full


@pytest.mark.parametrize("script, family", [(DISCRETE, "classic"), (CONTINUOUS, "mujoco")])
def test_each_fwvpo_script_holds_its_familys_base_values(script, family):
    full = _module(BOTH[0]).BASE_DEFAULTS
    assert _module(script).BASE_DEFAULTS == {base: {family: values[family]} for base, values in full.items()}
    assert _module(script).FAMILY == family


def test_fwvpo_main_differs_between_the_families_only_by_the_action_std_schedule():
    schedule = (
        "            if args.fixed_action_std:\n                agent.action_std.fill_(action_std_at(global_step))\n",
        "            if args.fixed_action_std:\n"
        '                writer.add_scalar("charts/action_std", agent.action_std[0, 0].item(), global_step)\n',
    )
    continuous = DEFINITIONS[CONTINUOUS]["main"]
    assert all(continuous.count(block) == 1 for block in schedule)
    for block in schedule:
        continuous = continuous.replace(block, "")
    assert continuous == DEFINITIONS[DISCRETE]["main"]
