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
            "layer_init",
            "compute_gae",
            "compute_mc_returns",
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
            "sigma_change",
            "actor_grad_norms",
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
            "ppo_loss",
            "LOSS_FLAGS",
            "gp_prior_flags",
            "regulariser_flags",
        )
    },
    "make_agent": BNN,
    "BNN_LAYERS": ["bnn_kl_ppo.py", "fbnn_kl_ppo.py"],
    # Family code: a FWVPO script holds the copy of its own family only.
    **{name: [*BOTH, CONTINUOUS] for name in ("action_std_at", "make_env", "make_vec_env", "model_head")},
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


def _module(script):
    return importlib.import_module(script[: -len(".py")])


def test_no_script_holds_a_copy_of_the_run_machinery():
    """What fwvpo_utils holds lives there once: a script that defines one of its names again has forked it."""
    import fwvpo_utils.checkpoints
    import fwvpo_utils.envs
    import fwvpo_utils.fastpath
    import fwvpo_utils.flags
    import fwvpo_utils.kernels
    import fwvpo_utils.runs

    machinery = set()
    shared = (
        fwvpo_utils.checkpoints,
        fwvpo_utils.envs,
        fwvpo_utils.fastpath,
        fwvpo_utils.flags,
        fwvpo_utils.kernels,
        fwvpo_utils.runs,
    )
    for module in shared:
        machinery |= set(top_level_definitions(str(Path(module.__file__).relative_to(ROOT))))
    machinery -= {"resolve_args"}  # each script's own resolve_args calls the shared one, then checks its flags
    copies = {script: sorted(machinery & set(DEFINITIONS[script])) for script in TRAINING}
    assert not any(copies.values()), copies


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
