"""The estimators FWVPO and fBNN-KL-PPO rest on, measured against known answers at the sizes the
scripts use (CartPole-v1, `--base paper`, every other flag at its default):

(a) what fwvpo_ppo.py's Lipschitz critics see (eq. 7, Kantorovich-Rubinstein duality): the dual gap
    on the BNN's draws on a measurement set against the same draws with the output dimensions
    permuted, with the draws of one output shuffled across draws (each output's law kept, their
    joint law changed), and with the states of S permuted; and what the sqrt(|S|) scaling of the
    critics' inputs does to the estimate of one per-state gap at several |S|.
(b) that W estimate (`train_critics` then `dual_gap`, with the script's critic steps, width, learning
    rate, gradient penalty, draw count and actor steps per iteration) against the closed-form W1 of
    two Gaussians shaped as the scripts give them (one row per draw and output dimension): no
    difference, a shift in mean and a change in spread, independent across states or correlated as
    the script's GP prior on its measurement set, at several |S| and seeds; and the same critic fed
    f(S) without the scaling (the Euclidean W1 of eq. 7).
(c) fbnn_kl_ppo.py's SSGE score (`ssge_score`, Shi, Sun and Zhu 2018) against the exact score
    -Sigma^-1 (x - mu) of a Gaussian whose covariance is the script's GP prior on CartPole states
    (RBF kernel), with more white noise, and the identity, at the |S| quantiles of the script's
    geometric measurement-set draw and its `--kl-function-samples` draws.

    python benchmark/estimator_limits.py
    python benchmark/estimator_limits.py --seeds 5 --sizes 128 --iterations 3 --output /tmp/limits.json

The figures are printed and written to benchmark/results/estimator_limits.json (--output) with the
command and the package versions; with the defaults the run takes about 5 CPU-minutes (one torch thread).
"""

import argparse
import copy
import json
import math
import os
import sys
import time
import warnings
from dataclasses import asdict

import gymnasium as gym
import numpy as np
import torch

from benchmark.runner import ROOT, git_commit, load_script, package_versions, script_args

OUTPUT = os.path.join(ROOT, "benchmark", "results", "estimator_limits.json")
# (b)'s pairs of Gaussians, q (the critic's x side) against p: per output dimension mean + sd L z, z ~ N(0, I)
# on S, L = I (states independent) or, for `gp`, the Cholesky factor of fwvpo_ppo.py's GP prior covariance
# on one of its measurement sets (default |S| only); each named for the regime of eq. (12) it stands for.
# The swept ones are also measured at --sizes and with Euclidean inputs.
PROBLEMS = {
    "same law (q against q_old at an update's start)": dict(q=(0.0, 1.0), p=(0.0, 1.0), swept=False, gp=False),
    "mean shift 0.1": dict(q=(0.1, 1.0), p=(0.0, 1.0), swept=False, gp=False),
    "mean shift 0.5": dict(q=(0.5, 1.0), p=(0.0, 1.0), swept=True, gp=False),
    "spread 0.25 against 1 (q's spread against the GP prior's)": dict(q=(0.0, 0.25), p=(0.0, 1.0), swept=True, gp=False),
    "spread 0.3 against 0.25": dict(q=(0.0, 0.3), p=(0.0, 0.25), swept=False, gp=False),
    "spread 0.25 against 1, GP-correlated": dict(q=(0.0, 0.25), p=(0.0, 1.0), swept=False, gp=True),
    "spread 0.3 against 0.25, GP-correlated": dict(q=(0.0, 0.3), p=(0.0, 0.25), swept=False, gp=True),
}
MONTE_CARLO = 100_000  # draws of |L z| for a correlated spread's closed form
QUANTILES = (0.1, 0.25, 0.5, 0.75, 0.9, 0.99)
LARGE = 4096  # draws a side for the trained critic's dual gap without the scripts' sampling noise


def mean_sd(values) -> list:
    values = np.asarray(values, dtype=float)
    return [float(values.mean()), float(values.std(ddof=1)) if len(values) > 1 else 0.0]


def chi_mean(n: int) -> float:
    """E|z| for z ~ N(0, I_n)."""
    return math.sqrt(2) * math.exp(math.lgamma((n + 1) / 2) - math.lgamma(n / 2))


