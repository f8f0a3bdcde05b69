"""Reproduce the paper claim by claim: run a claim's grid (skipping runs whose result is stored),
then compute its statistics, draw its figure and regenerate the report.

    python benchmark/reproduce.py fig6 --budget local --jobs 2
    python benchmark/reproduce.py fig5 fig7 --budget local --base both
    python benchmark/reproduce.py fig2 --budget paper --ray auto          # on an existing Ray cluster
    python benchmark/reproduce.py all --budget local --no-run             # the report from what is stored
    python benchmark/reproduce.py fig5 --budget long --jobs 2             # 3M steps: in the background, for days
    python benchmark/reproduce.py --list

Claims (benchmark/claims.py): fig1 fig5 fig2 fig6 fig3 fig7 fig4 fig8 fig9. Budgets, the longest
first: paper, long, local, smoke; each comparison is decided at the longest that holds runs for it,
and below its sentence's horizon reads "not tested at the paper's horizon". Runs made by hand with
benchmark/learning.py enter a budget by benchmark/adopt.py, which checks that each is the run its
arm would make. Results: one small JSON per run under benchmark/results/<claim>/<budget>/; figures next to
them (<base>.png); the report in REPRODUCTION.md (the smoke budget's under runs/reproduce_smoke/,
which git ignores: they test the machinery, not the paper). `--base` is passed to every training script:
`paper` (default), `cleanrl`, or `both` (each run made under each base, reported separately).
A run interrupted (Ctrl-C) leaves no result; the next invocation goes on from its checkpoint
(a Ray task lost with its worker runs again from its start).
"""

import argparse
import json
import math
import os
import signal
import sys
import time
import zlib

import numpy as np

from benchmark import RESULTS, ROOT, runner
from benchmark.claims import BUDGETS, CLAIMS, NOISE, TUNED, core_hours, envs_of
from benchmark.runner import load, runs_of

MIN_SEEDS = 3  # seeds each arm needs before a comparison can hold or fail


def _std(x):
    from benchmark import stats

    v = stats.sample_std(x)
    return "–" if np.isnan(v) else f"{v:.1f}"


def _fmt(est, digits=1):
    p, lo, hi = est
    return f"{p:.{digits}f} [{lo:.{digits}f}, {hi:.{digits}f}]"


def _write_json(path, obj):
    with open(path + ".tmp", "w") as f:
        json.dump(obj, f, indent=0)
    os.replace(path + ".tmp", path)


def _bases(claim, bases):
    return ["none"] if claim.kind == "toy" else bases


# ----------------------------------------------------------------------------- analysis

NOT_TESTED = "not tested at the paper's horizon"
# where the paper states no horizon, the verdict of a budget below the longest that holds the runs
LONGER = "decided at a longer budget"
SEEDS_FIGURE_FROM = 1_000_000  # runs this long also get every seed's running mean drawn
RUNNING_EPISODES = 100


def combine(verdicts):
    """A claim holds when every deciding comparison holds at its horizon and does not hold when one
    does not; one decided only below its horizon leaves it not tested, unless another is inconclusive."""
    if not verdicts:
        return "inconclusive"
    if "does not hold" in verdicts:
        return "does not hold"
    if all(v == "holds" for v in verdicts):
        return "holds"
    if "inconclusive" in verdicts:
        return "inconclusive"
    return NOT_TESTED if NOT_TESTED in verdicts else LONGER


def stat_values(stat, curves, total, budget):
    """(seeds x values) of a statistic of each seed's curve, over the steps a run of `total` steps has
    of its span; None where a seed has no value (no episode in a window, a span past its end)."""
    from benchmark import stats

    if stat.kind in ("final", "auc"):
        end = total if stat.end is None else min(stat.end, total)
        if stat.kind == "final":
            return stats.curve_scores(curves, [total], budget.window)
        return np.nanmean(stats.curve_scores(curves, stats.step_grid(end, budget.grid), budget.window), axis=1)[:, None]
    end = min(stat.end or total, total)
    if stat.kind == "windows":
        rows = [stats.window_means(c, stat.start, end - stat.window + 1, stat.window) for c in curves]
    else:
        rows = [[stats.lowest_run(c, stat.episodes, stat.start, end)] for c in curves]
    if not rows or not rows[0] or any(v is None for row in rows for v in row) or len({len(r) for r in rows}) > 1:
        return None
    return np.array(rows, dtype=float)


def bootstrap_seed(*key) -> int:
    """The seed of one interval's bootstrap, from what it measures alone: an interval does not move
    when arms or comparisons are added beside it."""
    return zlib.crc32(repr(key).encode()) % 2**31


def _paired(x, y):
    """A side with one value per seed set against each value of the other."""
    if x.shape[1] == 1 and y.shape[1] > 1:
        x = np.repeat(x, y.shape[1], axis=1)
    elif y.shape[1] == 1 and x.shape[1] > 1:
        y = np.repeat(y, x.shape[1], axis=1)
    return x, y


def _steps(n):
    return f"{n / 1e6:g}M" if n >= 1_000_000 else f"{n / 1e3:g}k"


def _row(test, where, key, budget_name, total, horizon, stated):
    """A comparison's row of the report, before its text and verdict. stated: whether the paper gives
    its horizon (else it is the longest budget's steps that holds its runs)."""
    return dict(
        says=test.says,
        x=test.x,
        y=test.y,
        env=where,
        decides=test.decides,
        key=key,
        budget=budget_name,
        steps=total,
        horizon=horizon,
        stated=stated,
        at_horizon=total >= horizon,
    )


def _below(row):
    """The verdict of a row whose runs stop before its horizon."""
    return NOT_TESTED if row["stated"] else LONGER


def longest_stored(claim, env, arms, base, results_dir, seen):
    """The steps of the longest budget at which each of `arms` has MIN_SEEDS runs stored on env (else
    the longest at which each has one), for a comparison whose horizon the paper does not state.
    seen: a cache of (budget, arm) -> runs stored, for one analysis."""
    owner = CLAIMS[claim.runs_from] if claim.runs_from else claim
    counts = []
    for b in BUDGETS.values():
        if env not in envs_of(claim, b):
            continue
        for arm in arms:
            if (b.name, arm) not in seen:
                runs = [r for r in runs_of(claim, b, [base]) if r.env_id == env and r.arm == arm]
                seen[(b.name, arm)] = sum(load(r, results_dir) is not None for r in runs)
        counts.append((min(seen[(b.name, arm)] for arm in arms), b.steps_for(owner.name, env)))
    return next((steps for n, steps in counts if n >= MIN_SEEDS), None) or next(steps for n, steps in counts if n)


