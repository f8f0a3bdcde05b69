"""What a memoryless policy can reach on a noisy env (issue 27): a direct search over policies that
act on the one observation they see, on the env as the training scripts make it with
`--paper-obs-noise` (the same base env, the same GaussianObsNoise, the same variances).

    python benchmark/direct_search.py CartPole-v1 --generations 40 --population 48 --episodes 16
    python benchmark/direct_search.py Acrobot-v1 --generations 20 --population 24 --episodes 6
    python benchmark/direct_search.py Hopper-v4 --kinds linear     # noise 0.1 on every dimension
    python benchmark/direct_search.py CartPole-v1 --no-noise --generations 3 --out /tmp/cartpole.json

Policies: linear (argmax of W obs + b for discrete actions, tanh(W obs + b) scaled to the action
bounds for continuous ones) and a tanh MLP with one hidden layer of 8, each on the observation
standardised by the mean and std of noisy observations a random policy sees (fixed before the
search, so a part of the policy, not a memory). The policies are deterministic.

The search: a cross-entropy method with a diagonal Gaussian (Szita and Lorincz 2006, with its
decreasing extra noise), each generation's candidates scored on the same episodes (common seeds),
so that the ranking is not the noise of the episodes. Not CMA-ES (the `cma` package): the linear
policies (10 and 21 parameters) and the MLPs (58 and 83) end at the same return within a standard
error on noisy CartPole and Acrobot, so what bounds the result is the env's noise, not the shape of
the search distribution, and a CEM of a few lines adds no dependency.

Seeds, disjoint from every training run's (claims.py's 1-10 and their vector envs' next few,
tune.py's 101-103): the search's episodes 10000 on, the evaluation's 20000 on, the selection's
30000 on, the random policy's observations for the standardisation 35000 on. An episode's seed
seeds both the env's reset and the noise. After the search, the final mean and the best
candidates of the search are each scored on the selection episodes; the best of them there is the
policy reported, with its mean over the evaluation episodes, which no choice has seen. The best
over the policy kinds is reported as the env's best (a maximum of two such means).

Cost, one core of a loaded 2-core machine: CartPole-v1 about 90 CPU-s a policy kind with the
settings above, Acrobot-v1 about 65; Hopper-v4 steps at about 1.7 ms, so a search of the same
size there is tens of CPU-minutes.

Results: one small JSON per env and noise under benchmark/results/direct_search/, which the report
(benchmark/reproduce.py) reads beside the noisy envs of fig6 and fig3.
"""

import argparse
import json
import os
import sys
import time
from types import SimpleNamespace

import numpy as np

from benchmark.runner import ROOT, package_versions
from fwvpo_utils.envs import FiniteObservations, GaussianObsNoise, make_base_env
from fwvpo_utils.flags import obs_noise_variances

OUT_DIR = os.path.join(ROOT, "benchmark", "results", "direct_search")
SEARCH_SEED, EVAL_SEED, SELECT_SEED = 10_000, 20_000, 30_000
HIDDEN = 8


def noise_name(noise: bool) -> str:
    return "paper-noise" if noise else "no-noise"


def result_path(env_id: str, noise: bool, out_dir: str = OUT_DIR) -> str:
    return os.path.join(out_dir, f"{env_id}__{noise_name(noise)}.json")


class NoisyEnv:
    """The env of a training script's make_env (base env, finiteness check, observation noise), one
    episode per seed: the seed resets the env and restarts the noise's generator."""

    def __init__(self, env_id: str, noise: bool):
        base = make_base_env(env_id)
        dim = base.observation_space.shape[0]
        self.var = obs_noise_variances(SimpleNamespace(env_id=env_id, paper_obs_noise=noise, obs_noise_var=None), dim)
        env = FiniteObservations(base)
        self.noise = GaussianObsNoise(env, self.var, 0) if self.var is not None else None
        self.env = self.noise or env
        space = base.action_space
        self.discrete = hasattr(space, "n")
        self.obs_dim = dim
        self.act_dim = int(space.n) if self.discrete else int(space.shape[0])
        self.low = None if self.discrete else space.low.astype(np.float64)
        self.high = None if self.discrete else space.high.astype(np.float64)

    def reset(self, seed: int):
        if self.noise is not None:
            self.noise.rng = np.random.default_rng(seed)
        obs, _ = self.env.reset(seed=seed)
        return obs

    def episode(self, act, seed: int) -> float:
        obs, total, done = self.reset(seed), 0.0, False
        while not done:
            obs, reward, terminated, truncated, _ = self.env.step(act(obs))
            total += float(reward)
            done = terminated or truncated
        return total

    def random_observations(self, seed: int, steps: int = 2000) -> np.ndarray:
        self.env.action_space.seed(seed)
        out, obs = [], self.reset(seed)
        for i in range(steps):
            out.append(obs)
            obs, _, terminated, truncated, _ = self.env.step(self.env.action_space.sample())
            if terminated or truncated:
                obs = self.reset(seed + 1 + i)
        return np.array(out, dtype=np.float64)