def closed_forms(problem: dict, n: int, chol=None) -> dict:
    """W1 between q and p on n states, three ways. `scripts`: the W the critics estimate, that of the
    laws of a row f(S) / sqrt(n), i.e. W1 under the root-mean-square distance over states. For a shift,
    a translation is the optimal coupling: |dmu|. For a change in spread, y = (s2 / s1) x is, and
    phi(x) = |x| certifies it: |s1 - s2| E|L z| / sqrt(n), E|z| = chi's mean for L = I (`chol` None), a
    mean of MONTE_CARLO draws otherwise. `euclidean`: the same W1 under the Euclidean distance on f(S),
    as eq. (7) writes it, sqrt(n) times `scripts`. `per_state`: the mean over states of the 1-D W1, |dmu| or |s1 - s2| sqrt(2 / pi) times the state's prior sd."""
    (mq, sq), (mp, sp) = problem["q"], problem["p"]
    if sq == sp:
        scripts, per_state = abs(mq - mp), abs(mq - mp)
    elif chol is None:
        scripts, per_state = abs(sq - sp) * chi_mean(n) / math.sqrt(n), abs(sq - sp) * math.sqrt(2 / math.pi)
    else:
        z = torch.randn(n, MONTE_CARLO, dtype=torch.float64, generator=torch.Generator().manual_seed(0))
        scripts = abs(sq - sp) * float((chol @ z).norm(dim=0).mean()) / math.sqrt(n)
        per_state = abs(sq - sp) * math.sqrt(2 / math.pi) * float(chol.square().sum(1).sqrt().mean())
    return dict(scripts=scripts, euclidean=scripts * math.sqrt(n), per_state=per_state)


def load_scripts():
    """Both scripts as modules, with their CartPole-v1 defaults under --base paper resolved."""
    fw = load_script(os.path.join(ROOT, "fwvpo_ppo.py"))
    fw_args = fw.resolve_args(script_args(fw, ["--env-id", "CartPole-v1", "--base", "paper"]))
    fb = load_script(os.path.join(ROOT, "fbnn_kl_ppo.py"))
    fb_args = fb.resolve_args(script_args(fb, ["--env-id", "CartPole-v1", "--base", "paper"]))
    return fw, fw_args, fb, fb_args


# ----------------------------------------------------------------------------- (a) what the critics see


def measurement_set(fw, args, seed: int):
    """A freshly initialised agent of the script and a measurement set as its first iteration draws one:
    a random policy's states for the pool, another's for the rollout (the first rollout's policy is q at
    its initialisation, near uniform)."""
    torch.manual_seed(seed)
    env = gym.make(args.env_id)
    obs_dim = env.observation_space.shape[0]
    agent = fw.make_agent(obs_dim, env.action_space, asdict(args))
    pool = fw.StatePool(args.pool_size, obs_dim, "cpu")
    pool.add(fw.random_policy_states(args, args.pool_size, seed))
    rollout = fw.random_policy_states(args, args.num_steps, seed + 1)
    return agent, fw.draw_measurement_set(pool, rollout, agent, args.measurement_size, fw.gp_prior_flags(args))


def permutation_blindness(fw, args, seed: int) -> dict:
    """The three critics trained as the script trains them in an update's first iteration (its
    `functional_regulariser` at every actor step, the actor held at its initialisation), then each
    critic's dual gap on one set of q's draws, altered three ways, against the same other side."""
    agent, ms = measurement_set(fw, args, seed)
    old_actor = copy.deepcopy(agent.actor).requires_grad_(False)
    flags = fw.regulariser_flags(args)
    names = fw.active_critics(args)
    in_dims = [args.measurement_size * (1 if name == "marginal" else 2) for name in names]
    critics, optimizer = fw.make_critics(names, in_dims, args.critic_width, args.critic_lr)
    for _ in range(args.update_epochs * args.num_minibatches):
        fw.functional_regulariser(agent, old_actor, critics, optimizer, ms, **flags)
    width = critics.mask.shape[1]
    with torch.no_grad():
        f = agent.actor(ms.states, args.num_function_samples)  # [N, |S|, D]
        # draw i's second output paired with draw perm(i)'s first: each output's law kept, their joint not
        decoupled = f.clone()
        decoupled[:, :, 1] = f[torch.randperm(len(f)), :, 1]
        variants = {
            "as drawn": f,
            "outputs permuted": f.flip(-1),
            "one output's draws shuffled": decoupled,
            "states permuted": f[:, torch.randperm(f.shape[1])],
        }
        gaps = {}
        for label, g in variants.items():
            torch.manual_seed(seed + 7)  # the same q_old, prior and W_Y draws on the other side every time
            gaps[label] = fw.dual_gap(critics, *fw.critic_samples(g, agent, old_actor, ms, names, width)).tolist()
        # what the policy reads of the two outputs, the logit gap: its spread over draws, per state
        spread = {label: float((g[..., 0] - g[..., 1]).std(0).mean()) for label, g in variants.items()}
    return dict(critics=list(names), gaps=gaps, logit_gap_spread=spread)


