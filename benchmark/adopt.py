"""Stores the runs of `benchmark/learning.py` summaries as runs of the claims' arms at a budget, in the
layout `benchmark/reproduce.py` reads (benchmark/results/<claim>/<budget>/<base>__<env>__<arm>__seed<n>.json),
so that a long training made once by hand is not made again and enters the report:

    python benchmark/adopt.py benchmark/results/*_paper3m.json benchmark/results/*_Hopper-v4_paper1m.json \\
        benchmark/results/fwvpo_ppo_CartPole-v1_noprior3m.json --budget long --summary-base paper

Each seed of a summary is stored under every claim whose arm runs the same training at that budget:
the same script, env, steps, seed, base and flags. learning.py passes the script `--env-id`,
`--seed`, `--total-timesteps` and the flags after its `--`. Its summary records no base: one given
with `--base` after its `--` is that; else `--summary-base` says which it was, from the record of
how it was made (benchmark/results/README.md: the paper1m and paper3m runs under `--base paper`;
the summaries from before `--base` existed were made under CleanRL's), and a summary with neither
is refused. Flags that only add outputs or choose when a checkpoint is written
(`--save-model`, `--eval-variants`, `--checkpoint-every N`) change nothing the training computes,
so they may differ; the stored result then names the outputs the arm asks for that the run does not
have (`missing_outputs`: a run without `--eval-variants` holds no variants' evaluation). A summary
that matches no arm, or not the `--claim`/`--arm` asked for, is refused (exit 1), as is an
incomplete one. Every episode of the curve is kept, so that a running mean of 100 episodes is one of
episodes. A result already stored from the same source is left as it is.
"""

import argparse
import hashlib
import json
import os
import sys
from dataclasses import replace

from benchmark import RESULTS, ROOT
from benchmark.claims import BUDGETS, CLAIMS
from benchmark.mechanism import of_run_dir
from benchmark.runner import read_finite_json, read_result, runs_of, store

# Flags that leave every number of the training as it is, with the values they take.
NEUTRAL = {"--save-model": 0, "--eval-variants": 0, "--checkpoint-every": 1}


def training(args, base=None):
    """(the training's flags as (flag, value) pairs, sorted, with `base` where they name none; the
    neutral flags)."""
    pairs, neutral, i = [], [], 0
    args = list(args)
    while i < len(args):
        flag = args[i]
        if flag in NEUTRAL:
            n = NEUTRAL[flag]
            neutral.append(flag)
            i += 1 + n
            continue
        value = args[i + 1] if i + 1 < len(args) and not args[i + 1].startswith("--") else None
        pairs.append((flag, value))
        i += 1 if value is None else 2
    if base is not None and not any(flag == "--base" for flag, _ in pairs):
        pairs.append(("--base", base))
    return sorted(pairs), neutral


def summary_args(summary, seed):
    """The script's arguments as learning.py ran it (its --exp-name aside)."""
    return [
        "--env-id",
        summary["env_id"],
        "--seed",
        str(seed),
        "--total-timesteps",
        str(summary["total_timesteps"]),
        *summary["extra"],
    ]


def matches(summary, budget, base, claim=None, arm=None):
    """Every (run, seed) of the claims' arms at `budget` that runs what a seed of the summary ran."""
    found = []
    for c in CLAIMS.values():
        if c.runs_from or (claim and c.name != claim):
            continue
        for r in runs_of(c, budget, ["paper", "cleanrl"]):
            if arm and r.arm != arm:
                continue
            if r.script != summary["script"] or r.env_id != summary["env_id"] or str(r.seed) not in summary["seeds"]:
                continue
            if training(r.args)[0] == training(summary_args(summary, r.seed), base)[0]:
                found.append(r)
    return found


def summary_problem(summary):
    """What keeps a summary's value from being learning.py's (its fields and each seed's curve), or None."""
    if not isinstance(summary, dict):
        return f"a JSON {type(summary).__name__}, not an object"
    kinds = dict(script=str, env_id=str, total_timesteps=int, extra=list, seeds=dict)
    wrong = [k for k, kind in kinds.items() if not isinstance(summary.get(k), kind)]
    if wrong:
        return f"{', '.join(wrong)} missing or not {', '.join(kinds[k].__name__ for k in wrong)}"
    for seed, run in summary["seeds"].items():
        if not seed.isdigit() or not isinstance(run, dict) or not isinstance(run.get("curve"), list):
            return f"seed {seed!r} holds no curve"
        if not isinstance(run.get("episodes"), int) or not isinstance(run.get("run_dir"), str):
            return f"seed {seed} lacks its episodes or run_dir"
        number = lambda x: isinstance(x, (int, float)) and not isinstance(x, bool)  # noqa: E731
        bad = next((c for c in run["curve"] if not (isinstance(c, list) and len(c) == 2 and all(map(number, c)))), None)
        if bad is not None:
            return f"seed {seed}'s curve holds {json.dumps(bad)[:40]}, not a [step, return] pair"
    return None


