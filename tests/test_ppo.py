import glob
import os
import signal
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.envs.classic_control.cartpole import CartPoleEnv
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

import ppo
from fwvpo_utils.checkpoints import load_model
from fwvpo_utils.envs import VARIANTS, CartPoleVariant
from fwvpo_utils.flags import env_family
from fwvpo_utils.runs import Stopped, new_run_dir, stop_on_signal

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = dict(num_steps=128, num_minibatches=2, update_epochs=2, eval_episodes=2)


def scalars(run_dir, tag):
    acc = EventAccumulator(run_dir, size_guidance={"scalars": 0})
    acc.Reload()
    return [e.value for e in acc.Scalars(tag)] if tag in acc.Tags()["scalars"] else []


def only_run_dir():
    (run_dir,) = glob.glob("runs/*")
    return run_dir


class NanRewardCartPole(CartPoleEnv):
    def step(self, action):
        obs, _, terminated, truncated, info = super().step(action)
        return obs, float("nan"), terminated, truncated, info


class HugeRewardCartPole(CartPoleEnv):
    """Rewards of 3e38 after its 300th step: their discounted sum overflows float32."""

    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.calls = getattr(self, "calls", 0) + 1
        return obs, (3e38 if self.calls > 300 else reward), terminated, truncated, info


class NanObservationCartPole(CartPoleEnv):
    def step(self, action):
        obs, reward, terminated, truncated, info = super().step(action)
        self.calls = getattr(self, "calls", 0) + 1
        return (obs * np.nan if self.calls == 30 else obs), reward, terminated, truncated, info


class MultiDiscreteActions(gym.Env):
    observation_space = gym.spaces.Box(-1, 1, (3,))
    action_space = gym.spaces.MultiDiscrete([2, 2])


class DictObservations(gym.Env):
    observation_space = gym.spaces.Dict({"x": gym.spaces.Box(-1, 1, (3,))})
    action_space = gym.spaces.Discrete(2)


gym.register("TestNanReward-v0", entry_point=NanRewardCartPole, max_episode_steps=500)
gym.register("TestHugeReward-v0", entry_point=HugeRewardCartPole, max_episode_steps=500)
gym.register("TestNanObservation-v0", entry_point=NanObservationCartPole, max_episode_steps=500)
gym.register("TestMultiDiscrete-v0", entry_point=MultiDiscreteActions)
gym.register("TestDictObs-v0", entry_point=DictObservations)


# ------------------------------------------------------------------------------------------------
# Smoke trainings
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("env_id, base", [("CartPole-v1", "paper"), ("Hopper-v4", "paper"), ("Hopper-v4", "cleanrl")])
def test_smoke_training_logs_and_saves_a_model_that_evaluates_in_a_fresh_process(env_id, base, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ppo.main(ppo.Args(env_id=env_id, base=base, total_timesteps=512, save_model=True, **TINY))
    run_dir = only_run_dir()
    assert len(scalars(run_dir, "charts/episodic_return")) > 0
    for tag in (
        "losses/policy_loss",
        "losses/value_loss",
        "losses/entropy",
        "losses/approx_kl",
        "losses/clipfrac",
        "losses/explained_variance",
        "charts/SPS",
        "eval/episodic_return_mean",
    ):
        assert len(scalars(run_dir, tag)) > 0, tag
    model = os.path.join(run_dir, "ppo.model")
    ckpt = torch.load(model, weights_only=False)
    assert ckpt["script"] == "ppo" and ckpt["env_id"] == env_id
    assert ckpt["args"]["base"] == base
    if ckpt["args"]["norm_obs"]:  # the observation statistics travel with the model
        assert ckpt["model"]["obs_normalizer.count"] > 500
    if ckpt["args"]["fixed_action_std"]:  # and so does the scheduled action std
        assert ckpt["model"]["action_std"].eq(0.6).all()
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "ppo.py"), "--env-id", env_id, "--load-model", model, "--eval-episodes", "2"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
    )
    assert out.returncode == 0, out.stderr
    assert f"eval {env_id}:" in out.stdout


def test_a_signal_is_only_recorded_by_the_handler_and_raised_between_steps(monkeypatch):
    import fwvpo_utils.runs

    monkeypatch.setattr(fwvpo_utils.runs, "STOP_SIGNAL", [])
    stop_on_signal(signal.SIGTERM, None)  # raises nothing where the run is: it may hold a library's lock
    with pytest.raises(Stopped) as stop:
        fwvpo_utils.runs.check_stop()
    assert stop.value.args[0] == signal.SIGTERM