def summarise_blindness(runs: list) -> dict:
    """Per alteration: the largest change of any critic's W from the draws as drawn over the seeds, each
    critic's W, and the logit gap's spread, mean and sd over the seeds."""
    names = runs[0]["critics"]
    out = {}
    for label in runs[0]["gaps"]:
        diffs = [abs(a - b) for r in runs for a, b in zip(r["gaps"][label], r["gaps"]["as drawn"])]
        out[label] = dict(
            max_abs_change=float(max(diffs)),
            gaps_by_critic={n: mean_sd([r["gaps"][label][k] for r in runs]) for k, n in enumerate(names)},
            logit_gap_spread=mean_sd([r["logit_gap_spread"][label] for r in runs]),
        )
    return out


# ----------------------------------------------------------------------------- (b) the W estimate


def w_estimates(
    fw, args, problem: dict, n: int, out_dims: int, iterations: int, seed: int, euclidean: bool, chol=None
) -> dict:
    """One critic trained as the script trains its W[q || p0] critic: at each actor step, fresh
    detached draws of both sides (`num_function_samples` functions, `out_dims` outputs each, as
    `critic_inputs` rows), `critic_steps` steps of `train_critics`, then the W the actor step uses,
    `dual_gap` on fresh draws; `update_epochs` x `num_minibatches` actor steps an iteration, the critic
    warm-started across iterations. Draws are mean + sd L z, L = I (`chol` None) or `chol`. q and p stay
    fixed, as a measurement set and a q that never moved would: the best case for the critic.
    `euclidean`: the rows multiplied back by sqrt(n), so that the critic reads f(S) itself (eq. 7's
    Euclidean W1 as written), its gap divided by sqrt(n) to compare with the scripts' W. Per iteration: the mean of its actor steps' W, their sd,
    the mean of max(W, 0)^2 (what eq. 12's squared terms read), and the trained critic's gap on LARGE
    draws a side."""
    torch.manual_seed(seed)
    critics, optimizer = fw.make_critics(["prior"], [n], args.critic_width, args.critic_lr)
    scale = math.sqrt(n) if euclidean else 1.0
    factor = None if chol is None else chol.float()

    def rows(side, draws):
        mean, sd = problem[side]
        z = torch.randn(draws, n, out_dims)
        return fw.critic_inputs(scale * (mean + sd * (z if factor is None else factor @ z)), n)[None]

    steps, draws = args.update_epochs * args.num_minibatches, args.num_function_samples
    first, per_iteration = None, dict(mean=[], per_step_sd=[], clamped_square=[], large_sample=[])
    for _ in range(iterations):
        estimates = []
        for _ in range(steps):
            fw.train_critics(critics, optimizer, rows("q", draws), rows("p", draws), args.critic_steps)
            with torch.no_grad():
                estimates.append(fw.dual_gap(critics, rows("q", draws), rows("p", draws)).item() / scale)
        first = estimates[0] if first is None else first
        estimates = np.array(estimates)
        per_iteration["mean"].append(float(estimates.mean()))
        per_iteration["per_step_sd"].append(float(estimates.std(ddof=1)))
        per_iteration["clamped_square"].append(float((np.maximum(estimates, 0) ** 2).mean()))
        with torch.no_grad():
            per_iteration["large_sample"].append(fw.dual_gap(critics, rows("q", LARGE), rows("p", LARGE)).item() / scale)
    return dict(first_step=first, **per_iteration)


def summarise_w(runs: list, truth: dict) -> dict:
    """Over seeds, mean and sd: the first actor step's W, and each per-iteration figure at the first
    and the last iteration; the relative error of the mean W against the closed form."""
    out = dict(first_step=mean_sd([r["first_step"] for r in runs]))
    for key in ("mean", "per_step_sd", "clamped_square", "large_sample"):
        for at, i in (("first_iteration", 0), ("last_iteration", -1)):
            out[f"{key}_{at}"] = mean_sd([r[key][i] for r in runs])
            if key in ("mean", "large_sample") and truth["scripts"] > 0:
                out[f"relative_error_{key}_{at}"] = out[f"{key}_{at}"][0] / truth["scripts"] - 1
    out["closed_form"] = truth
    return out


# ----------------------------------------------------------------------------- (c) SSGE