def analyse(claim, budget, base, results_dir, figure_path):
    """Statistics, verdict and figure of one claim at one budget and base, from stored results;
    None when nothing is stored."""
    from benchmark import mechanism, plots, stats

    runs = runs_of(claim, budget, [base])
    loaded = [(r, load(r, results_dir)) for r in runs]
    have = [(r, res) for r, res in loaded if res is not None]
    if not have:
        return None
    # A figure drawn from exactly these results (names and end times, kept in figures.json) is not drawn again.
    inputs = sorted(f"{r.name}@{res.get('finished') or res.get('source_sha1')}" for r, res in have)
    index_path = os.path.join(os.path.dirname(figure_path), "figures.json")
    index = json.load(open(index_path)) if os.path.isfile(index_path) else {}
    stale = not os.path.isfile(figure_path) or index.get(os.path.basename(figure_path)) != inputs
    if stale:
        index[os.path.basename(figure_path)] = inputs
    out = dict(
        claim=claim,
        budget=budget,
        base=base,
        runs=len(runs),
        stored=len(have),
        rows=[],
        tests=[],
        windows=[],  # per seed of runs of a million steps or more: its 500k windows and lowest running means
        no_variants=[],  # (env, arm, runs, sources, core-hours to retrain) stored without the variants' evaluation
        cells={},  # (env, arm) -> one score per seed, for the results grid
        shared=sorted({f"{r.arm}'s from {res['shared_from']}" for r, res in have if res.get("shared_from")}),
        adopted=sorted({res["source"] for _, res in have if res.get("source")}),
        commits=sorted({res.get("commit") or "not recorded" for _, res in have}),
        versions=sorted(
            {", ".join(f"{k} {v}" for k, v in (res.get("versions") or {}).items() if v) for _, res in have} - {""}
        ),
        figure=figure_path,
        seeds_figure=None,
        arms_are=[],  # (env, arm, its runs' commands, mechanism.arm_row) of each arm whose runs are not another claim's copy
    )
    by = {}
    for r, res in have:
        by.setdefault((r.env_id, r.arm), []).append(res)
    if not claim.runs_from:
        for env in envs_of(claim, budget):
            for arm in claim.arms:
                own = [res for res in by.get((env, arm.label), []) if not res.get("shared_from")]
                if own:
                    commands = frozenset(res["command"] for res in own)
                    out["arms_are"].append((env, arm.label, commands, mechanism.arm_row(own)))
    title = f"{claim.figure} ({claim.name}), budget {budget.name}" + ("" if base == "none" else f", base {base}")

    if claim.kind == "toy":
        held = 0
        results = [res for _, res in have]
        for res in results:
            ends = {(t["loss"], t["start_name"]): tuple(t["nearest_mode"]) for t in res["toy"]}
            ok = ends[("kl", "a")] != ends[("kl", "b")] and ends[("w1", "a")] == ends[("w1", "b")] == (-10.0, 20.0)
            held += ok
            out["rows"].append(
                dict(
                    env="toy",
                    arm=f"seed {res['spec']['seed']}",
                    text=", ".join(
                        f"{t['loss'].upper()} from {t['start_name']} ends at ({t['end'][0]:.2f}, {t['end'][1]:.2f}), "
                        f"nearest mode ({t['nearest_mode'][0]:.0f}, {t['nearest_mode'][1]:.0f})"
                        for t in res["toy"]
                    ),
                )
            )
        n = len(results)
        v = "holds" if held == n else "does not hold" if held == 0 else "inconclusive"
        out["tests"].append(
            dict(
                says="KL ends at two modes from the two starts; W1 at the heavy (-10, 20) mode from both",
                env="toy",
                text=f"holds for {held} of {n} seeds",
                verdict=v,
                decides=True,
                key=(0, 0, 0),
                budget=budget.name,
                seeds=n,
                at_horizon=True,
                steps=None,
                horizon=None,
            )
        )
        if stale:
            plots.toy(figure_path, title, results)
            _write_json(index_path, index)
        out["verdict"] = combine([v])
        return out

    envs = envs_of(claim, budget)
    owner = CLAIMS[claim.runs_from] if claim.runs_from else claim
    scores = {}  # (env, arm) -> {"curves": [...], "variants": (names, matrix)}
    panels, seed_panels = [], []
    for env in envs:
        total = budget.steps_for(owner.name, env)
        grid = stats.step_grid(total, budget.grid)
        env_curves, env_seeds = {}, {}
        for arm in claim.arms:
            results = sorted(by.get((env, arm.label), []), key=lambda res: res["spec"]["seed"])
            if not results:
                continue
            s = scores.setdefault((env, arm.label), {})
            if claim.kind == "curves":
                curves = [res["curve"] for res in results]
                s["curves"] = curves
                env_seeds[arm.label] = curves
                m = stats.curve_scores(curves, grid, budget.window)
                final = m[:, -1]
                seed = bootstrap_seed(claim.name, env, arm.label)
                env_curves[arm.label] = (grid, stats.iqm_mean_over_steps(m, budget.reps, seed)["iqm"])
                est = stats.iqm_mean(final[:, None], budget.reps, seed + 1)
                out["cells"][(env, arm.label)] = final
                out["rows"].append(
                    dict(
                        env=env,
                        arm=arm.label,
                        n=len(results),
                        iqm=_fmt(est["iqm"]),
                        mean=_fmt(est["mean"]),
                        std=_std(final),
                        auc=f"{np.mean(np.nanmean(m, axis=1)):.1f}",
                    )
                )
                if total >= SEEDS_FIGURE_FROM:
                    for res in results:
                        means = windows_of(res["curve"], total)
                        out["windows"].append(dict(env=env, arm=arm.label, seed=res["spec"]["seed"], **means))
            else:
                # Only an evaluation on the variants counts; a run made without --eval-variants has the original alone.
                evals = [e for e in (res.get("eval") for res in results) if e and len(e) > 1]
                if not evals:
                    sources = sorted({res["source"] for res in results if res.get("source")})
                    cost = len(results) * core_hours(arm.script_for(env), env, budget.steps_for(owner.name, env))
                    out["no_variants"].append((env, arm.label, len(results), sources, cost))
                    continue
                names = list(evals[0].keys())
                matrix = np.array([[e[n]["mean"] for n in names] for e in evals])
                s["variants"] = (names, matrix)
                out["cells"][(env, arm.label)] = matrix[:, 1:].mean(1)  # each seed's mean over the paper's variants
                est = stats.iqm_mean_over_steps(matrix, budget.reps, bootstrap_seed(claim.name, env, arm.label))
                env_curves[arm.label] = est["mean"]
                for j, name in enumerate(names):
                    out["rows"].append(
                        dict(
                            env=env,
                            arm=arm.label,
                            n=len(evals),
                            variant=name,
                            mean=_fmt(est["mean"][:, j]),
                            iqm=_fmt(est["iqm"][:, j]),
                            std=_std(matrix[:, j]),
                        )
                    )
        if claim.kind == "curves":
            for panel in claim.panels or [None]:
                arms = panel.arms if panel and panel.arms else tuple(env_curves)
                ptitle = env if not panel or panel.title == env else f"{panel.title} ({env})"
                panels.append((ptitle, {a: env_curves[a] for a in arms if a in env_curves}))
                if total >= SEEDS_FIGURE_FROM:
                    seed_panels.append((f"{ptitle}, every seed", {a: env_seeds[a] for a in arms if a in env_seeds}))
        else:
            names = next((scores[(env, a)]["variants"][0] for a in env_curves), [])
            panels.append((env, names, env_curves))

    seen = {}  # longest_stored's counts of stored runs
    for i, test in enumerate(claim.tests):
        for e, env in enumerate(envs):
            if test.envs is not None and env not in test.envs:
                continue
            sx, sy = scores.get((env, test.x)), scores.get((env, test.y))
            if sx is None or sy is None:
                continue
            total = budget.steps_for(owner.name, env)
            horizon = test.horizon(owner.name, env)
            stated = horizon is not None
            if not stated:
                horizon = longest_stored(claim, env, (test.x, test.y), base, results_dir, seen)
            if test.x_stat.kind == "variants":
                lacking = [a for a, sa in ((test.x, sx), (test.y, sy)) if "variants" not in sa]
                if lacking:
                    # One row per variant the other arm was evaluated on, so that a budget with the evaluations
                    # decides them (decided() ranks rows of no seeds last).
                    names = (sx.get("variants") or sy.get("variants") or ([None, None],))[0]
                    owners = " and ".join(a + "'s" for a in lacking)
                    for j, name in enumerate(names[1:]):
                        row = _row(
                            test, env if name is None else f"{env}, {name}", (i, e, j), budget.name, total, horizon, stated
                        )
                        row.update(
                            text=f"P({test.x} > {test.y}) not computed: {owners} runs of {_steps(total)} steps "
                            "were trained without --eval-variants",
                            verdict="inconclusive" if row["at_horizon"] else _below(row),
                            seeds=0,
                        )
                        out["tests"].append(row)
                    continue
                (names, mx), (_, my) = sx["variants"], sy["variants"]
                # each variant against the same variant of y, or against y's original env (column 0)
                yj = (lambda j: 0) if test.y_stat.kind == "original" else (lambda j: j)  # noqa: E731
                pairs = [(n, mx[:, j : j + 1], my[:, yj(j) : yj(j) + 1]) for j, n in enumerate(names) if j > 0]
            else:
                pairs = [
                    (
                        None,
                        stat_values(test.x_stat, sx["curves"], total, budget),
                        stat_values(test.y_stat, sy["curves"], total, budget),
                    )
                ]
            for j, (variant, x, y) in enumerate(pairs):
                where = env if variant is None else f"{env}, {variant}"
                row = _row(test, where, (i, e, j), budget.name, total, horizon, stated)
                if x is None or y is None:
                    row.update(
                        text=f"{test.describe()}: no value in runs of {_steps(total)} steps",
                        verdict="inconclusive" if row["at_horizon"] else _below(row),
                        seeds=0,
                    )
                    out["tests"].append(row)
                    continue
                x, y = _paired(x, y)
                seed = bootstrap_seed(claim.name, where, test.x, test.y, test.kind, test.x_stat, test.y_stat)
                p = stats.probability_of_improvement(x, y, budget.reps, seed)
                p_above, p_below, labellings = stats.permutation_test(x, y)
                v = stats.verdict(test.kind, p[1], p[2], p_above, p_below)
                if min(len(x), len(y)) < MIN_SEEDS:
                    v = "inconclusive"  # a bootstrap over one or two seeds decides nothing
                same = test.x_stat == test.y_stat
                on = (
                    f"P({test.x} > {test.y}) on {test.x_stat.describe() if variant is None else 'eval'}"
                    if same
                    else f"P({test.x} on {test.x_stat.describe()} > {test.y} on {test.y_stat.describe()})"
                )
                above = int((x.mean(1) > np.mean(y)).sum())
                count = (
                    f"{above} of {len(x)} seeds of {test.x} above {test.y}'s mean"
                    if test.x != test.y
                    else f"{above} of {len(x)} seeds' {test.x_stat.describe()} above the mean of their {test.y_stat.describe()}"
                )
                row.update(
                    text=f"{on} = {_fmt(p, 2)} ({test.kind}), {len(x)} against {len(y)} seeds; exact permutation "
                    f"p = {p_above:.2g} for above, {p_below:.2g} for below (the least {len(x)} against {len(y)} seeds "
                    f"can give: {1 / labellings:.2g}); {count}",
                    verdict=v if row["at_horizon"] else _below(row),
                    seeds=min(len(x), len(y)),
                )
                out["tests"].append(row)
    if stale:
        (plots.curves if claim.kind == "curves" else plots.variants)(figure_path, title, panels)
    if seed_panels:
        out["seeds_figure"] = figure_path[: -len(".png")] + "_seeds.png"
        name = os.path.basename(out["seeds_figure"])
        if not os.path.isfile(out["seeds_figure"]) or index.get(name) != inputs:
            plots.seeds(
                out["seeds_figure"],
                f"{title}: every seed's running mean of {RUNNING_EPISODES} episodes",
                seed_panels,
                RUNNING_EPISODES,
            )
            index[name] = inputs
            stale = True
    if stale:
        _write_json(index_path, index)
    out["verdict"] = combine([t["verdict"] for t in out["tests"] if t["decides"]])
    return out


