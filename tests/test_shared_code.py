"""The scripts duplicate shared code on purpose; this keeps the copies identical, so that a fix made
in one copy fails here until it is made in every copy."""

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
TRAINING = ["ppo.py", "bnn_kl_ppo.py", "fbnn_kl_ppo.py", "fwvpo_ppo.py", "fwvpo_continuous.py"]
BNN = TRAINING[1:]
FWVPO = ["fwvpo_ppo.py", "fwvpo_continuous.py"]

# Each top-level definition meant to be shared, and the scripts that hold an identical copy.
SHARED = {
    **{
        name: TRAINING
        for name in (
            "PAPER_OBS_NOISE",
            "env_family",
            "obs_noise_variances",
            "GaussianObsNoise",
            "FiniteObservations",
            "CartPoleVariant",
            "VARIANTS",
            "make_base_env",
            "make_env",
            "make_vec_env",
            "layer_init",
            "ObsNormalizer",
            "compute_gae",
            "compute_mc_returns",
            "action_std_at",
            "BASE_DEFAULTS",
            "resolve_base",
            "check_sizes_and_rates",
            "model_head",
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
            "stop_on_signal",
            "signal_name",
            "evaluate_all",
        )
    },
    **{name: BNN for name in ("BayesianLinear", "BNNActor", "function_spread", "mean_weight_sigma", "load_model", "evaluate")},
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
            "resolve_args",
            "ppo_loss",
            "main",
        )
    },
    "Agent": ["bnn_kl_ppo.py", "fwvpo_ppo.py", "fwvpo_continuous.py"],
    "mixture_log_prob": BNN,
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