def adopt(path, budget, results_dir, summary_base=None, claim=None, arm=None):
    """Stores each seed of the summary at `path` as the runs it matches; returns (the paths written, the
    runs matched). Raises ValueError when it matches none, its base is not known, or it is incomplete."""
    rel = os.path.relpath(os.path.abspath(path), ROOT)
    try:
        summary = read_finite_json(path)
    except ValueError as e:  # cut short, not JSON, or a NaN in it
        raise ValueError(f"{rel}: not a readable summary ({e})")
    problem = summary_problem(summary)
    if problem is not None:
        raise ValueError(f"{rel}: not a learning.py summary ({problem})")
    if summary.get("complete") is False:  # summaries from before the flag are whole
        raise ValueError(f"{rel}: an incomplete summary (learning.py has not finished every seed)")
    base = summary.get("base") or summary_base
    if base is None and "--base" not in summary["extra"]:
        raise ValueError(f"{rel}: its summary records no base; say which with --summary-base")
    found = matches(summary, budget, base, claim, arm)
    if not found:
        wanted = f" of {claim or 'any claim'}'s arm {arm or '(any)'}" if claim or arm else ""
        raise ValueError(
            f"{rel}: {summary['script']} {' '.join(summary_args(summary, '<seed>'))} is no run{wanted} at budget "
            f"{budget.name} (script, env, steps, seed, base and flags must be those the arm runs)"
        )
    for r in found:  # a summary records one training: under one base, whichever --summary-base said
        for other in {"paper", "cleanrl"} - {r.base}:
            there = replace(r, base=other).path(results_dir)
            if os.path.isfile(there) and (read_result(there) or {}).get("source") == rel:
                raise ValueError(
                    f"{rel}: its runs are stored already under base {other} ({os.path.relpath(there, ROOT)}); remove "
                    f"those to store them under base {r.base}"
                )
    tag = os.path.basename(path)[len(f"{summary['script'][:-3]}_{summary['env_id']}_") : -len(".json")]
    seeds = " ".join(sorted(summary["seeds"], key=int))
    written = []
    for r in found:
        run = summary["seeds"][str(r.seed)]
        if len(run["curve"]) != run["episodes"]:
            raise ValueError(f"{rel}: seed {r.seed}'s curve holds {len(run['curve'])} of its {run['episodes']} episodes")
        neutral = training(summary_args(summary, r.seed))[1]
        digest = hashlib.sha1(json.dumps([summary["script"], summary_args(summary, r.seed), r.base, run]).encode()).hexdigest()
        target = r.path(results_dir)
        if os.path.isfile(target):
            with open(target) as f:
                if json.load(f).get("source_sha1") == digest:
                    continue
        extra = f" -- {' '.join(summary['extra'])}" if summary["extra"] else ""
        result = dict(
            spec=r.spec(),
            command=f"python {summary['script']} {' '.join(summary_args(summary, r.seed))} --exp-name "
            f"learn_{summary['script'][:-3]}_{tag}",
            made_by=f"python benchmark/learning.py --script {summary['script']} --env-id {summary['env_id']} "
            f"--total-timesteps {summary['total_timesteps']} --tag {tag} --seeds {seeds}{extra}",
            source=rel,
            source_sha1=digest,
            missing_outputs=sorted({a for a in r.args if a in NEUTRAL} - set(neutral)),
            cwd_relative=True,
            wall_s=None,
            finished=None,
            host=None,
            versions=run.get("versions") or {},
            commit=run.get("commit"),
            run_dir=run["run_dir"],
            curve=run["curve"],
        )
        if run.get("eval"):
            result["eval"] = run["eval"]
        # a summary from before the mechanism was recorded: read from the run folder where it is still here
        mechanism = run.get("mechanism")
        if "mechanism" not in run and os.path.isdir(os.path.join(ROOT, run["run_dir"])):
            mechanism = of_run_dir(os.path.join(ROOT, run["run_dir"]))
        if mechanism:
            result["mechanism"] = mechanism
        written.append(store(result, r, results_dir))
    return written, found


def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("summaries", nargs="+", help="learning.py's JSON summaries")
    parser.add_argument("--budget", choices=sorted(BUDGETS), default="long")
    parser.add_argument("--claim", default=None, help="only this claim's arms (refused if it matches none)")
    parser.add_argument("--arm", default=None, help="only the arm of this label")
    parser.add_argument(
        "--summary-base", choices=["paper", "cleanrl"], default=None, help="the base of summaries that do not record one"
    )
    parser.add_argument("--results-dir", default=RESULTS)
    opts = parser.parse_args(argv)
    refused = 0
    for path in opts.summaries:
        try:
            written, found = adopt(
                path, BUDGETS[opts.budget], os.path.abspath(opts.results_dir), opts.summary_base, opts.claim, opts.arm
            )
        except (ValueError, OSError, KeyError) as e:
            print(f"refused: {e}", file=sys.stderr)
            refused += 1
            continue
        where = sorted({f"{r.claim} {r.arm}" for r in found})
        print(
            f"{path}: {len(found)} runs of {', '.join(where)} at {opts.budget}; {len(written)} written, the others stored already"
        )
    return 1 if refused else 0


if __name__ == "__main__":
    sys.exit(main())