def windows_of(curve, total, window=500_000):
    """A long run's course: the mean of each window from `window` on, the lowest running mean of
    RUNNING_EPISODES episodes in the first 1M (from `window` on) and after 2M."""
    from benchmark import stats

    return dict(
        means=stats.window_means(curve, window, total - window + 1, window),
        early_lowest=stats.lowest_run(curve, RUNNING_EPISODES, window, 1_000_000),
        late_lowest=stats.lowest_run(curve, RUNNING_EPISODES, 2_000_000) if total > 2_000_000 else None,
    )


def decided(analyses):
    """(claim, base) -> each comparison at the longest budget that holds runs for it: MIN_SEEDS seeds
    of both arms there, else the longest with any."""
    order = list(BUDGETS)  # longest first
    found = {}
    for a in analyses:
        for t in a["tests"]:
            found.setdefault((a["claim"].name, a["base"]), {}).setdefault(t["key"], []).append(t)
    out = {}
    for group, tests in found.items():
        chosen = []
        for key in sorted(tests):
            ranked = sorted(tests[key], key=lambda t: order.index(t["budget"]))
            chosen.append(next((t for t in ranked if t["seeds"] >= MIN_SEEDS), ranked[0]))
        out[group] = chosen
    return out


# ----------------------------------------------------------------------------- report

# The results grid: per condition, the claim of each env family that holds its scores.
GRID = (("clean", ("fig5", "fig2")), ("noise", ("fig6", "fig3")), ("variants", ("fig7", "fig4")))
GRID_ARMS = ("PPO", "BNN-PPO", "BNN-KL-PPO", "BNN-W-PPO", "fBNN-KL-PPO", "FWVPO")
GRID_SAYS = {
    "clean": "functional BNNs above parametric ones, FWVPO slightly above fBNN-KL-PPO (Figures 5, 2)",
    "noise": "FWVPO above PPO (Figures 6, 3)",
    "variants": "FWVPO above PPO on every variant (Figures 7, 4)",
}
GRID_START, GRID_END = "<!-- results grid: generated by benchmark/reproduce.py -->", "<!-- end of results grid -->"


def grid(analyses, budget, base):
    """Markdown lines of one compact grid, algorithm x env x condition, for a budget and base; [] if empty."""
    found = {a["claim"].name: a for a in analyses if a["budget"].name == budget and a["base"] == base}
    columns = []  # (env, condition, analysis)
    for env in (*CLAIMS["fig6"].envs, *CLAIMS["fig2"].envs):  # classic control, then MuJoCo
        for condition, names in GRID:
            a = next((found[n] for n in names if n in found and any(e == env for e, _ in found[n]["cells"])), None)
            if a is not None:
                columns.append((env, condition, a))
    if not columns:
        return []
    lines = [
        "| algorithm | " + " | ".join(f"{env} {condition}" for env, condition, _ in columns) + " |",
        "|---|" + "---|" * len(columns),
    ]
    for arm in (label for a in GRID_ARMS for label in (a, a + TUNED)):
        cells = []
        for env, _, a in columns:
            x = a["cells"].get((env, arm))
            cells.append("" if x is None else f"{np.mean(x):.0f} ± {_std(x)} ({len(x)})")
        if any(cells):
            lines.append(f"| {arm} | " + " | ".join(cells) + " |")
    lines.append("| *the paper* | " + " | ".join(GRID_SAYS[condition] for _, condition, _ in columns) + " |")
    lines.append("| *verdict* | " + " | ".join(f"{a['claim'].name}: {a['verdict']}" for _, _, a in columns) + " |")
    return [
        f"Budget `{budget}`, base `{base}`: mean ± sample std over seeds (their number). clean and noise: the "
        "mean return of the last training episodes at the end (`--paper-obs-noise` for noise); variants: each "
        "seed's evaluation averaged over the paper's variants of its env, from the clean runs' models. The "
        "verdict is its claim's at this budget (all its deciding comparisons, REPRODUCTION.md).",
        "",
        *lines,
    ]


def grids(analyses):
    out = []
    for budget in [b for b in BUDGETS if any(a["budget"].name == b for a in analyses)]:
        for base in ("paper", "cleanrl"):
            g = grid(analyses, budget, base)
            if g:
                out += [*g, ""]
    return out


def update_readme(readme_path, analyses):
    """Writes the results grid between the README's markers, if it has them."""
    if not os.path.isfile(readme_path):
        return
    with open(readme_path) as f:
        text = f.read()
    if GRID_START not in text or GRID_END not in text:
        return
    head, rest = text.split(GRID_START, 1)
    _, tail = rest.split(GRID_END, 1)
    body = "\n".join(grids(analyses)) or "No results stored yet."
    with open(readme_path + ".tmp", "w") as f:
        f.write(f"{head}{GRID_START}\n{body}\n{GRID_END}{tail}")
    os.replace(readme_path + ".tmp", readme_path)