def measurement_sizes(fb, args, draws: int) -> dict:
    """|S| as fbnn_kl_ppo's `draw_measurement_set` draws it, `draws` times: its quantiles."""
    np.random.seed(0)
    batch = args.num_steps * args.num_envs
    limits = (args.measurement_min, args.measurement_max, args.measurement_geom_p)
    sizes = np.array([len(fb.draw_measurement_set(batch, *limits)) for _ in range(draws)])
    return dict(
        quantiles={str(q): int(np.quantile(sizes, q)) for q in QUANTILES},
        mean=float(sizes.mean()),
        capped_share=float((sizes == args.measurement_max).mean()),
        largest=int(args.measurement_max),
    )


def score_accuracy(fb, args, states: torch.Tensor, n: int, jitter, seed: int) -> dict:
    """SSGE from `kl_function_samples` draws of N(0, Sigma) on n of `states`, Sigma the script's GP prior
    covariance there with `jitter` on its diagonal (None: the identity), against -Sigma^-1 x at the draws."""
    g = torch.Generator().manual_seed(seed)
    z = torch.randn(n, args.kl_function_samples, dtype=torch.float64, generator=g)
    if jitter is None:
        x, exact = z.T, -z.T
    else:
        idx = torch.randperm(len(states), generator=g)[:n]
        chol = fb.gp_prior_cholesky(states[idx], args.gp_lengthscale, args.gp_variance, jitter)
        x = (chol @ z).T
        exact = -torch.cholesky_solve(x.T, chol).T
    estimate, kept = fb.ssge_score(x, num_eigs=args.ssge_num_eigs, eig_ratio=args.ssge_eig_ratio)
    return dict(
        cosine=float((estimate * exact).sum() / (estimate.norm() * exact.norm())),
        norm_ratio=float(estimate.norm() / exact.norm()),
        relative_error=float((estimate - exact).norm() / exact.norm()),
        eigenpairs_kept=int(kept),
    )


# ----------------------------------------------------------------------------- the run


