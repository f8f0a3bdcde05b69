"""Every size flag bounded, as the rollout is (issue 44, row 4): past its bound a size is one line before
anything runs, in every script that has it; at its bound it is accepted."""

import pytest

# ten times the paper's 80 epochs and 10 critic steps, five times the largest function samples swept (20)
BOUNDS = dict(update_epochs=1000, num_function_samples=100, critic_steps=1000)
SCRIPTS = ["ppo", "bnn_kl_ppo", "fbnn_kl_ppo", "fwvpo_ppo", "fwvpo_continuous"]
ENV = dict(fwvpo_continuous="Hopper-v4")


@pytest.mark.parametrize("script", SCRIPTS)
@pytest.mark.parametrize("name", sorted(BOUNDS))
def test_a_size_past_its_bound_is_one_line_before_anything_runs(script, name):
    module = __import__(script)
    if name not in module.Args.__dataclass_fields__:
        pytest.skip(f"{script}.py has no --{name.replace('_', '-')}")
    most, env_id = BOUNDS[name], ENV.get(script, "CartPole-v1")
    with pytest.raises(SystemExit) as e:
        module.resolve_args(module.Args(env_id=env_id, **{name: most + 1}))
    assert str(e.value) == f"error: --{name.replace('_', '-')} {most + 1} is past any sensible size ({most})"
    module.resolve_args(module.Args(env_id=env_id, **{name: most}))


@pytest.mark.parametrize(
    "name, most", [("steps", 100_000), ("num_samples", 100_000), ("critic_steps", 1000), ("critic_hidden", 4096)]
)
def test_a_toy_size_past_its_bound_is_one_line_before_anything_runs(name, most, tmp_path):
    import gmm_toy

    with pytest.raises(SystemExit) as e:
        gmm_toy.main(gmm_toy.Args(output_dir=str(tmp_path / "out"), **{name: most + 1}))
    assert str(e.value) == f"error: --{name.replace('_', '-')} {most + 1} is past any sensible size ({most})"
    assert not (tmp_path / "out").exists()  # nothing is written