def _horizon_note(t):
    if t["steps"] is None:
        return ""
    if not t["stated"]:
        here = "" if t["at_horizon"] else f"; runs here of {_steps(t['steps'])} steps"
        return f" (horizon not stated by the paper; decided at {_steps(t['horizon'])}, the longest budget stored{here})"
    if t["at_horizon"]:
        return ""
    return f" (runs of {_steps(t['steps'])} steps; its horizon {_steps(t['horizon'])})"


def _counts(verdicts):
    return (
        ", ".join(
            f"{verdicts.count(v)} {v}"
            for v in ("holds", "does not hold", "inconclusive", NOT_TESTED, LONGER)
            if verdicts.count(v)
        )
        or "none computed yet"
    )


def verdict_table(analyses, chosen):
    """One row per claim and base: its verdict from each comparison at the longest budget holding its
    runs, then its verdict at each budget, the longest first."""
    budgets = [b for b in BUDGETS if any(a["budget"].name == b for a in analyses)]
    at = {(a["claim"].name, a["base"], a["budget"].name): a for a in analyses}
    lines = [
        "| claim | figure | base | verdict | its deciding comparisons decided at | arms they rest on | "
        + " | ".join(f"at `{b}`" for b in budgets)
        + " |",
        "|---|---|---|---|---|---|" + "---|" * len(budgets),
    ]
    for c in CLAIMS.values():
        for base in _bases(c, ["paper", "cleanrl"]):
            if (c.name, base) not in chosen:
                continue
            dec = [t for t in chosen[(c.name, base)] if t["decides"]]
            where = (
                ", ".join(f"{n} at `{b}`" for b in budgets if (n := sum(t["budget"] == b for t in dec))) or "none computed yet"
            )
            below = sum(not t["at_horizon"] for t in dec)
            cells = []
            for b in budgets:
                a = at.get((c.name, base, b))
                if a is None:
                    cells.append("not run")
                    continue
                verdicts = [t["verdict"] for t in a["tests"] if t["decides"]]
                cells.append(f"**{a['verdict']}** ({_counts(verdicts)}; {a['stored']}/{a['runs']} runs)")
            lines.append(
                f"| {c.name} | {c.figure} | {base} | **{combine([t['verdict'] for t in dec])}** | {where}"
                + (f"; {below} below its horizon" if below else "")
                + f" | {rests_on(c, dec)} | "
                + " | ".join(cells)
                + " |"
            )
    return lines


def rests_on(claim, rows):
    """Which variant of its arms a claim's deciding comparisons (rows) set against each other."""
    from benchmark.claims import family, tuning_env

    if claim.kind == "toy":
        return "–"
    tunable = {a.label[: -len(TUNED)] for a in claim.arms if a.label.endswith(TUNED)}
    names = {n for t in rows for n in (t.get("x"), t.get("y"))}
    said = []
    if any(n.endswith(TUNED) for n in names):
        said.append(f'tuned at {_steps(BUDGETS["local"].steps[family(tuning_env(claim))])} ("… (tuned)")')
    if names & tunable:
        said.append("default values (the tuned ones reported)")
    if not said:
        said.append("default values" + ("" if tunable else " (no study tunes them)"))
    if "PPO" in names:
        said.append("PPO not tuned")
    return "; ".join(said)


def comparisons_table(chosen):
    lines = [
        "| claim | the paper says | where | decided at | statistic | verdict |",
        "|---|---|---|---|---|---|",
    ]
    for (name, base), tests in chosen.items():
        for t in tests:
            steps = "" if t["steps"] is None else f" ({_steps(t['steps'])} steps)"
            lines.append(
                f"| {name}{'' if base in ('none', 'paper') else f' ({base})'} | {t['says']} | {t['env']} | "
                f"`{t['budget']}`{steps} | {t['text']} | {t['verdict']}{_horizon_note(t)}"
                f"{'' if t['decides'] else ' (reported only)'} |"
            )
    return lines


def left_table(budget, results_dir):
    """Per claim at a budget (base paper): what is stored, where it came from and what it cost, what is
    left, its cost and its commands."""
    b = BUDGETS[budget]
    lines = [
        f"### Budget `{budget}`: stored and left (base paper)",
        "",
        "| claim | stored | core-hours stored (estimate) | left to run | core-hours left (estimate) | commands |",
        "|---|---|---|---|---|---|",
    ]
    total_left = total_stored = 0.0
    counted = set()

    def cost(r, shown_only):
        """A run's core-hours; 0 for a training counted under an earlier claim (fig8's FWVPO is fig5's,
        made once), unless the row only shows another claim's runs (`runs_from`)."""
        training = (r.script, *runner._training_args(r.args))
        if not shown_only:
            if training in counted:
                return 0.0
            counted.add(training)
        return core_hours(r.script, r.env_id, b.steps_for(r.claim, r.env_id))

    for c in CLAIMS.values():
        runs = runs_of(c, b, _bases(c, ["paper"]))
        stored, left, stored_hours = {}, {}, 0.0
        for r in runs:
            res = load(r, results_dir)
            if res is None:
                left.setdefault(r.arm, []).append(r)
                continue
            if res.get("source"):
                origin = f"from `{res['source']}`"
            elif res.get("shared_from"):
                origin = f"{res['shared_from']}'s"
            else:
                origin = "run here"
            stored_hours += cost(r, bool(c.runs_from))
            if c.runs_from and not (res.get("eval") and len(res["eval"]) > 1):
                origin += ", no variants' evaluation"
            stored.setdefault((r.arm, origin), []).append(r.seed)
        hours = sum(cost(r, bool(c.runs_from)) for rs in left.values() for r in rs)
        owner = f" ({c.runs_from}'s runs)" if c.runs_from else ""
        if not c.runs_from:
            total_left += hours
            total_stored += stored_hours
        envs = sorted({r.env_id for rs in left.values() for r in rs})
        lines.append(
            f"| {c.name}{owner} | "
            + ("; ".join(f"{arm} seeds {', '.join(map(str, s))} ({o})" for (arm, o), s in stored.items()) or "nothing")
            + f" | {stored_hours:.1f}{' (counted under ' + c.runs_from + ')' if c.runs_from and stored_hours else ''} | "
            + (
                "; ".join(f"{arm} {len(rs)} runs" for arm, rs in left.items()) + (f" ({', '.join(envs)})" if envs else "")
                or "nothing"
            )
            + f" | {hours:.1f}{' (counted under ' + c.runs_from + ')' if c.runs_from and hours else ''} | "
            + (
                f"`python benchmark/reproduce.py {c.runs_from or c.name} --budget {budget} --jobs 2`; "
                f"`python benchmark/reproduce.py {c.runs_from or c.name} --budget {budget} --ray auto`"
                if left
                else ""
            )
            + " |"
        )
    lines += [
        "",
        f"About {total_stored:.0f} core-hours stored and {total_left:.0f} left at `{budget}` under base paper (one torch thread a run, a quiet "
        "machine; a loaded one up to twice that; `benchmark/claims.py` CORE_HOURS_PER_MILLION; a training that two "
        "claims hold, stored or left, is counted under the first, and 0 under the other). `--jobs 2` runs two "
        "at a time here; `--ray auto` one CPU a run on a cluster. Each runs only what is not stored, and a stopped run "
        "goes on from its checkpoint.",
    ]
    adopted = sorted(
        {
            res["source"]
            for c in CLAIMS.values()
            for r in runs_of(c, b, ["paper"])
            if (res := load(r, results_dir)) and res.get("source")
        }
    )
    if adopted:
        lines += [
            "",
            f"Runs from `benchmark/learning.py` stored at `{budget}` by `python benchmark/adopt.py`, each checked to be "
            "the command its arm runs (script, env, steps, seed, base, flags; flags that only add outputs aside): "
            + ", ".join(f"`{p}`" for p in adopted)
            + ". Those made without `--save-model --eval-variants` hold no variants' evaluation: the variants claims "
            "that read them (fig7, fig4) have none from them; being stored, they are not run again by `reproduce.py`.",
        ]
    return lines