def main():
    warnings.filterwarnings("ignore", message=".*is out of date.*", category=DeprecationWarning)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=3, help="seeds per setting")
    parser.add_argument("--sizes", type=int, nargs="+", default=[64, 1024], help="(b)'s |S| beside the default's 128")
    parser.add_argument("--iterations", type=int, default=4, help="iterations of actor steps each critic of (b) trains for")
    parser.add_argument("--size-draws", type=int, default=20_000, help="draws of |S| for its quantiles in (c)")
    parser.add_argument("--output", default=OUTPUT)
    opts = parser.parse_args()
    if opts.seeds < 1 or opts.iterations < 1 or min(opts.sizes) < 2 or opts.size_draws < 1:
        raise SystemExit("error: --seeds, --iterations and --size-draws must be positive and every size at least 2")
    torch.set_num_threads(1)
    start = time.process_time()
    fw, fw_args, fb, fb_args = load_scripts()
    out_dims = int(gym.make(fw_args.env_id).action_space.n)
    result = dict(
        command="python benchmark/estimator_limits.py" + "".join(f" {a}" for a in sys.argv[1:]),
        commit=git_commit(ROOT),
        versions=package_versions(),
        settings=dict(
            env_id=fw_args.env_id,
            base=fw_args.base,
            critic_steps=fw_args.critic_steps,
            critic_width=fw_args.critic_width,
            critic_lr=fw_args.critic_lr,
            gradient_penalty=fw.GRADIENT_PENALTY,
            num_function_samples=fw_args.num_function_samples,
            output_dims=out_dims,
            actor_steps_per_iteration=fw_args.update_epochs * fw_args.num_minibatches,
            measurement_size=fw_args.measurement_size,
            kl_function_samples=fb_args.kl_function_samples,
            gp_lengthscale_fbnn=fb_args.gp_lengthscale,
            gp_jitter_fbnn=fb_args.gp_jitter,
            seeds=opts.seeds,
        ),
    )

    print("(a) the critics' estimate on BNN draws, altered (fwvpo_ppo.py's critics after one iteration's training)")
    blind = summarise_blindness([permutation_blindness(fw, fw_args, seed) for seed in range(opts.seeds)])
    for label, row in blind.items():
        gaps = ", ".join(f"{n} {m:.4f} ± {s:.4f}" for n, (m, s) in row["gaps_by_critic"].items())
        print(
            f"  {label:28s} W: {gaps}; |change| max {row['max_abs_change']:.2e}; "
            f"logit-gap spread {row['logit_gap_spread'][0]:.4f}"
        )
    result["a_permutation"] = blind

    print(f"\n(b) W[q || p] by the scripts' critics against the closed form ({opts.seeds} seeds, mean ± sd over them)")
    default_size = 2 * fw_args.measurement_size  # |S|: measurement-size pool states and as many rollout states
    settings = []
    for label, problem in PROBLEMS.items():
        sizes = sorted({default_size, *opts.sizes}) if problem["swept"] else [default_size]
        settings += [(label, n, False) for n in sizes]
        if problem["swept"]:
            settings += [(label, n, True) for n in sorted({default_size, min(opts.sizes)})]
    chol = measurement_set(fw, fw_args, 0)[1].prior_chol
    w = {}
    for label, n, euclidean in settings:
        factor = chol if PROBLEMS[label]["gp"] else None
        truth = closed_forms(PROBLEMS[label], n, factor)
        runs = [
            w_estimates(fw, fw_args, PROBLEMS[label], n, out_dims, opts.iterations, s, euclidean, factor)
            for s in range(opts.seeds)
        ]
        key = f"{label} | |S|={n}" + (" | Euclidean inputs" if euclidean else "")
        row = w[key] = summarise_w(runs, truth)
        print(
            f"  {key}: closed form {truth['scripts']:.4f} (per-state 1-D {truth['per_state']:.4f}, Euclidean "
            f"{truth['euclidean']:.3f}); first step {row['first_step'][0]:.4f}; iteration 1 "
            + "; iteration {} ".format(opts.iterations).join(
                f"W {row['mean_' + at][0]:.4f} ± {row['mean_' + at][1]:.4f} (per step sd {row['per_step_sd_' + at][0]:.4f}, "
                f"E[max(W,0)^2] {row['clamped_square_' + at][0]:.4f}, on {LARGE} draws {row['large_sample_' + at][0]:.4f})"
                for at in ("first_iteration", "last_iteration")
            )
        )
    result["b_w_estimates"] = w
    result["a_sqrt_s_scaling"] = {
        key.split(" | ", 1)[1]: dict(w=row["mean_first_iteration"], w_euclidean_closed_form=row["closed_form"]["euclidean"])
        for key, row in w.items()
        if key.startswith("mean shift 0.5") and "Euclidean" not in key
    }
    print(
        "  the one per-state shift 0.5, iteration 1: "
        + "; ".join(
            f"{k}: W {v['w'][0]:.3f} (Euclidean W1 {v['w_euclidean_closed_form']:.2f})"
            for k, v in result["a_sqrt_s_scaling"].items()
        )
    )

    print("\n(c) SSGE's score against the exact score of N(0, Sigma) (fbnn_kl_ppo.py's ssge_score, mean of the seeds)")
    sizes = measurement_sizes(fb, fb_args, opts.size_draws)
    print(
        f"  |S| quantiles of the geometric draw: {sizes['quantiles']}, mean {sizes['mean']:.1f}, capped {sizes['capped_share']:.4f}"
    )
    states = fw.random_policy_states(fw_args, fb_args.num_steps, 12_345).double()
    covariances = {
        f"GP prior (jitter {fb_args.gp_jitter:g})": fb_args.gp_jitter,
        "GP prior, white noise 0.01": 1e-2,
        "GP prior, white noise 0.1": 1e-1,
        "identity": None,
    }
    ssge = {}
    for label, jitter in covariances.items():
        for q, n in list(sizes["quantiles"].items()) + [("cap", sizes["largest"])]:
            runs = [score_accuracy(fb, fb_args, states, n, jitter, seed) for seed in range(opts.seeds)]
            row = ssge[f"{label} | |S|={n} (quantile {q})"] = {k: mean_sd([r[k] for r in runs]) for k in runs[0]}
            print(
                f"  {label:28s} |S|={n:3d} (q {q:>4s}): cosine {row['cosine'][0]:.3f} ± {row['cosine'][1]:.3f}, "
                f"norm ratio {row['norm_ratio'][0]:.3f}, relative error {row['relative_error'][0]:.3f}, "
                f"eigenpairs {row['eigenpairs_kept'][0]:.0f}"
            )
    result["c_measurement_sizes"] = sizes
    result["c_ssge"] = ssge
    result["cpu_seconds"] = round(time.process_time() - start, 1)
    os.makedirs(os.path.dirname(os.path.abspath(opts.output)), exist_ok=True)
    with open(opts.output + ".tmp", "w") as f:
        json.dump(result, f, indent=1)
        f.write("\n")
    os.replace(opts.output + ".tmp", opts.output)
    print(f"\n{result['cpu_seconds']} CPU seconds; written to {opts.output}")


if __name__ == "__main__":
    main()
