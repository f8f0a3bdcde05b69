"""The shared run machinery (fwvpo_utils), tested directly: locks, resume checks, writes that fail."""

import glob
import os
import subprocess
import sys
import textwrap

import gymnasium as gym
import numpy as np
import pytest
import torch

import fwvpo_utils.runs
import ppo
from fwvpo_utils.checkpoints import read_checkpoint, save_checkpoint
from fwvpo_utils.runs import lock_run_dir, new_run_dir

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
TINY = dict(num_steps=128, update_epochs=1, eval_episodes=0, checkpoint_every=1, total_timesteps=256)


def tiny_run(tmp_path, monkeypatch, **flags) -> str:
    monkeypatch.chdir(tmp_path)
    ppo.main(ppo.Args(exp_name="tiny", **dict(TINY, **flags)))
    (run_dir,) = glob.glob("runs/*tiny*")
    return run_dir


def test_a_run_folder_held_by_another_process_is_refused_naming_it(tmp_path, monkeypatch):
    monkeypatch.setattr(fwvpo_utils.runs, "_LOCKS", {})
    holder = subprocess.Popen(
        [sys.executable, "-c", f"import sys; sys.path.insert(0, {ROOT!r}); from fwvpo_utils.runs import lock_run_dir; "
         f"lock_run_dir({str(tmp_path)!r}); print('held', flush=True); sys.stdin.read()"],
        stdin=subprocess.PIPE, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert holder.stdout.readline().strip() == "held"
        with pytest.raises(SystemExit, match=f"is in use by process {holder.pid}"):
            lock_run_dir(str(tmp_path))
    finally:
        holder.stdin.close()
        holder.wait()
    lock_run_dir(str(tmp_path))  # its holder gone, the folder is free


def test_resuming_a_finished_run_says_it_is_finished_and_writes_nothing(tmp_path, monkeypatch, capsys):
    run_dir = tiny_run(tmp_path, monkeypatch)
    files = sorted(os.listdir(run_dir))
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        ppo.main(ppo.Args(resume=run_dir))
    assert e.value.code == 0 and sorted(os.listdir(run_dir)) == files
    assert "is finished (step 256, iteration 2 of 2); nothing to resume" in capsys.readouterr().out


def test_a_checkpoint_from_other_code_is_one_line_and_writes_nothing(tmp_path, monkeypatch):
    run_dir = tiny_run(tmp_path, monkeypatch, total_timesteps=512, checkpoint_every=1)
    path = os.path.join(run_dir, "checkpoint.pt")
    ckpt = torch.load(path, weights_only=False)
    ckpt["iteration"] = 1  # resumable

    def resume_with(state, message):
        torch.save(state, path)
        files = sorted(os.listdir(run_dir))
        with pytest.raises(SystemExit, match=message) as e:
            ppo.main(ppo.Args(resume=run_dir))
        assert "\n" not in str(e.value) and sorted(os.listdir(run_dir)) == files

    resume_with({k: v for k, v in ckpt.items() if k != "args"}, "lacks args; it was written by other code")
    resume_with(dict(ckpt, args=dict(ckpt["args"], renamed_flag=1)), r"does not know \(--renamed-flag\)")
    wrong = dict(ckpt["agent"])
    wrong["critic.0.weight"] = torch.zeros(3, 3)
    resume_with(dict(ckpt, agent=wrong), "checkpoint does not fit this ppo.py")
    torch.save({"script": "ppo"}, path)
    with pytest.raises(SystemExit, match="lacks agent, args, envs"):
        read_checkpoint(run_dir, "ppo")


def test_a_flag_given_with_its_default_value_is_refused_on_resume(tmp_path):
    common = ["--num-steps", "128", "--update-epochs", "1", "--eval-episodes", "0", "--checkpoint-every", "1"]
    env = dict(os.environ, OMP_NUM_THREADS="1")
    first = subprocess.run(
        [sys.executable, os.path.join(ROOT, "ppo.py"), "--seed", "2", "--total-timesteps", "512", *common],
        cwd=tmp_path, env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert first.returncode == 0, first.stderr
    (run_dir,) = glob.glob(str(tmp_path / "runs" / "*"))
    ckpt = torch.load(os.path.join(run_dir, "checkpoint.pt"), weights_only=False)
    ckpt["iteration"] = 1
    torch.save(ckpt, os.path.join(run_dir, "checkpoint.pt"))
    out = subprocess.run(
        [sys.executable, os.path.join(ROOT, "ppo.py"), "--resume", run_dir, "--seed", "1"],
        cwd=tmp_path, env=env, capture_output=True, text=True,
    )  # fmt: skip
    assert out.returncode == 1 and "--resume goes on with the run's own flags; drop --seed" in out.stderr


def test_a_run_folder_that_cannot_be_made_is_one_line(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)

    def read_only(path, *a, **k):
        raise PermissionError(13, "Permission denied", path)

    monkeypatch.setattr(os, "makedirs", read_only)
    with pytest.raises(SystemExit, match="cannot be made: Permission denied"):
        new_run_dir("name")


FULL_DISK = textwrap.dedent(
    """
    import os, resource, signal, sys
    sys.path.insert(0, {root!r})
    import torch
    from fwvpo_utils.checkpoints import save_checkpoint, save_model
    path = {path!r}
    save_checkpoint(path, dict(agent={{}}, global_step=1))  # the previous, good checkpoint
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)  # a write past the limit fails with EFBIG, as on a full disk
    resource.setrlimit(resource.RLIMIT_FSIZE, (100_000, 100_000))
    big = dict(agent=dict(w=torch.zeros(1_000_000)), global_step=2)
    print("checkpoint written:", save_checkpoint(path, big))
    import dataclasses
    @dataclasses.dataclass
    class A:
        env_id: str = "CartPole-v1"
    class Net(torch.nn.Module):
        def __init__(self):
            super().__init__()
            self.w = torch.nn.Parameter(torch.zeros(1_000_000))
    print("model written:", save_model(path + ".model", "ppo", Net(), A(), 2, True))
    """
)


def test_a_full_disk_leaves_the_previous_checkpoint_and_no_partial_file(tmp_path):
    path = str(tmp_path / "checkpoint.pt")
    out = subprocess.run(
        [sys.executable, "-c", FULL_DISK.format(root=ROOT, path=path)], capture_output=True, text=True, cwd=tmp_path
    )
    assert out.returncode == 0, out.stderr
    assert "checkpoint written: False" in out.stdout and "model written: False" in out.stdout
    assert "error: the checkpoint at step 2 could not be written" in out.stdout
    assert "the last good checkpoint (step 1)" in out.stdout
    assert sorted(os.listdir(tmp_path)) == ["checkpoint.pt"]
    assert torch.load(path, weights_only=False)["global_step"] == 1


def test_checkpoint_and_model_files_are_written_whole(tmp_path):
    path = str(tmp_path / "checkpoint.pt")
    assert save_checkpoint(path, dict(agent=dict(w=torch.ones(3)), global_step=7))
    assert torch.load(path, weights_only=False)["global_step"] == 7
    with pytest.raises(SystemExit, match="non-finite w at step 8"):
        save_checkpoint(path, dict(agent=dict(w=torch.tensor([float("nan")])), global_step=8))
    assert torch.load(path, weights_only=False)["global_step"] == 7
    assert os.listdir(tmp_path) == ["checkpoint.pt"]


class Crafted:
    def __reduce__(self):
        return (os.system, ("echo crafted > ran.txt",))


def test_a_crafted_checkpoint_is_refused_and_its_code_never_runs(tmp_path, monkeypatch):
    run_dir = tiny_run(tmp_path, monkeypatch, total_timesteps=512)
    path = os.path.join(run_dir, "checkpoint.pt")
    ckpt = torch.load(path, weights_only=False)
    ckpt["iteration"] = 1
    torch.save(dict(ckpt, envs=[Crafted()]), path)
    with pytest.raises(SystemExit, match="holds objects other than a checkpoint's state") as e:
        ppo.main(ppo.Args(resume=run_dir))
    assert "\n" not in str(e.value) and not os.path.exists("ran.txt")


@pytest.mark.parametrize("env_id, base", [("CartPole-v1", "paper"), ("Hopper-v4", "cleanrl")])
def test_a_checkpoint_loads_weights_only_with_every_env_state_in_it(tmp_path, monkeypatch, env_id, base):
    """The envs' generators, running statistics and episode queues go in as plain state and come back
    as the objects they were (the resume tests hold the run they give to the run never stopped)."""
    from fwvpo_utils.checkpoints import load_checkpoint_file

    run_dir = tiny_run(tmp_path, monkeypatch, env_id=env_id, base=base)
    ckpt = load_checkpoint_file(os.path.join(run_dir, "checkpoint.pt"))
    assert ckpt["global_step"] == 256 and ckpt["envs"][0]["action_rng"]["__numpy_generator__"]["bit_generator"] == "PCG64"


@pytest.mark.parametrize(
    "change, message",
    [
        (lambda m: m["args"].pop("norm_obs"), "flags are not ppo.py's"),
        (lambda m: m["args"].update(base="other"), "flags are not ppo.py's"),
        (lambda m: m.update(args=[1, 2]), "holds no flags"),
        (lambda m: m["model"]["critic.0.weight"].fill_(float("nan")), "holds non-finite weights"),
        (lambda m: m["model"].pop("critic.0.weight"), "weights do not fit its own flags"),
    ],
)
def test_a_model_file_that_does_not_fit_is_one_line(tmp_path, monkeypatch, change, message):
    from fwvpo_utils.checkpoints import load_model

    run_dir = tiny_run(tmp_path, monkeypatch, save_model=True)
    path = os.path.join(run_dir, "ppo.model")
    model = torch.load(path, weights_only=True)
    change(model)
    torch.save(model, path)
    with pytest.raises(SystemExit, match=message) as e:
        load_model(path, ppo.resolve_args(ppo.Args()), torch.device("cpu"), "ppo", ppo.make_agent)
    assert "\n" not in str(e.value)


@pytest.mark.parametrize("script", ["fbnn_kl_ppo", "fwvpo_ppo", "fwvpo_continuous"])
@pytest.mark.parametrize(
    "flags, message",
    [
        (dict(gp_lengthscale=1e300), "--gp-lengthscale must be in [1e-06, 1e+06], got 1e+300"),
        (dict(gp_jitter=1e-300), "--gp-jitter must be in [1e-10, 1000], got 1e-300"),
        (dict(gp_variance=1e30), "--gp-variance must be in [1e-06, 1e+06]"),
        (dict(obs_noise_var=(1e308,)), "noise variances must be in [0, 10000]"),
    ],
)
def test_the_gp_prior_flags_are_bounded_up_front(script, flags, message):
    module = __import__(script)
    env_id = "Hopper-v4" if script == "fwvpo_continuous" else "CartPole-v1"
    with pytest.raises(SystemExit) as e:
        module.resolve_args(module.Args(env_id=env_id, **flags))
    assert message in str(e.value)


@pytest.mark.parametrize("script", ["fbnn_kl_ppo", "fwvpo_ppo", "fwvpo_continuous"])
def test_a_gp_covariance_that_is_not_positive_definite_is_one_line(script):
    module = __import__(script)
    with pytest.raises(SystemExit, match="not positive definite; raise --gp-jitter"):
        module.gp_prior_cholesky(torch.zeros(5, 4), 1.0, 1.0, 0.0)


@pytest.mark.parametrize("script", ["ppo", "bnn_kl_ppo", "fbnn_kl_ppo", "fwvpo_ppo", "fwvpo_continuous"])
def test_the_command_line_reads_args_by_section_with_flat_names(script, capsys):
    from fwvpo_utils.runs import parse_args

    module = __import__(script)
    assert parse_args(module.Args, []) == module.Args()
    args = parse_args(module.Args, ["--seed", "3", "--no-anneal-lr", "--adam-eps", "1e-5", "--save-model", "--norm-obs"])
    expected = module.Args(seed=3, anneal_lr=False, adam_eps=1e-5, save_model=True, norm_obs=True)
    # the flags named are given, at Args' own value too (--no-anneal-lr); a preset sets only the others
    from fwvpo_utils.flags import given_names

    assert args == expected and given_names(args) == {"seed", "anneal_lr", "adam_eps", "save_model", "norm_obs"}
    with pytest.raises(SystemExit):
        parse_args(module.Args, ["--help"])
    out = capsys.readouterr().out
    lines = [line.strip(" │╭╮─") for line in out.splitlines()]
    titles = [line[: -len(" options")] if line != "options" else line for line in lines if line.endswith("options")]
    own = {"ppo": [], "bnn_kl_ppo": ["Bayesian actor"], "fbnn_kl_ppo": ["Bayesian actor", "Functional KL to a GP prior"]}
    fwvpo = ["Bayesian actor", "FWVPO, eq. (12)", "GP prior and measurement sets"]
    assert titles == ["options", "Environment and budget", *own.get(script, fwvpo), "PPO", "Evaluation", "Run"]
    assert "{None,True,False}" not in out and "--anneal-lr, --no-anneal-lr" in out


@pytest.mark.parametrize(
    "rule, good, bad, message",
    [
        ("positive", 1, 0, "--x must be positive, got 0"),
        ("positive and finite", 1e-3, float("inf"), "--x must be positive and finite, got inf"),
        ("positive and finite", 1e-3, float("nan"), "--x must be positive and finite, got nan"),
        (">= 0 and finite", 0.0, -1e-9, "--x must be >= 0 and finite, got -1e-09"),
        ("(0, 10]", 10.0, 0.0, "--x must be in (0, 10], got 0.0"),
        ("(0, 10]", 1e-9, 10.5, "--x must be in (0, 10], got 10.5"),
        ("[1, 1000]", 1, 1001, "--x must be in [1, 1000], got 1001"),
        (100, 100, 101, "--x 101 is past any sensible size (100)"),
        (("positive", 100), 100, -1, "--x must be positive, got -1"),
        (("positive", 100), 1, 101, "--x 101 is past any sensible size (100)"),
    ],
)
def test_a_flag_rule_passes_inside_its_bounds_and_names_the_flag_outside(rule, good, bad, message):
    from types import SimpleNamespace

    from fwvpo_utils.flags import check

    check(SimpleNamespace(x=good), dict(x=rule))
    check(SimpleNamespace(x=None), dict(x=rule))  # None: left to its default
    with pytest.raises(SystemExit) as e:
        check(SimpleNamespace(x=bad), dict(x=rule))
    assert str(e.value) == f"error: {message}"


@pytest.mark.parametrize(
    "script, flags, message",
    [
        ("bnn_kl_ppo", dict(sigma_init=11.0), "--sigma-init must be in (0, 10], got 11.0"),
        ("bnn_kl_ppo", dict(div_coef=-0.1), "--div-coef must be >= 0 and finite, got -0.1"),
        ("bnn_kl_ppo", dict(num_function_samples=0), "--num-function-samples must be in [1, 1000], got 0"),
        ("fbnn_kl_ppo", dict(measurement_geom_p=0.0), "--measurement-geom-p must be in (0, 1], got 0.0"),
        ("fbnn_kl_ppo", dict(kl_coef=float("inf")), "--kl-coef must be >= 0 and finite, got inf"),
        ("fwvpo_ppo", dict(alpha_prior=-1.0), "--alpha-prior must be >= 0 and finite, got -1.0"),
        ("fwvpo_ppo", dict(critic_steps=1001), "--critic-steps 1001 is past any sensible size (1000)"),
        ("fwvpo_continuous", dict(regularise_every=0), "--regularise-every must be positive, got 0"),
        ("fwvpo_continuous", dict(gp_lengthscale=-1.0), "--gp-lengthscale must be positive and finite, got -1.0"),
        ("fwvpo_continuous", dict(learning_rate_sigma=-1e-3), "--learning-rate-sigma must be >= 0 and finite"),
    ],
)
def test_each_script_checks_its_own_flags_up_front(script, flags, message):
    module = __import__(script)
    env_id = "Hopper-v4" if script == "fwvpo_continuous" else "CartPole-v1"
    module.resolve_args(module.Args(env_id=env_id))
    with pytest.raises(SystemExit) as e:
        module.resolve_args(module.Args(env_id=env_id, **flags))
    assert message in str(e.value)


@pytest.mark.parametrize("shape", [(1, 3), (4, 17)])
def test_draw_normal_is_torch_normal_from_the_same_random_stream(shape):
    from fwvpo_utils.fastpath import draw_normal

    mean, std = torch.randn(shape), torch.rand(shape[-1]).expand(shape)
    torch.manual_seed(2)
    expected = torch.normal(mean, std)
    torch.manual_seed(2)
    assert torch.equal(draw_normal(mean, std), expected)


@pytest.mark.parametrize("rows", [1, 5])
def test_draw_categorical_is_torch_multinomial_from_the_same_random_stream(rows):
    from fwvpo_utils.fastpath import draw_categorical

    for seed in range(200):
        probs = torch.randn(rows, 2 + seed % 5).softmax(-1)
        torch.manual_seed(seed)
        expected, after = torch.multinomial(probs, 1, True), torch.rand(3)
        torch.manual_seed(seed)
        assert torch.equal(draw_categorical(probs), expected) and torch.equal(torch.rand(3), after), seed


# A rollout step's Bayesian draws (CartPole, 3 layers; Hopper, 2; Hopper's 3), and sizes under 16 and not of 16
NOISE_SHAPES = [
    [(1, 4, 64), (1, 1, 64), (1, 64, 64), (1, 1, 64), (1, 64, 2), (1, 1, 2)],
    [(1, 64, 64), (1, 1, 64), (1, 64, 3), (1, 1, 3)],
    [(1, 11, 64), (1, 1, 64), (1, 64, 64), (1, 1, 64), (1, 64, 3), (1, 1, 3)],
    [(3,), (17,), (32, 2), (5,), (5,), (48,), (20,), (16,)],
]


@pytest.mark.parametrize("shapes", NOISE_SHAPES)
def test_normal_buffers_draw_what_a_randn_call_per_shape_draws_from_the_same_random_stream(shapes):
    from fwvpo_utils.fastpath import NormalBuffers

    buffers = NormalBuffers(shapes)
    torch.manual_seed(4)
    torch.randn(1)  # a normal that torch's one-at-a-time path keeps for the next draw
    expected = [[torch.randn(shape) for shape in shapes] for _ in range(3)]
    after = torch.randn(3)
    torch.manual_seed(4)
    torch.randn(1)
    for draw in expected:
        got = buffers.draw()
        assert [g.shape for g in got] == [e.shape for e in draw]
        assert all(torch.equal(g, e) for g, e in zip(got, draw))
    assert torch.equal(torch.randn(3), after)


@pytest.mark.parametrize("rows", [1, 4])
def test_observation_statistics_follow_gymnasiums_running_mean_std(rows):
    from gymnasium.wrappers.utils import RunningMeanStd

    from fwvpo_utils.envs import ObsNormalizer

    torch.manual_seed(0)
    normalizer, reference = ObsNormalizer(3, enabled=True), RunningMeanStd(shape=(3,))
    for _ in range(50):
        x = torch.randn(rows, 3) * torch.tensor([1.0, 10.0, 0.1]) + torch.tensor([0.0, 5.0, -2.0])
        normalizer.update(x)
        reference.update(x.double().numpy())
    assert normalizer.count.item() == pytest.approx(reference.count, rel=1e-12)
    np.testing.assert_allclose(normalizer.mean.numpy(), reference.mean, rtol=1e-12, atol=1e-14)
    np.testing.assert_allclose(normalizer.var.numpy(), reference.var, rtol=1e-12)


def test_mlp_forward_of_linear_layers_is_the_sequentials_own_output():
    from fwvpo_utils.fastpath import linear_layers, mlp_forward

    torch.manual_seed(0)
    net = torch.nn.Sequential(
        torch.nn.Linear(5, 7), torch.nn.Tanh(), torch.nn.Linear(7, 7), torch.nn.Tanh(), torch.nn.Linear(7, 3)
    )
    for rows in (1, 6):
        x = torch.randn(rows, 5)
        with torch.no_grad():
            assert torch.equal(mlp_forward(linear_layers(net), x), net(x))


def test_episode_returns_are_the_first_episodes_a_policy_plays_from_the_seeded_reset():
    from fwvpo_utils.runs import episode_returns

    def envs():
        return gym.vector.SyncVectorEnv(
            [lambda: gym.wrappers.RecordEpisodeStatistics(gym.make("CartPole-v1"))],
            autoreset_mode=gym.vector.AutoresetMode.SAME_STEP,
        )

    push_left = lambda obs: np.zeros(len(obs), dtype=np.int64)
    # by hand: always pushing left, each episode lasts until the pole falls
    expected = []
    env = gym.make("CartPole-v1")
    env.reset(seed=4)
    for _ in range(3):
        steps, done = 0, False
        while not done:
            _, _, terminated, truncated, _ = env.step(0)
            steps, done = steps + 1, terminated or truncated
        expected.append(float(steps))
        env.reset()
    assert episode_returns(envs(), push_left, 3, seed=4).tolist() == expected
    assert len(episode_returns(envs(), push_left, 2, seed=4)) == 2


def test_the_run_logs_each_ended_episode_and_keeps_the_last_20_returns():
    from fwvpo_utils.runs import Run

    logged = []
    writer = type("Writer", (), {"add_scalar": lambda self, tag, value, step: logged.append((tag, float(value), step))})()
    run = Run("ppo", None, "dir", "name", torch.device("cpu"), None, None, writer=writer)
    for k in range(25):
        ended = np.array([True, k % 2 == 0])
        episode = dict(r=np.array([float(k), 100.0 + k]), l=np.array([k + 1, 7]))
        run.log_episodes(dict(episode=episode, _episode=ended), global_step=10 * k)
    run.log_episodes({}, global_step=999)  # no episode ended: nothing logged
    returns = [value for tag, value, _ in logged if tag == "charts/episodic_return"]
    assert len(returns) == 25 + 13 and ("charts/episodic_length", 7.0, 0) in logged
    assert run.recent_returns == returns[-20:]


def test_only_gives_the_named_flags_and_refuses_any_other():
    from fwvpo_utils.flags import only

    picked = only(ppo.Args(clip_coef=0.3), ppo.LOSS_FLAGS)
    assert picked.clip_coef == 0.3 and sorted(vars(picked)) == sorted(ppo.LOSS_FLAGS)
    with pytest.raises(AttributeError):
        picked.learning_rate_actor


@pytest.mark.parametrize("script", ["ppo.py", "gmm_toy.py"])
def test_help_into_a_closed_pipe_ends_without_a_traceback(script):
    """`python ppo.py --help | head` is a reader's way to page the flags: the pipe closing early is no error to report."""
    proc = subprocess.Popen(
        [sys.executable, script, "--help"], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    proc.stdout.close()  # before the first line is written: every write of the help meets a closed pipe
    err = proc.stderr.read()
    assert proc.wait() == 1 and err == "", err