def windows_table(a):
    if not a["windows"]:
        return []
    starts = len(a["windows"][0]["means"])
    head = [f"{_steps(500_000 * (k + 1))}–{_steps(500_000 * (k + 2))}" for k in range(starts)]
    late = any(w["late_lowest"] is not None for w in a["windows"])
    lines = [
        f"Each seed's course: the mean return of each 500k window (the first, from 0, is the learning), and the lowest "
        f"running mean of {RUNNING_EPISODES} episodes in 500k–1M" + (" and after 2M" if late else "") + ".",
        "",
        "| env | arm | seed | "
        + " | ".join(head)
        + f" | lowest of {RUNNING_EPISODES}, 500k–1M |"
        + (" after 2M |" if late else ""),
        "|---|---|---|" + "---|" * (len(head) + 1 + late),
    ]
    show = lambda v: "–" if v is None else f"{v:.0f}"  # noqa: E731
    for w in a["windows"]:
        lines.append(
            f"| {w['env']} | {w['arm']} | {w['seed']} | "
            + " | ".join(show(m) for m in w["means"])
            + f" | {show(w['early_lowest'])} |"
            + (f" {show(w['late_lowest'])} |" if late else "")
        )
    return ["", *lines]


def tuning_lines(tune_dir=None):
    """Each tuning study the claims read: finished (its choice) or not (the command that makes it)."""
    from benchmark import tune, tuned
    from benchmark.claims import ALL_SIX, TUNED_ARMS, TUNING_ENV, UNTUNED, claims_tuned_by, tune_command

    tune_dir = tune_dir or tuned.TUNE_DIR
    adopted = "".join(
        f" `{a.script[fam]}`'s defaults are neither its {TUNING_ENV[fam]} study's choice nor the values before tuning "
        "(they are values at which σ learns and its terms act there: benchmark/results/README.md); its `default` "
        f"variant passes the values before tuning, `{' '.join(flags)}`."
        for a in ALL_SIX
        for fam, flags in a.untuned
    )
    lines = [
        "## Tuned and default values",
        "",
        "The `tuned` variant of an arm is the best completed trial of its tuning study at the local budget, base paper "
        "(`benchmark/tune.py`: the mean return over the whole run on seeds 101–103, which no verdict uses, over 100k "
        'steps on CartPole-v1 and 300k on Hopper-v4: "tuned at 100k", "tuned at 300k"), once the study holds all '
        "its trials: the CartPole-v1 study for the classic-control claims, the Hopper-v4 one for the MuJoCo claims; "
        f"fig8's ablations are the tuned FWVPO's, {', '.join(UNTUNED)} stays on `default`. A pruned trial was stopped "
        "by the pruner before its last step; a failed one ended in an error or was stopped (and its values run again as "
        "a new trial); only completed trials can be chosen. "
        f"Under base cleanrl the same values are used.{adopted}",
        "",
        "| arm | study | claims | trials completed, pruned, failed | state | tuned values | command |",
        "|---|---|---|---|---|---|---|",
    ]
    for env_id in TUNING_ENV.values():
        for label in TUNED_ARMS:
            users = claims_tuned_by(label, env_id)
            if not users:
                continue
            path = tuned.study_paths(tune_dir, "local", "paper", env_id, tune.tune_arm(label, env_id).slug)[1]
            summary = tuned.read_summary(path)
            flags = tuned.tuned_flags(label, env_id, results_dir=tune_dir)
            trials = "–"
            if summary:
                states = [t["state"] for t in summary["trials"]]
                # Optuna records a trial stopped by a signal as failed; the study runs its values again
                stopped = sum(t["state"] == "fail" and t.get("error") in (None, tune.INTERRUPTED) for t in summary["trials"])
                trials = f"{states.count('complete')}, {states.count('pruned')}, {states.count('fail')}" + (
                    f" ({stopped} of them stopped and run again)" if stopped else ""
                )
            if flags:
                best, default = summary["best"], summary.get("default") or {}
                was = f"{default['score']:.1f}" if default.get("score") is not None else default.get("state", "–")
                state = (
                    f"tuned at {_steps(summary['steps'])}: trial {best['number']}, score {best['score']:.1f} "
                    f"(`default`'s trial {default.get('number', '–')}: {was})"
                )
                values = f"`{' '.join(flags)}`"
            else:
                held = (
                    f"{summary['trials_stored']} of {summary['trials_target']} trials stored" if summary else "no study stored"
                )
                state, values = f"not tuned yet ({held})", "–"
            lines.append(
                f"| {label} | {env_id} | {', '.join(users)} | {trials} | {state} | {values} | `{tune_command(label, env_id)}` |"
            )
    return lines


def learning_commands(claim, arm_label, env, budget, seeds, tag):
    """The benchmark/learning.py command that trains an arm's runs as the claim would (base paper), and the
    benchmark/adopt.py one that stores them."""
    arm = claim.arm(arm_label)
    script = arm.script_for(env)
    flags = " ".join((*(("--base", "paper") if arm.base_flag else ()), *arm.flags_for(env), *claim.flags))
    return (
        f"python benchmark/learning.py --script {script} --env-id {env} --total-timesteps {budget.steps_for(claim.name, env)} "
        f"--tag {tag} --seeds {' '.join(map(str, seeds))} --jobs 2 -- {flags}",
        f"python benchmark/adopt.py benchmark/results/{script[:-3]}_{env}_{tag}.json --budget {budget.name}",
    )


def mechanism_lines(analyses):
    """What keeps FWVPO's late level: fig5's mechanism comparisons at `long`, each with its statistic or,
    where its runs are not stored, the runs left, their cost and commands."""
    from benchmark.claims import EXTRA_TAGS, FIXED_NOISE, LEARNED_SIGMA, LONG_TAGS, MECHANISM, NO_TERMS

    claim, budget, env = CLAIMS["fig5"], BUDGETS["long"], "CartPole-v1"
    a = next((a for a in analyses if a["claim"].name == claim.name and a["budget"] == budget and a["base"] == "paper"), None)
    # the seeds stored of an arm: those with their course (windows), which every run of 3M steps has
    stored = lambda arm: {w["seed"] for w in (a["windows"] if a else ()) if w["env"] == env and w["arm"] == arm}  # noqa: E731
    seeds = budget.seeds_for(claim.name)
    extra = budget.seeds_for(claim.name, next(iter(EXTRA_TAGS)))  # the seeds of PPO and FWVPO here
    many = len(extra)
    lines = [
        f"## The mechanism at {_steps(budget.steps_for(claim.name, env))} (fig5, {env}, budget `{budget.name}`, base paper)",
        "",
        "What keeps FWVPO's level after 2e6 steps where PPO declines: FWVPO's network with its three terms off and "
        f"σ frozen at its initial value ({FIXED_NOISE.label}: `fwvpo_ppo.py {' '.join(FIXED_NOISE.flags)}`), or learnt at "
        f"its default rate ({LEARNED_SIGMA.label}: `fwvpo_ppo.py {' '.join(NO_TERMS)}`), set beside PPO, FWVPO, "
        "fBNN-KL-PPO and BNN-W-PPO, all at their default values (none tuned). Each comparison reads fig5's statistics "
        "after 2e6 steps (each 500k window's mean and the lowest 100-episode running mean over 2M–3M) and is reported "
        "only; each seed's windows are in fig5's section at `long`. "
        f"{' and '.join(EXTRA_TAGS)} have seeds {', '.join(map(str, extra))}"
        f" here, the other arms {', '.join(map(str, seeds))}: the least exact p of {many} seeds against {len(seeds)} is "
        f"1/{math.comb(many + len(seeds), len(seeds))}, of {many} against {many} 1/{math.comb(2 * many, many)}.",
        "",
        "| question | statistic | verdict |",
        "|---|---|---|",
    ]
    left = {}
    for i, t in enumerate(claim.tests):
        if not t.says.startswith(MECHANISM):
            continue
        rows = [r for r in (a["tests"] if a else ()) if r["key"][0] == i]
        for r in rows:
            lines.append(f"| {t.says[len(MECHANISM) :]} | {r['text']} | {r['verdict']} |")
        for arm in (t.x, t.y):
            need = [s for s in budget.seeds_for(claim.name, arm) if s not in stored(arm)]
            if need:
                left.setdefault(arm, need)
        if not rows:
            lacking = [arm for arm in (t.x, t.y) if len(stored(arm)) < MIN_SEEDS]
            lines.append(
                f"| {t.says[len(MECHANISM) :]} | P({t.x} > {t.y}) on {t.x_stat.describe()}: not run yet, "
                f"{' and '.join(lacking)} not stored (left below) | not run yet |"
            )
    # an arm compared under its name whose stored numbers make it something else: said beside the verdicts
    named = {arm for t in claim.tests if t.says.startswith(MECHANISM) for arm in (t.x, t.y)}
    named -= {FIXED_NOISE.label, LEARNED_SIGMA.label, "PPO"}  # the controls are what they are run for; PPO has no posterior
    relabelled = [
        (arm, row["label"]) for e, arm, _, row in (a["arms_are"] if a else ()) if e == env and arm in named and row["label"]
    ]
    if relabelled:
        lines += [
            "",
            'By their stored numbers ("What each arm is"), '
            + "; ".join(f"{arm} here is {label}" for arm, label in relabelled)
            + ": a comparison with it is one with that, not with its regulariser at work.",
        ]
    if left:
        lines += ["", "Left to run for it (3M steps each; `learning.py` goes on from its checkpoints when stopped):", ""]
        for arm, need in left.items():
            # seeds past the budget's first ones ran under a tag of their own
            tag = EXTRA_TAGS[arm] if arm in EXTRA_TAGS and not set(need) & set(seeds) else LONG_TAGS[arm]
            learn, store = learning_commands(claim, arm, env, budget, need, tag)
            hours = len(need) * core_hours(claim.arm(arm).script_for(env), env, budget.steps_for(claim.name, env))
            lines.append(
                f"- {arm}, seeds {', '.join(map(str, need))}: about {hours:.1f} core-hours; `{learn}`, then `{store}`."
            )
    return lines


