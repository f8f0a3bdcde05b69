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
            "advantages_and_returns",
        )
    },
    **{
        name: BNN
        for name in (
            "BayesianLinear",
            "BNNActor",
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
            "eq12_loss",
            "draw_measurement_set",
            "gp_prior_cholesky",
            "ppo_loss",
            "LOSS_FLAGS",
            "gp_prior_flags",
            "regulariser_flags",
            "make_regulariser",
        )
    },
    "make_agent": BNN,
    "make_optimizer": BNN,
    # The PPO bases' values: what --base cleanrl changes, on classic control and on MuJoCo.
    "CLEANRL": TRAINING,
    "CLEANRL_MUJOCO": [*BOTH, CONTINUOUS],
    "MUJOCO": ["bnn_kl_ppo.py", "fbnn_kl_ppo.py"],  # ppo.py's has no Bayesian layers
    "PRESETS": BOTH,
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
    import fwvpo_utils.diagnostics
    import fwvpo_utils.envs
    import fwvpo_utils.fastpath
    import fwvpo_utils.flags
    import fwvpo_utils.kernels
    import fwvpo_utils.runs

    machinery = set()
    shared = (
        fwvpo_utils.checkpoints,
        fwvpo_utils.diagnostics,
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
        '            if args.fixed_action_std:\n                charts["charts/action_std"] = agent.action_std[0, 0].item()\n',
    )
    continuous = DEFINITIONS[CONTINUOUS]["main"]
    assert all(continuous.count(block) == 1 for block in schedule)
    for block in schedule:
        continuous = continuous.replace(block, "")
    assert continuous == DEFINITIONS[DISCRETE]["main"]


def args_section(script: str, title: str) -> str:
    """The source of one section of a script's Args, from its `# Title` comment to the next blank line."""
    source = DEFINITIONS[script]["Args"]
    start = source.index(f"\n    # {title}")
    return source[start : source.index("\n\n", start + 1)]


def field_docs(script: str, section: str) -> dict:
    """Each field of the section: its line (name, type, default) and its docstring."""
    lines = [line.strip() for line in args_section(script, section).splitlines()[1:] if not line.strip().startswith("#")]
    return {lines[i].split(":")[0]: (lines[i], lines[i + 1]) for i in range(0, len(lines), 2)}


def test_ppo_flags_are_the_same_in_every_script():
    """Name, type, default and docstring of each PPO flag: the same in every script that trains its family by
    default; fwvpo_continuous.py, whose Args are MuJoCo's, differs only in the values MUJOCO changes."""
    reference = field_docs("ppo.py", "PPO")
    for script in BNN:
        own = field_docs(script, "PPO")
        if script == DISCRETE:  # no Gaussian head
            reference_here = {k: v for k, v in reference.items() if k not in ("clip_action", "tanh_mean", "fixed_action_std")}
        else:
            reference_here = reference
        assert own.keys() == reference_here.keys(), script
        for name, (line, doc) in own.items():
            assert doc == reference_here[name][1], (script, name)
            if script != CONTINUOUS:
                assert line == reference_here[name][0], (script, name)
    ppo, continuous = _module("ppo.py"), _module(CONTINUOUS)
    mujoco = {**{k: getattr(ppo.Args(), k) for k in reference}, **ppo.MUJOCO}
    assert {k: getattr(continuous.Args(), k) for k in reference} == {k: mujoco[k] for k in reference}
    assert continuous.Args().total_timesteps == ppo.MUJOCO["total_timesteps"]


def help_entries(text: str) -> dict:
    """Each flag's entry in a --help of one column: its first line and those under it, joined."""
    entries, name = {}, None
    for raw in text.splitlines():
        body = raw.lstrip("│")  # a box's border where the output is a terminal
        indent, line = len(body) - len(body.lstrip()), body.strip("│ ")
        if line.startswith("--") and indent <= 2:  # a flag's first line; the lines under it are indented further
            name = line.split()[0].rstrip(",")
            entries[name] = line
        elif name is not None and line and indent > 2:
            entries[name] += " " + line
        else:
            name = None
    return {name: " ".join(entry.split()) for name, entry in entries.items()}


@pytest.mark.parametrize("script", TRAINING + ["gmm_toy.py"])
def test_help_shows_a_value_for_every_default(script, monkeypatch, capsys):
    """--help names each flag's default as a value; a default of None says in its docstring what None does."""
    from dataclasses import fields

    import tyro

    from fwvpo_utils.runs import parse_args

    module = _module(script)
    monkeypatch.setenv("COLUMNS", "100")  # one column
    with pytest.raises(SystemExit):
        tyro.cli(module.Args, args=["--help"]) if script == "gmm_toy.py" else parse_args(module.Args, ["--help"])
    entries = help_entries(capsys.readouterr().out)
    for f in fields(module.Args):
        if f.name == "family":  # set from the env, not a flag
            continue
        entry = entries["--" + f.name.replace("_", "-")]
        assert "(default: " in entry and "by --base" not in entry, (script, entry)
        if f.default is None:  # a value too, where the docstring says what it does
            assert "None: " in entry, (script, entry)


@pytest.mark.parametrize(
    "argv, steps, anneal",
    [
        ([], "2000", "False"),
        (["--env-id", "Hopper-v4"], "10240", "False"),
        (["--env-id", "Hopper-v4", "--base", "cleanrl"], "2048", "True"),
    ],
)
def test_help_shows_the_preset_of_the_command_lines_base_and_env(argv, steps, anneal):
    """`python ppo.py --env-id Hopper-v4 --help` shows the values the run would take (MUJOCO's), not classic control's."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, COLUMNS="100")
    out = subprocess.run([sys.executable, str(ROOT / "ppo.py"), *argv, "--help"], capture_output=True, text=True, env=env)
    entries = help_entries(out.stdout)
    assert f"(default: {steps})" in entries["--num-steps"] and f"(default: {anneal})" in entries["--anneal-lr"]


# A few tiny iterations of each Bayesian script: enough for two updates, no more.
TINY_BNN = dict(total_timesteps=256, num_steps=128, update_epochs=1, eval_episodes=0, num_function_samples=2)
TINY_OWN = {
    "fbnn_kl_ppo.py": dict(measurement_max=64),
    "fwvpo_ppo.py": dict(measurement_size=8, pool_size=64, critic_steps=1),
    "fwvpo_continuous.py": dict(measurement_size=8, pool_size=64, critic_steps=1),
}


@pytest.mark.parametrize("script", BNN)
def test_only_the_mixture_ratio_computes_the_mixtures_log_probs(script, tmp_path, monkeypatch):
    """The paired ratio takes q_old's own draws in ppo_loss: the update computes no mixture log-probs for it."""
    monkeypatch.chdir(tmp_path)
    module = importlib.import_module(script[:-3])
    calls = []
    plain = module.mixture_log_prob
    monkeypatch.setattr(module, "mixture_log_prob", lambda *a: calls.append(1) or plain(*a))
    env_id = "Hopper-v4" if script == CONTINUOUS else "CartPole-v1"
    for ratio in ("paired", "mixture"):
        module.main(module.Args(env_id=env_id, ratio=ratio, exp_name=ratio, **TINY_BNN, **TINY_OWN.get(script, {})))
        assert len(calls) == {"paired": 0, "mixture": 2}[ratio], (ratio, len(calls))