class Policy:
    """A flat parameter vector read as a linear map or a one-hidden-layer tanh MLP, on standardised
    observations."""

    def __init__(self, kind: str, env: NoisyEnv, mean: np.ndarray, std: np.ndarray):
        self.kind, self.env, self.mean, self.std = kind, env, mean, std
        d, a = env.obs_dim, env.act_dim
        self.shapes = [(a, d), (a,)] if kind == "linear" else [(HIDDEN, d), (HIDDEN,), (a, HIDDEN), (a,)]
        self.size = sum(int(np.prod(s)) for s in self.shapes)

    def actor(self, theta: np.ndarray):
        parts, k = [], 0
        for s in self.shapes:
            n = int(np.prod(s))
            parts.append(theta[k : k + n].reshape(s))
            k += n
        env, mean, std = self.env, self.mean, self.std

        def act(obs):
            x = (np.asarray(obs, dtype=np.float64) - mean) / std
            if len(parts) == 4:
                x = np.tanh(parts[0] @ x + parts[1])
            y = parts[-2] @ x + parts[-1]
            if env.discrete:
                return int(np.argmax(y))
            return env.low + (np.tanh(y) + 1.0) * 0.5 * (env.high - env.low)

        return act


def mean_return(env: NoisyEnv, policy: Policy, theta: np.ndarray, seeds) -> np.ndarray:
    act = policy.actor(theta)
    return np.array([env.episode(act, int(s)) for s in seeds])


def cem(env, policy, generations, population, episodes, elite_frac, init_std, rng, log=None):
    """The cross-entropy method; returns the final mean, every candidate with its search score, and
    each generation's best, mean and elite mean."""
    mu, sigma = np.zeros(policy.size), np.full(policy.size, init_std)
    n_elite = max(2, int(round(population * elite_frac)))
    seen, history = [], []
    for g in range(generations):
        seeds = SEARCH_SEED + g * episodes + np.arange(episodes)
        thetas = mu + sigma * rng.standard_normal((population, policy.size))
        scores = np.array([mean_return(env, policy, t, seeds).mean() for t in thetas])
        seen += [(float(s), t) for s, t in zip(scores, thetas)]
        order = np.argsort(scores)[::-1][:n_elite]
        elite = thetas[order]
        history.append([round(float(scores.max()), 2), round(float(scores.mean()), 2), round(float(scores[order].mean()), 2)])
        extra = max(0.0, init_std * 0.1 * (1 - g / max(1, generations - 1)))  # decreasing extra noise
        mu, sigma = elite.mean(0), np.sqrt(elite.var(0) + extra**2 + 1e-8)
        if log:
            log(
                f"  generation {g + 1}/{generations}: best {scores.max():.1f}, mean {scores.mean():.1f}, elite {np.sort(scores)[-n_elite:].mean():.1f}"
            )
    return mu, seen, history