def _share(v):
    return "∞" if v == float("inf") else _percent(v)


def _percent(v):
    """Two significant digits: a sigma that moved 0.013 % is not 0.0 %; one that moved 119 % is not 1.2e+02 %."""
    return f"{v * 100:.0f}%" if v >= 1 else f"{v * 100:.2g}%"


def arms_table(analyses):
    """Each arm of each claim at each budget (base paper), from its own stored runs: how far σ moved, how
    hard each term pulled, and what that makes it (benchmark/mechanism.py)."""
    from benchmark.mechanism import SHARE_ACTS, SIGMA_MOVED

    lines = [
        "## What each arm is",
        "",
        "From each arm's own stored runs (`benchmark/mechanism.py`; a claim's arm that is another claim's training is "
        "listed once, under the first claim): σ's change, the mean over its Bayesian layers of |σ / σ₀ − 1| at the run's end "
        "(mean over seeds; its spread over layers beside it), and each regulariser term's share of the actor's "
        "gradient, its gradient norm over the surrogate's (the median over the run, the largest over seeds). An arm "
        f"whose σ moved less than {SIGMA_MOVED:.0%} and whose every term's share stayed under {SHARE_ACTS:.0%} is "
        'labelled for what it is; a run stored without these numbers is "not measured".',
        "",
        "| budget | claim | env | arm | seeds measured | σ's change (spread over layers) | terms' share | what it is |",
        "|---|---|---|---|---|---|---|---|",
    ]
    # one row per training: a summary adopted by two claims (fig5's and fig8's FWVPO, whose seeds are fig5's
    # first three) is listed once
    seen = []
    for a in analyses:
        if a["base"] != "paper":
            continue
        for env, arm, commands, row in a["arms_are"]:
            if any(commands <= s for s in seen):
                continue
            seen.append(commands)
            sigma = (
                "–"
                if row["sigma_change"] is None
                else f"{_percent(row['sigma_change'][0])} ({_percent(row['sigma_change'][1])})"
            )
            shares = (
                "–" if row["shares"] is None else ", ".join(f"{k} {_share(v)}" for k, v in row["shares"].items()) or "no term"
            )
            what = row["label"] or ("not measured" if not row["measured"] else "as named")
            lines.append(
                f"| `{a['budget'].name}` | {a['claim'].name} | {env} | {arm} | {row['measured']} of {row['seeds']} | "
                f"{sigma} | {shares} | {what} |"
            )
    return lines


def direct_search_lines(a, results_dir):
    """Beside a noisy claim's envs: the best return of a memoryless policy found by
    benchmark/direct_search.py on the same noisy env, or the command that finds it."""
    from benchmark import direct_search

    claim = a["claim"]
    if not set(NOISE) <= set(claim.flags):
        return []
    envs = [e for e in envs_of(claim, a["budget"]) if any(k[0] == e for k in a["cells"])]
    if not envs:
        return []
    lines = [
        "",
        "What a memoryless policy reaches on the same noisy env: the best return found by a direct search over "
        "linear and one-hidden-layer (8 tanh) policies acting on the one observation they see "
        "(`benchmark/direct_search.py`, a cross-entropy method; the mean of its evaluation episodes, on seeds no "
        "training run uses, ± its standard error). The arms' scores are their last training episodes' mean.",
        "",
    ]
    for env in envs:
        path = direct_search.result_path(env, True, os.path.join(results_dir, "direct_search"))
        arms = ", ".join(
            f"{arm} {np.mean(x):.1f}"
            for (e, arm), x in a["cells"].items()
            if e == env and arm in ("PPO", "FWVPO", "FWVPO" + TUNED)
        )
        if not os.path.isfile(path):
            lines.append(f"- {env}: not searched yet (`python benchmark/direct_search.py {env}`); {arms}.")
            continue
        with open(path) as f:
            r = json.load(f)
        kinds = ", ".join(
            f"{k} {v['eval_mean']:.1f} ± {v['eval_se']:.1f} ({v['parameters']} parameters)" for k, v in r["kinds"].items()
        )
        lines.append(
            f"- {env}: best {r['best']['eval_mean']:.1f} ± {r['best']['eval_se']:.1f} ({r['best']['kind']}) over "
            f"{r['settings']['eval_episodes']} episodes ({kinds}; a random policy {r['random_policy']['mean']:.1f}; "
            f"`{r['command']}`); {arms}."
        )
    return lines