def test_sigterm_to_a_background_run_saves_the_model(tmp_path):
    # nohup-style: SIGINT ignored by the parent, as a shell does for `cmd &`
    proc = subprocess.Popen(
        [sys.executable, os.path.join(ROOT, "ppo.py"), "--total-timesteps", "10000000", "--save-model", "--exp-name", "bg"],
        cwd=tmp_path,
        env=dict(os.environ, OMP_NUM_THREADS="1"),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_IGN),
    )
    for line in proc.stdout:
        if line.startswith("step "):  # the first progress line: training is under way
            break
    proc.send_signal(signal.SIGTERM)
    rest = proc.communicate(timeout=60)[0]
    models = glob.glob(str(tmp_path / "runs" / "*bg*" / "ppo.model"))
    assert len(models) == 1 and torch.load(models[0], weights_only=False)["script"] == "ppo"
    # one line says what was saved and where, with no traceback, and the exit status is the shell's
    (line,) = [line for line in rest.splitlines() if line.startswith("stopped")]
    assert line.startswith("stopped by SIGTERM at step ") and os.path.relpath(models[0], tmp_path) in line
    assert "Traceback" not in rest and proc.returncode == 128 + signal.SIGTERM
    assert not glob.glob(str(tmp_path / "runs" / "*bg*" / "*.tmp"))