def search(
    env_id: str,
    noise: bool = True,
    kinds=("linear", "mlp"),
    generations: int = 20,
    population: int = 24,
    episodes: int = 6,
    elite_frac: float = 0.2,
    init_std: float = 1.0,
    candidates: int = 5,
    select_episodes: int = 30,
    eval_episodes: int = 100,
    seed: int = 0,
    verbose: bool = True,
) -> dict:
    log = print if verbose else None
    env = NoisyEnv(env_id, noise)
    obs = env.random_observations(SELECT_SEED + 5000)
    o_mean, o_std = obs.mean(0), obs.std(0) + 1e-6
    eval_seeds = EVAL_SEED + np.arange(eval_episodes)
    select_seeds = SELECT_SEED + np.arange(select_episodes)
    env.env.action_space.seed(EVAL_SEED)
    random_returns = np.array([env.episode(lambda _o: env.env.action_space.sample(), int(s)) for s in eval_seeds])
    out = dict(
        env_id=env_id,
        noise=noise_name(noise),
        noise_variances=None if env.var is None else [float(v) for v in env.var],
        method="cross-entropy method, diagonal Gaussian, common episode seeds per generation",
        settings=dict(
            generations=generations,
            population=population,
            episodes_per_candidate=episodes,
            elite_frac=elite_frac,
            init_std=init_std,
            candidates_selected_from=candidates + 1,
            select_episodes=select_episodes,
            eval_episodes=eval_episodes,
            seed=seed,
            hidden=HIDDEN,
        ),
        seeds=dict(
            search=f"{SEARCH_SEED}-{SEARCH_SEED + generations * episodes - 1}",
            select=f"{SELECT_SEED}-{SELECT_SEED + select_episodes - 1}",
            eval=f"{EVAL_SEED}-{EVAL_SEED + eval_episodes - 1}",
        ),
        random_policy=dict(mean=float(random_returns.mean()), std=float(random_returns.std(ddof=1))),
        obs_standardisation=dict(mean=o_mean.tolist(), std=o_std.tolist()),
        kinds={},
    )
    for kind in kinds:
        begin, cpu = time.time(), time.process_time()
        policy = Policy(kind, env, o_mean, o_std)
        if log:
            log(f"{env_id} ({noise_name(noise)}), {kind} policy of {policy.size} parameters")
        rng = np.random.default_rng(seed)
        mu, seen, history = cem(env, policy, generations, population, episodes, elite_frac, init_std, rng, log)
        pool = [mu] + [t for _, t in sorted(seen, key=lambda st: -st[0])[:candidates]]
        selected = [mean_return(env, policy, t, select_seeds).mean() for t in pool]
        best = pool[int(np.argmax(selected))]
        returns = mean_return(env, policy, best, eval_seeds)
        out["kinds"][kind] = dict(
            parameters=policy.size,
            eval_mean=float(returns.mean()),
            eval_std=float(returns.std(ddof=1)),
            eval_se=float(returns.std(ddof=1) / np.sqrt(len(returns))),
            select_mean=float(max(selected)),
            chosen="the final mean" if int(np.argmax(selected)) == 0 else "a candidate of the search",
            episodes_run=generations * population * episodes + len(pool) * select_episodes + eval_episodes,
            wall_s=round(time.time() - begin, 1),
            cpu_s=round(time.process_time() - cpu, 1),
            search=history,
            theta=best.tolist(),
        )
        if log:
            k = out["kinds"][kind]
            log(
                f"  {kind}: {k['eval_mean']:.1f} ± {k['eval_se']:.1f} over {eval_episodes} evaluation episodes ({k['cpu_s']} CPU-s)"
            )
    best_kind = max(out["kinds"], key=lambda k: out["kinds"][k]["eval_mean"])
    out["best"] = dict(kind=best_kind, **{k: out["kinds"][best_kind][k] for k in ("eval_mean", "eval_std", "eval_se")})
    return out


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("env_id")
    parser.add_argument("--no-noise", action="store_true", help="the env without observation noise")
    parser.add_argument("--kinds", nargs="+", choices=["linear", "mlp"], default=["linear", "mlp"])
    parser.add_argument("--generations", type=int, default=20)
    parser.add_argument("--population", type=int, default=24)
    parser.add_argument("--episodes", type=int, default=6, help="episodes per candidate and generation")
    parser.add_argument("--select-episodes", type=int, default=30)
    parser.add_argument("--eval-episodes", type=int, default=100)
    parser.add_argument("--seed", type=int, default=0, help="the search's own generator")
    parser.add_argument("--out", default=None, help="default benchmark/results/direct_search/<env>__<noise>.json")
    opts = parser.parse_args(argv)
    noise = not opts.no_noise
    result = search(
        opts.env_id,
        noise,
        tuple(opts.kinds),
        opts.generations,
        opts.population,
        opts.episodes,
        select_episodes=opts.select_episodes,
        eval_episodes=opts.eval_episodes,
        seed=opts.seed,
    )
    result["command"] = "python benchmark/direct_search.py " + " ".join(argv if argv is not None else sys.argv[1:])
    result["versions"] = package_versions()
    path = opts.out or result_path(opts.env_id, noise)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    with open(path + ".tmp", "w") as f:
        json.dump(result, f, indent=1)
        f.write("\n")
    os.replace(path + ".tmp", path)
    b = result["best"]
    print(
        f"{opts.env_id} ({noise_name(noise)}): best {b['eval_mean']:.1f} ± {b['eval_se']:.1f} ({b['kind']}); {os.path.relpath(path)}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