def report(path, analyses, results_dir):
    from benchmark import stats

    here = os.path.dirname(os.path.abspath(path))
    chosen = decided(analyses)
    lines = [
        "# Reproduction, claim by claim",
        "",
        "Generated by `benchmark/reproduce.py` from the results stored under "
        f"`{os.path.relpath(results_dir, here)}`; do not edit by hand. "
        "Scores: the mean return of the last training episodes at the run's end (`final`), averaged "
        "over a grid of fixed steps up to a step (`auc`), each window's mean return, the lowest running mean of "
        "100 episodes in a span, and each variant's evaluation. Intervals: 95 % stratified "
        "bootstrap across seeds (rliable); std: sample std. Beside each interval of P(X > Y), the exact one-sided "
        "permutation test of the same statistic (`benchmark/stats.py` `permutation_test`: every way to label the "
        "seeds X or Y, a tie counting a half), its p for X above Y and for X below. A comparison P(X > Y) holds when "
        f"its interval lies above 0.5 and its p for above is at most {stats.ALPHA}; does not hold when its interval "
        f"lies below 0.5 and its p for below is at most {stats.ALPHA}; `similar` holds when the interval lies within "
        "[0.25, 0.75], `not_less` when it does not go below 0.25; otherwise, or with fewer than 3 seeds an arm, "
        "inconclusive at this budget. 3 seeds against 3 have 20 labellings: no test on them goes below p = 0.05, so "
        "3 seeds cannot exclude chance beyond p = 0.05, and a comparison of 3 against 3 holds only when no other "
        "labelling of its seeds gives a statistic as high (with one value a seed: every seed of one arm above every "
        "seed of the other). An arm set against its own course (PPO's 500k–1M against its "
        "2M–3M) is relabelled as if its two sides were independent seeds. Each comparison "
        'reads its runs up to the step its sentence speaks of (its horizon: Figure 5\'s "after 2e6 steps" 2M–3M, '
        "a convergence rate the first 500k, a final performance the paper's steps); at a budget whose runs stop "
        f"before it, it is {NOT_TESTED}, whatever its interval. Where the paper states no horizon (the total steps "
        "of its MuJoCo figures), a comparison is decided at the longest budget that holds its runs, and says so. "
        "A claim holds when all its deciding comparisons hold, each decided at the longest budget that holds runs "
        "for it.",
        "",
        "Each regularised arm (BNN-PPO for its `--learning-rate-sigma`, BNN-KL-PPO, BNN-W-PPO, fBNN-KL-PPO, FWVPO) "
        "has two variants: `default`, the values set before any tuning (the arm's plain label), and `tuned`, the "
        'choice of its finished tuning study (`benchmark/tune.py`, labelled "… (tuned)": tuned at 100k steps on '
        "CartPole-v1, at 300k on Hopper-v4), shown side by side. Where `tuned` exists the verdicts rest on it and "
        "the comparisons on `default` are reported only, except for what the method does late: fig5 after 2e6 "
        "steps, fig7 and fig8 rest on `default`, and the tuned-at-100k values are reported beside (a study of 100k "
        "steps does not see 2M; σ's change and the terms' share of every arm: \"What each arm is\"). PPO was not "
        "tuned: it runs its base's coefficients. Each study's trials and command: \"Tuned and default values\".",
        "",
    ]
    budgets = [b for b in BUDGETS if any(a["budget"].name == b for a in analyses)]
    for b in budgets:
        lines.append(f"- Budget `{b}`: {BUDGETS[b].note}.")
    lines += ["", *verdict_table(analyses, chosen)]
    for b in budgets:
        done = {(a["claim"].name, a["base"]) for a in analyses if a["budget"].name == b}
        missing = [
            f"{c.name}{'' if base == 'none' else f' under base {base}'} ({len(runs_of(c, BUDGETS[b], [base]))} runs: "
            f"`python benchmark/reproduce.py {c.name} --budget {b}{'' if base in ('none', 'paper') else f' --base {base}'}`)"
            for c in CLAIMS.values()
            for base in _bases(c, ["paper", "cleanrl"] if c.compares_ppo else ["paper"])
            if (c.name, base) not in done
        ]
        if missing:
            lines += ["", f"Not run at budget `{b}`: " + "; ".join(missing) + "."]
    lines += ["", *mechanism_lines(analyses)]
    lines += ["", *tuning_lines()]
    lines += ["", *arms_table(analyses)]
    lines += ["", "## Each comparison where it is decided", "", *comparisons_table(chosen)]
    lines += ["", "## What is stored and what is left"]
    for b in budgets:
        lines += ["", *left_table(b, results_dir)]
    lines += ["", "## The results grid", "", *grids(analyses)]
    for a in analyses:
        c, b = a["claim"], a["budget"]
        base_opt = "" if a["base"] == "none" else f" --base {a['base']}"
        owner = c.runs_from or c.name
        # arms whose seeds at this budget are not the claim's
        more = [
            f"{x.label} {', '.join(map(str, b.seeds_for(owner, x.label)))}"
            for x in c.arms
            if b.seeds_for(owner, x.label) != b.seeds_for(owner)
        ]
        lines += [
            "",
            f"## {c.name}: {c.figure}, budget `{b.name}`" + ("" if a["base"] == "none" else f", base `{a['base']}`"),
            "",
            f"> {c.statement}",
            "",
            *([f"Estimator limits (docs/implementation.md): {c.limits}", ""] if c.limits else []),
            f"Command: `python benchmark/reproduce.py {c.name} --budget {b.name}{base_opt}`"
            + (f" (its runs are {c.runs_from}'s)" if c.runs_from else ""),
            "",
            f"Budget `{b.name}`: seeds {', '.join(map(str, b.seeds_for(owner)))}"
            + (f" ({'; '.join(more)})" if more else "")
            + "; "
            + (
                ""
                if c.kind == "toy"
                else "steps " + ", ".join(f"{e} {b.steps_for(c.runs_from or c.name, e):,}" for e in envs_of(c, b)) + "; "
            )
            + f"{a['stored']} of {a['runs']} runs stored"
            + (f" ({'; '.join(a['shared'])}: the same training, not run twice)" if a["shared"] else "")
            + (f"; from benchmark/learning.py: {', '.join(f'`{p}`' for p in a['adopted'])}" if a["adopted"] else "")
            + ".",
            "",
            f"![{c.name}]({os.path.relpath(a['figure'], here)})",
            "",
        ]
        if a["seeds_figure"]:
            lines += [f"![{c.name}, every seed]({os.path.relpath(a['seeds_figure'], here)})", ""]
        lines += [f"**Verdict at this budget: {a['verdict']}.**", ""]
        if c.kind == "toy":
            lines += [f"- {r['arm']}: {r['text']}" for r in a["rows"]]
        elif c.kind == "curves":
            lines += [
                "| env | arm | seeds | final IQM [95 % CI] | final mean [95 % CI] | sample std | auc over the run (mean) |",
                "|---|---|---|---|---|---|---|",
            ]
            lines += [
                f"| {r['env']} | {r['arm']} | {r['n']} | {r['iqm']} | {r['mean']} | {r['std']} | {r['auc']} |"
                for r in a["rows"]
            ]
            lines += windows_table(a)
            lines += direct_search_lines(a, results_dir)
        else:
            lines += [
                "| env | arm | variant | seeds | mean [95 % CI] | IQM [95 % CI] | sample std |",
                "|---|---|---|---|---|---|---|",
            ]
            lines += [
                f"| {r['env']} | {r['arm']} | {r['variant']} | {r['n']} | {r['mean']} | {r['iqm']} | {r['std']} |"
                for r in a["rows"]
            ]
            if not a["rows"]:
                lines.append("| no run stored with the variants' evaluation | | | | | | |")
            if a["no_variants"]:
                lines += [
                    "",
                    "Stored without the variants' evaluation (trained without `--eval-variants`), so not compared: "
                    + "; ".join(
                        f"{arm} on {env} ({n} runs" + (f", from {', '.join(f'`{p}`' for p in src)}" if src else "") + ")"
                        for env, arm, n, src, _ in a["no_variants"]
                    )
                    + ". Their comparisons need those trainings rerun with `--save-model --eval-variants`, about "
                    + f"{sum(c for *_, c in a['no_variants']):.1f} core-hours.",
                ]
        lines += ["", "| the paper says | where | statistic | verdict |", "|---|---|---|---|"]
        lines += [
            f"| {t['says']} | {t['env']} | {t['text']} | {t['verdict']}{_horizon_note(t)}"
            f"{'' if t['decides'] else ' (reported only)'} |"
            for t in a["tests"]
        ]
        lines += [
            "",
            f"Commits: {', '.join(a['commits'])}. Packages: {'; '.join(a['versions']) or 'not recorded'}.",
        ]
    lines += unreadable_lines(results_dir)
    with open(path + ".tmp", "w") as f:
        f.write("\n".join(lines) + "\n")
    os.replace(path + ".tmp", path)


def _shown(path):
    return os.path.relpath(path, ROOT) if path.startswith(ROOT) else path


def unreadable_results(results_dir) -> dict:
    """Every stored result the report reads that is not one (runner.result_problem), by path: the report
    refuses them, or counts them as runs not made (--unreadable-as-missing) and says so."""
    bad = {}
    for claim in CLAIMS.values():
        for budget in BUDGETS.values():
            for base in _bases(claim, ["paper", "cleanrl"]):
                for r in runs_of(claim, budget, [base]):
                    path = r.path(results_dir)
                    if path not in bad and os.path.isfile(path) and (problem := runner.result_problem(path)):
                        bad[path] = problem
    return bad