def test_loaded_model_freezes_observation_statistics(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ppo.main(ppo.Args(env_id="Hopper-v4", norm_obs=True, total_timesteps=256, save_model=True, **TINY))
    model = os.path.join(only_run_dir(), "ppo.model")
    args = ppo.resolve_args(ppo.Args(env_id="Hopper-v4"))
    assert not args.norm_obs  # the paper's base: the model's own statistics must win
    agent = load_model(model, args, torch.device("cpu"), "ppo", ppo.make_agent)
    before = {k: v.clone() for k, v in agent.obs_normalizer.state_dict().items()}
    ppo.evaluate(agent, args, 2, torch.device("cpu"))
    for k, v in agent.obs_normalizer.state_dict().items():
        assert torch.equal(v, before[k]), k


def test_same_seed_gives_identical_losses(tmp_path, monkeypatch):
    losses = []
    for i in range(2):
        (tmp_path / str(i)).mkdir()
        monkeypatch.chdir(tmp_path / str(i))
        ppo.main(ppo.Args(env_id="CartPole-v1", total_timesteps=384, seed=7, **{**TINY, "eval_episodes": 0}))
        run_dir = only_run_dir()
        losses.append([scalars(run_dir, t) for t in ("losses/policy_loss", "losses/value_loss", "losses/approx_kl")])
    assert len(losses[0][0]) == 3
    assert losses[0] == losses[1]


def test_eval_variants_writes_json_for_each_paper_variant(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ppo.main(ppo.Args(env_id="CartPole-v1", total_timesteps=256, eval_variants=True, **{**TINY, "eval_episodes": 1}))
    import json

    with open(os.path.join(only_run_dir(), "eval.json")) as f:
        results = json.load(f)
    assert list(results)[0] == "original"
    assert [v["variant"]["gravity_offset"] for k, v in results.items() if k != "original"] == [5, 10, 15, 20, 25]


def test_env_without_paper_variants_says_so(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    ppo.main(ppo.Args(env_id="MountainCar-v0", total_timesteps=256, eval_variants=True, **{**TINY, "eval_episodes": 0}))
    assert "MountainCar-v0 has no variants in the paper" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------------
# Acting
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "env_id, head",
    [("CartPole-v1", {}), ("Hopper-v4", {}), ("Hopper-v4", dict(tanh_mean=True, fixed_action_std=True))],
)
def test_act_gives_the_action_log_probability_and_value_the_distribution_and_critic_give(env_id, head):
    env = gym.make(env_id)
    torch.manual_seed(0)
    agent = ppo.Agent(env.observation_space.shape[0], env.action_space, False, **head)
    with torch.no_grad():  # a std away from 1, so that a std mixed up with its log shows
        if hasattr(agent, "actor_logstd"):
            agent.actor_logstd.fill_(-0.7)
    obs = torch.randn(5, env.observation_space.shape[0])
    torch.manual_seed(1)
    action, logprob, value = agent.act(obs, agent.acting_weights())
    torch.manual_seed(1)
    with torch.no_grad():
        expected_action, expected_logprob, _, expected_value = agent.get_action_and_value(obs)
    assert torch.equal(action, expected_action)
    assert torch.equal(logprob, expected_logprob)
    assert torch.equal(value, expected_value)


# ------------------------------------------------------------------------------------------------
# GAE
# ------------------------------------------------------------------------------------------------
def test_gae_matches_hand_computation_with_truncation_bootstrap():
    g, lam = 0.9, 0.5
    # one env, 4 steps: step 1 is truncated (time limit), step 3 terminates
    r = torch.tensor([[1.0], [2.0], [3.0], [4.0]])
    v = torch.tensor([[0.5], [1.0], [1.5], [2.0]])
    term = torch.tensor([[0.0], [0.0], [0.0], [1.0]])
    trunc = torch.tensor([[0.0], [1.0], [0.0], [0.0]])
    final_v = torch.tensor([[0.0], [10.0], [0.0], [0.0]])  # V(final_obs) of the truncated episode
    next_v = torch.tensor([[7.0]])  # ignored: the last step terminated
    adv, ret = ppo.compute_gae(r, v, term, trunc, final_v, next_v, g, lam)
    d3 = 4.0 - 2.0  # termination: no bootstrap
    d2 = 3.0 + g * 2.0 - 1.5
    d1 = 2.0 + g * 10.0 - 1.0  # truncation: bootstrapped from the final observation, episode ends
    d0 = 1.0 + g * 1.0 - 0.5
    a3, a2, a1 = d3, d2 + g * lam * d3, d1
    a0 = d0 + g * lam * a1
    expected = torch.tensor([[a0], [a1], [a2], [a3]])
    assert torch.allclose(adv, expected)
    assert torch.allclose(ret, expected + v)


def test_gae_bootstraps_the_rollout_end_with_next_value():
    adv, _ = ppo.compute_gae(
        torch.tensor([[1.0]]),
        torch.tensor([[0.0]]),
        torch.zeros(1, 1),
        torch.zeros(1, 1),
        torch.zeros(1, 1),
        torch.tensor([[5.0]]),
        0.9,
        0.95,
    )
    assert torch.allclose(adv, torch.tensor([[1.0 + 0.9 * 5.0]]))


# ------------------------------------------------------------------------------------------------
# Robustness experiments
# ------------------------------------------------------------------------------------------------
def test_noise_wrapper_variance_matches_flag():
    var = np.array([0.5, 1.0, 2.0, 0.0])
    env = ppo.GaussianObsNoise(gym.make("CartPole-v1"), var, seed=0)
    samples = np.stack([env.observation(np.zeros(4, dtype=np.float32)) for _ in range(20000)])
    assert np.allclose(samples.var(0), var, rtol=0.05, atol=1e-8)
    assert np.allclose(samples.mean(0), 0, atol=0.05)


def test_noise_flags_give_paper_and_explicit_variances():
    assert ppo.obs_noise_variances(ppo.Args(env_id="CartPole-v1", paper_obs_noise=True), 4).tolist() == [1, 1, 1, 1]
    assert ppo.obs_noise_variances(ppo.Args(env_id="Acrobot-v1", paper_obs_noise=True), 6).tolist() == [0.5] * 4 + [10, 15]
    assert ppo.obs_noise_variances(ppo.Args(env_id="Hopper-v4", paper_obs_noise=True), 11).tolist() == [0.1] * 11
    assert ppo.obs_noise_variances(ppo.Args(env_id="HalfCheetah-v4", paper_obs_noise=True), 17).tolist() == [2.0] * 17
    assert ppo.obs_noise_variances(ppo.Args(env_id="Hopper-v4", obs_noise_var=(0.3,)), 11).tolist() == [0.3] * 11
    assert ppo.obs_noise_variances(ppo.Args(env_id="Hopper-v4"), 11) is None


def test_training_env_adds_the_noise(tmp_path):
    args = ppo.resolve_args(ppo.Args(env_id="CartPole-v1", obs_noise_var=(4.0,)))
    noisy, clean = ppo.make_vec_env(args, "t", 0, 1), gym.make("CartPole-v1")
    o_noisy, _ = noisy.reset(seed=3)
    o_clean, _ = clean.reset(seed=3)
    assert np.abs(o_noisy[0] - o_clean).mean() > 0.5  # clean states are within ±0.05 of zero


def cartpole_step(env, state, action):
    env.reset(seed=0)
    env.state = np.array(state, dtype=np.float64)
    return env.step(action)[0]


def test_cartpole_variant_differs_in_exactly_theta_dot_term_and_gravity():
    x = 10
    variant = CartPoleVariant(gravity_offset=x)
    original = CartPoleEnv()
    assert variant.gravity == pytest.approx(9.8 + x) and original.gravity == pytest.approx(9.8)
    original.gravity = 9.8 + x
    # |theta_dot| = 1: theta_dot**4 == theta_dot**2, so the two agree once gravity agrees
    for state in ([0.1, -0.2, 0.05, 1.0], [0.0, 0.3, -0.1, -1.0]):
        for action in (0, 1):
            assert np.allclose(cartpole_step(variant, state, action), cartpole_step(original, state, action))
    # theta_dot = 2: the variant's temp term is polemass_length * 2**4 * sin(theta)
    state = np.array([0.0, 0.0, 0.1, 2.0])
    changed = cartpole_step(variant, state, 1)
    assert not np.allclose(changed, cartpole_step(original, state, 1))
    e = variant
    temp = (e.force_mag + e.polemass_length * 2.0**4 * np.sin(0.1)) / e.total_mass
    thetaacc = (e.gravity * np.sin(0.1) - np.cos(0.1) * temp) / (
        e.length * (4.0 / 3.0 - e.masspole * np.cos(0.1) ** 2 / e.total_mass)
    )
    xacc = temp - e.polemass_length * thetaacc * np.cos(0.1) / e.total_mass
    # gymnasium's default Euler step: positions advance with the old velocities
    expected = [0.0, e.tau * xacc, 0.1 + e.tau * 2.0, 2.0 + e.tau * thetaacc]
    assert np.allclose(changed, expected, atol=1e-6)


def test_cartpole_variant_keeps_time_limit():
    env = ppo.make_base_env("CartPole-v1", dict(gravity_offset=5))
    assert isinstance(env, gym.wrappers.TimeLimit) and env._max_episode_steps == 500


@pytest.mark.parametrize(
    "env_id,attrs",
    [
        ("Hopper-v4", [dict(_ctrl_cost_weight=x) for x in (1e-3, 1e-2, 0.1, 0.0)]),
        ("HalfCheetah-v4", [dict(_ctrl_cost_weight=x) for x in (0.1, 0.15, 0.01, 0.2)]),
        (
            "Walker2d-v4",
            [dict(_healthy_reward=x, _ctrl_cost_weight=y) for x, y in zip((1, 2, 3, 4), (1e-3, 1e-2, 1e-1, 0.05))],
        ),
        (
            "Humanoid-v4",
            [
                dict(_forward_reward_weight=x, _ctrl_cost_weight=y)
                for x, y in zip((3.25, 5.25, 7.25, 9.25), (0.01, 0.001, 0.001, 0.001))
            ],
        ),
    ],
)
def test_mujoco_variants_set_the_documented_weights(env_id, attrs):
    variants = VARIANTS[env_family(env_id)]
    assert len(variants) == len(attrs)
    for (_, kwargs), expected in zip(variants, attrs):
        env = ppo.make_base_env(env_id, kwargs).unwrapped
        for name, value in expected.items():
            assert getattr(env, name) == pytest.approx(value), (env_id, name)
        env.close()


# ------------------------------------------------------------------------------------------------
# Bad input
# ------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "kwargs,message",
    [
        (dict(env_id="NoSuchEnv-v9"), "unknown env id 'NoSuchEnv-v9'"),
        (dict(env_id="TestDictObs-v0"), "only a flat Box is supported"),
        (dict(env_id="TestMultiDiscrete-v0"), "only Discrete or a flat Box is supported"),
        (dict(total_timesteps=0), "--total-timesteps must be positive"),
        (dict(num_envs=-1), "--num-envs must be positive"),
        (dict(num_steps=0), "--num-steps must be positive"),
        (dict(num_minibatches=0), "--num-minibatches must be positive"),
        (dict(update_epochs=0), "--update-epochs must be positive"),
        (dict(learning_rate_actor=-1e-3), "--learning-rate-actor must be positive"),
        (dict(num_steps=100, num_minibatches=3), "does not split into 3 minibatches"),
        (dict(gamma=1.5), "0 < gamma <= 1"),
        (dict(eval_episodes=-1), "--eval-episodes must be >= 0"),
        (dict(paper_obs_noise=True, obs_noise_var=(1.0,)), "not both"),
        (dict(obs_noise_var=(1.0, 2.0)), "2 noise variances given for a 4-dimensional observation"),
        (dict(obs_noise_var=(-1.0,)), "noise variances must be in [0, 10000]"),
        (dict(obs_noise_var=(1e308,)), "noise variances must be in [0, 10000]"),
        (
            dict(num_envs=1024, num_steps=1_000_000),
            "a rollout of 1024000000 steps (num-envs x num-steps) is past any sensible",
        ),
        (dict(exp_name="../../../../escaped"), "--exp-name '../../../../escaped' must be 1-100 letters"),
        (dict(exp_name="a/b"), "must be 1-100 letters"),
        (dict(exp_name="two\nlines"), "must be 1-100 letters"),
        (dict(exp_name=""), "must be 1-100 letters"),
        (dict(env_id="MountainCar-v0", paper_obs_noise=True), "gives no observation noise for MountainCar-v0"),
        (dict(env_id="LunarLander-v3"), "LunarLander-v3 cannot be made here: Box2D is not installed"),
        (dict(env_id="Hopper-v3"), "Hopper-v3 cannot be made here: The mujoco v2 and v3"),
        (dict(seed=-1), "--seed must be in [0, 2^32)"),
        (dict(num_threads=100_000), "--num-threads 100000 is more than this machine's"),
        (dict(learning_rate_actor=1e10), "--learning-rate-actor must be in (0, 1]"),
        (dict(learning_rate_critic=float("inf")), "--learning-rate-critic must be in (0, 1]"),
        (dict(target_kl=float("nan")), "--target-kl must be positive and finite"),
        (dict(ent_coef=float("nan")), "--ent-coef must be >= 0 and finite"),
        (dict(vf_coef=-1.0), "--vf-coef must be >= 0 and finite"),
        (dict(checkpoint_every=-1), "--checkpoint-every must be >= 0"),
        (dict(total_timesteps=10**11), "--total-timesteps 100000000000 is past any sensible size"),
        (dict(total_timesteps=1999), "--total-timesteps 1999 is less than one rollout of 2000 steps"),
    ],
)
def test_bad_input_gets_a_one_line_error(kwargs, message):
    with pytest.raises(SystemExit) as e:
        ppo.resolve_args(ppo.Args(**kwargs))
    assert message in str(e.value) and "\n" not in str(e.value)


def test_model_from_another_script_or_env_is_refused(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ppo.main(ppo.Args(env_id="CartPole-v1", total_timesteps=128, save_model=True, **{**TINY, "eval_episodes": 0}))
    model = os.path.join(only_run_dir(), "ppo.model")
    with pytest.raises(SystemExit, match="was trained on CartPole-v1, not Acrobot-v1"):
        ppo.main(ppo.Args(env_id="Acrobot-v1", load_model=model))
    ckpt = torch.load(model, weights_only=False)
    ckpt["script"] = "fwvpo_ppo"
    torch.save(ckpt, "other.model")
    with pytest.raises(SystemExit, match="written by fwvpo_ppo.py, not ppo.py"):
        ppo.main(ppo.Args(env_id="CartPole-v1", load_model="other.model"))
    (tmp_path / "junk.model").write_text("not a model")
    with pytest.raises(SystemExit, match="is not a model file"):
        ppo.main(ppo.Args(env_id="CartPole-v1", load_model="junk.model"))


@pytest.mark.filterwarnings("ignore:.*reward is a NaN value")
def test_a_non_finite_reward_stops_the_run_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match="TestNanReward-v0 returned a non-finite reward before step 128; no checkpoint"):
        ppo.main(ppo.Args(env_id="TestNanReward-v0", total_timesteps=512, **TINY))


def test_a_non_finite_loss_names_its_term_and_keeps_the_last_good_checkpoint(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match=r"non-finite policy_loss at step 384; the last good checkpoint \(step 256\)") as e:
        ppo.main(ppo.Args(env_id="TestHugeReward-v0", checkpoint_every=1, total_timesteps=128 * 6, **TINY))
    (checkpoint,) = glob.glob("runs/*/checkpoint.pt")
    assert f"--resume {os.path.dirname(checkpoint)}" in str(e.value)
    ckpt = torch.load(checkpoint, weights_only=False)
    assert ckpt["global_step"] == 256
    assert all(torch.isfinite(v).all() for v in ckpt["agent"].values() if v.is_floating_point())


def test_a_non_finite_observation_is_refused_where_the_env_makes_it(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SystemExit, match="TestNanObservation-v0 returned a non-finite observation at its step 30"):
        ppo.main(ppo.Args(env_id="TestNanObservation-v0", total_timesteps=512, **TINY))


def test_two_runs_of_one_name_get_folders_of_their_own(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    first, second = new_run_dir("same__name"), new_run_dir("same__name")
    assert first != second and os.path.isdir(first) and os.path.isdir(second)


class RunsCode:
    def __reduce__(self):
        return (open, ("code_ran", "w"))


def test_loading_a_crafted_pickle_runs_none_of_its_code(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    torch.save({"script": "ppo", "payload": RunsCode()}, "crafted.model")
    with pytest.raises(SystemExit, match="is not a model file"):
        load_model("crafted.model", ppo.resolve_args(ppo.Args()), torch.device("cpu"), "ppo", ppo.make_agent)
    assert not os.path.exists("code_ran")


def test_a_loaded_model_keeps_its_noise_records_its_steps_and_refuses_training_flags(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    ppo.main(ppo.Args(env_id="CartPole-v1", obs_noise_var=(4.0,), save_model=True, total_timesteps=256, **TINY))
    model = os.path.join(only_run_dir(), "ppo.model")
    ckpt = torch.load(model, weights_only=True)
    assert ckpt["global_step"] == 256 and ckpt["finished"]
    args = ppo.resolve_args(ppo.Args(env_id="CartPole-v1"))
    load_model(model, args, torch.device("cpu"), "ppo", ppo.make_agent)
    assert args.obs_noise_var == (4.0,)  # evaluated on the noise it was trained with
    args = ppo.resolve_args(ppo.Args(env_id="CartPole-v1", obs_noise_var=(0.0,)))
    load_model(model, args, torch.device("cpu"), "ppo", ppo.make_agent)
    assert args.obs_noise_var == (0.0,)  # unless the command says otherwise
    with pytest.raises(SystemExit, match="--load-model evaluates the model as it was trained; drop --learning-rate-actor"):
        ppo.main(ppo.Args(env_id="CartPole-v1", load_model=model, learning_rate_actor=1e-3))


def test_a_full_disk_at_the_final_save_leaves_no_partial_model_and_the_run_evaluates(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)

    def disk_full(obj, path):
        with open(path, "wb") as f:
            f.write(b"partial")
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(ppo.torch, "save", disk_full)
    with pytest.raises(SystemExit) as stop:  # the model asked for is not there: not a success
        ppo.main(ppo.Args(env_id="CartPole-v1", save_model=True, checkpoint_every=0, total_timesteps=256, **TINY))
    assert stop.value.code not in (0, None)
    out = capsys.readouterr().out
    assert "error: the model could not be written" in out and "No space left on device" in out
    assert "eval CartPole-v1:" in out  # the evaluation still runs and is written
    run_dir = only_run_dir()
    assert os.listdir(run_dir) and not glob.glob(os.path.join(run_dir, "ppo.model*"))
    assert os.path.isfile(os.path.join(run_dir, "eval.json"))


def test_track_syncs_the_run_to_weights_and_biases_offline(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("WANDB_MODE", "offline")  # nothing leaves the machine
    monkeypatch.setenv("WANDB_SILENT", "true")
    ppo.main(ppo.Args(env_id="CartPole-v1", track=True, total_timesteps=256, **TINY))
    run_dir = only_run_dir()
    (offline,) = glob.glob(os.path.join(run_dir, "wandb", "offline-run-*"))
    assert glob.glob(os.path.join(offline, "run-*.wandb"))  # the synced log
    assert len(scalars(run_dir, "losses/policy_loss")) == 2  # and tensorboard's, as without --track
