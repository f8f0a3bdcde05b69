"""Whether a BNN script's posterior learns: mean sigma, the std of log sigma across weights and the
function spread at the start, middle and end of each run, and the return, mean and sample std over
the seeds of a `benchmark/learning.py` result file.

    python benchmark/inspect_runs/posterior.py benchmark/results/bnn_kl_ppo_CartPole-v1_post100k_kl.json
    python benchmark/inspect_runs/posterior.py benchmark/results/*_post100k*.json --markdown

The return is the mean of the last 20 training episodes before each of the three points; each
term's actor gradient norm (`grad_norm/*`) is averaged over the run's second half.
"""

import argparse
import json
import os

import numpy as np

from benchmark.runner import ROOT
from benchmark.scalars import read_scalars

TAGS = {"sigma": "charts/mean_weight_sigma", "log_sigma_std": "charts/log_sigma_std", "spread": "charts/function_spread"}


def run_figures(run_dir: str, root: str) -> dict:
    """Each tag at the first, middle and last update, and the return before each of those steps."""
    scalars = read_scalars(os.path.join(root, run_dir))
    tags = list(scalars)
    episodes = scalars["charts/episodic_return"]
    updates = [s for s, _ in scalars["losses/policy_loss"]]
    points = [updates[0], updates[len(updates) // 2], updates[-1]]
    figures = {"step": points}
    for name, tag in TAGS.items():
        if tag in tags:
            by_step = dict(scalars[tag])
            figures[name] = [by_step[p] for p in points]
    figures["return"] = [float(np.mean([r for s, r in episodes if s <= p][-20:] or [np.nan])) for p in points]
    figures["max_spread"] = max(v for _, v in scalars[TAGS["spread"]]) if TAGS["spread"] in tags else None
    # each term's pull on the actor over the run's second half: whether it acts, and how hard
    figures["grad_norms"] = {
        t.split("/")[1]: float(np.mean([v for _, v in scalars[t]][len(scalars[t]) // 2 :]))
        for t in tags
        if t.startswith("grad_norm/")
    }
    return figures


def summary(path: str, root: str) -> dict:
    with open(path) as f:
        result = json.load(f)
    runs = [run_figures(run["run_dir"], root) for run in result["seeds"].values()]
    out = {
        "file": os.path.relpath(path, root),
        "script": result["script"],
        "env_id": result["env_id"],
        "extra": " ".join(result["extra"]),
        "seeds": len(runs),
        "step": runs[0]["step"],
    }
    for name in [*TAGS, "return"]:
        if name in runs[0]:
            values = np.array([r[name] for r in runs])  # [seeds, 3]
            out[name] = (values.mean(0).tolist(), values.std(0, ddof=1).tolist() if len(runs) > 1 else [0.0] * 3)
    if runs[0]["max_spread"] is not None:
        out["max_spread"] = float(np.mean([r["max_spread"] for r in runs]))
    out["grad_norms"] = {k: float(np.mean([r["grad_norms"][k] for r in runs])) for k in runs[0]["grad_norms"]}
    return out


def line(s: dict, markdown: bool) -> str:
    def triple(name):
        if name not in s:
            return "n/a"
        mean, std = s[name]
        return " → ".join(f"{m:.3g}" for m in mean) + f" (± {std[-1]:.2g} at the end)"

    cells = [
        f"{s['script']} {s['extra']}".strip(),
        s["env_id"],
        str(s["seeds"]),
        triple("sigma"),
        triple("log_sigma_std"),
        triple("spread"),
        f"{s['max_spread']:.3g}" if "max_spread" in s else "n/a",
        triple("return"),
        ", ".join(f"{k} {v:.2g}" for k, v in s["grad_norms"].items()) or "n/a",
    ]
    return "| " + " | ".join(cells) + " |" if markdown else "  ".join(cells)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("results", nargs="+", help="result files of benchmark/learning.py")
    parser.add_argument("--markdown", action="store_true", help="print a markdown table")
    parser.add_argument("--root", default=ROOT, help="the checkout whose runs/ the result files name")
    parser.add_argument("--json", help="also write the figures to this file (runs/ is not committed; this is)")
    opts = parser.parse_args()
    if opts.markdown:
        print(
            "| run | env | seeds | mean σ (start → middle → end) | std of log σ | function spread | largest spread "
            "| return (last 20 episodes) | actor gradient norm per term, second half |"
        )
        print("|---|---|---|---|---|---|---|---|---|")
    summaries = [summary(path, opts.root) for path in opts.results]
    for s in summaries:
        print(line(s, opts.markdown))
    if opts.json:
        with open(opts.json, "w") as f:
            json.dump(summaries, f, indent=2)


if __name__ == "__main__":
    main()