def unreadable_lines(results_dir) -> list:
    bad = unreadable_results(results_dir)
    if not bad:
        return []
    return [
        "",
        f"Counted as runs not made (`--unreadable-as-missing`): {len(bad)} stored results that cannot be read: "
        + "; ".join(f"`{os.path.relpath(p, results_dir)}` ({problem})" for p, problem in sorted(bad.items()))
        + ".",
    ]


def analyse_all(results_dir, report_path):
    """Every claim, budget and base with stored results: figures written, report regenerated."""
    analyses = []
    for claim in CLAIMS.values():
        for budget in BUDGETS.values():
            for base in _bases(claim, ["paper", "cleanrl"]):
                fig_dir = os.path.join(results_dir, claim.name, budget.name)
                owner_dir = os.path.join(results_dir, claim.runs_from or claim.name, budget.name)
                if not os.path.isdir(owner_dir):
                    continue
                os.makedirs(fig_dir, exist_ok=True)
                a = analyse(claim, budget, base, results_dir, os.path.join(fig_dir, f"{base}.png"))
                if a is not None:
                    analyses.append(a)
    report(report_path, analyses, results_dir)
    if os.path.abspath(report_path) == os.path.join(ROOT, "REPRODUCTION.md"):
        update_readme(os.path.join(ROOT, "README.md"), analyses)
    return analyses


# ----------------------------------------------------------------------------- the command


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("claims", nargs="*", help="fig1 ... fig9, or all")
    parser.add_argument("--budget", choices=sorted(BUDGETS), default="local")
    parser.add_argument(
        "--base",
        choices=["paper", "cleanrl", "both"],
        default="paper",
        help="the PPO base passed to every training script (both: each run under each)",
    )
    parser.add_argument(
        "--jobs", type=int, default=1, help="runs at a time on this machine (also the CPUs of a --ray local instance)"
    )
    parser.add_argument(
        "--ray",
        metavar="ADDRESS",
        default=None,
        help="each run a Ray task of one CPU: a cluster's address, auto, or local (started here)",
    )
    parser.add_argument(
        "--results-dir",
        default=None,
        help="default benchmark/results; for --budget smoke runs/reproduce_smoke/results, never committed",
    )
    parser.add_argument(
        "--report", default=None, help="default REPRODUCTION.md; for --budget smoke runs/reproduce_smoke/REPRODUCTION.md"
    )
    parser.add_argument("--no-run", action="store_true", help="only the statistics, figures and report")
    parser.add_argument(
        "--unreadable-as-missing",
        action="store_true",
        help="count a stored result that cannot be read or holds a non-finite number as a run not made, the report "
        "naming it (default: the report is not made from such a result)",
    )
    parser.add_argument("--progress-every", type=float, default=30.0, help="seconds between progress lines")
    parser.add_argument("--list", action="store_true", help="the claims and budgets, then exit")
    opts = parser.parse_args(argv)
    if opts.list:
        for c in CLAIMS.values():
            counts = ", ".join(f"{b} {len(runs_of(c, BUDGETS[b], _bases(c, ['paper'])))}" for b in BUDGETS)
            print(
                f"{c.name:5} {c.figure:9} {c.kind:8} {', '.join(c.envs)}: {len(c.arms)} arms; runs per base: {counts}"
                + (f" ({c.runs_from}'s)" if c.runs_from else "")
            )
        for b in BUDGETS.values():
            print(f"budget {b.name}: {b.note}")
        return 0
    if not opts.claims:
        parser.error("name a claim (or all, or --list)")
    names = list(CLAIMS) if opts.claims == ["all"] else opts.claims
    unknown = [n for n in names if n not in CLAIMS]
    if unknown:
        parser.error(f"unknown claim(s) {unknown}; the claims are {', '.join(CLAIMS)}")
    if opts.jobs <= 0:
        parser.error("--jobs must be positive")
    budget = BUDGETS[opts.budget]
    bases = ["paper", "cleanrl"] if opts.base == "both" else [opts.base]
    smoke_dir = os.path.join(ROOT, "runs", "reproduce_smoke")
    if opts.results_dir is None:
        opts.results_dir = os.path.join(smoke_dir, "results") if opts.budget == "smoke" else RESULTS
    if opts.report is None:
        opts.report = os.path.join(smoke_dir if opts.budget == "smoke" else ROOT, "REPRODUCTION.md")
    results_dir = os.path.abspath(opts.results_dir)
    os.makedirs(os.path.dirname(os.path.abspath(opts.report)), exist_ok=True)

    runs = {}
    for n in names:
        for r in runs_of(CLAIMS[n], budget, _bases(CLAIMS[n], bases)):
            runs.setdefault((r.claim, r.name), r)
    reused = 0
    for r in runs.values():
        if load(r, results_dir) is None and (result := runner.shared(r, results_dir)) is not None:
            runner.store(result, r, results_dir)
            reused += 1
    # Seed by seed, so that a stopped invocation leaves every arm with the same seeds done.
    todo = sorted((r for r in runs.values() if load(r, results_dir) is None), key=lambda r: r.seed)
    if reused:
        print(f"{reused} runs are the same training as another claim's stored runs: their results are copied", flush=True)
    for r in todo if not opts.no_run else ():
        if os.path.isfile(r.path(results_dir)) and (problem := runner.result_problem(r.path(results_dir))):
            print(f"{_shown(r.path(results_dir))} is not a readable result ({problem}): its run is made again", flush=True)
    print(
        f"{', '.join(names)} at budget {budget.name}: {len(runs)} runs, {len(runs) - len(todo)} stored, {len(todo)} to run",
        flush=True,
    )
    failures = []
    if todo and not opts.no_run:
        log_dir = os.path.join(ROOT, "runs", "reproduce_logs")
        begin = time.time()
        locks = runner.lock_claims({(r.claim, r.budget) for r in todo}, results_dir)
        # exits as the training scripts do on a signal, 128 + its number
        try:
            with runner.sigterm_as_ctrl_c() as stopped_by:
                if opts.ray:
                    stored, failures = runner.run_ray(todo, results_dir, opts.ray, opts.progress_every, opts.jobs)
                else:
                    stored, failures = runner.run_local(todo, results_dir, opts.jobs, log_dir, opts.progress_every)
        except KeyboardInterrupt:
            print(
                f"stopped by {signal.Signals(stopped_by[0]).name}: the runs that finished are stored; "
                "the others go on from their checkpoints next time",
                flush=True,
            )
            return 128 + stopped_by[0]
        finally:
            for f in locks:
                f.close()
        print(f"ran {stored} runs in {time.time() - begin:.0f} s", flush=True)
    else:
        print("ran 0 runs", flush=True)
    unreadable = unreadable_results(results_dir)
    if unreadable and not opts.unreadable_as_missing:
        for path, problem in unreadable.items():
            print(
                f"error: {_shown(path)} is not a readable result ({problem}); the report and figures are left as they "
                "were: restore or remove it (its run is made again), or give --unreadable-as-missing",
                file=sys.stderr,
            )
        return 1
    for path, problem in unreadable.items():
        print(f"warning: {_shown(path)} is not a readable result ({problem}); counted as missing", file=sys.stderr)
    analyses = analyse_all(results_dir, opts.report)
    for a in analyses:
        if a["claim"].name in names and a["budget"].name == budget.name:
            print(
                f"{a['claim'].name} ({a['budget'].name}, base {a['base']}): {a['verdict']} "
                f"({a['stored']}/{a['runs']} runs); figure {os.path.relpath(a['figure'], ROOT)}"
            )
    print(f"report {os.path.relpath(opts.report, ROOT)}")
    if failures:
        print("failed (no result stored, they run again next time):\n  " + "\n  ".join(failures), file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
