"""What an arm is, read from its runs: how far the posterior's sigma moved from its initial value, and
how hard each regulariser term pulled on the actor against the surrogate. A Bayesian arm whose sigma
hardly moves and whose terms hardly act is PPO with fixed weight noise, whatever its name says.

The training scripts log both once per update (their `sigma_change` and `actor_grad_norms`):
`charts/sigma_change` (per Bayesian layer the mean of |sigma / sigma_0 - 1|, averaged over layers),
`charts/sigma_change_spread` (its std over layers) and `grad_share/<term>` (the term's gradient norm on
the actor over the surrogate's). A run logged before those scalars existed is read from what it has:
the shares from its logged `grad_norm/<term>` over `grad_norm/surrogate` (the same quotient), sigma's
change from its saved model or checkpoint (its last step alone); with neither it is not measured.

    python benchmark/mechanism.py runs/CartPole-v1__learn_fwvpo_ppo_ctrl_fixednoise3m__1__*

A stored result made before the numbers were logged gets them from its training run again, once the new run's
episodes are the stored curve's (the same training), with
`python benchmark/mechanism.py --attach benchmark/results/<claim>/<budget>/<run>.json runs/<its run folder>`.
"""

import glob
import math
import os
import sys

import numpy as np

from benchmark.scalars import read_scalars

# Below these an arm's posterior is called fixed and its terms negligible (issue: "moved < 5 %", "share < 5 %").
SIGMA_MOVED = 0.05
SHARE_ACTS = 0.05
POINTS = 200  # samples of a run's course kept in a stored result


def _thin(pairs: list) -> list:
    """At most POINTS of a run's (step, value) pairs, evenly spaced over it, the last always kept."""
    if len(pairs) <= POINTS:
        return pairs
    keep = np.unique(np.linspace(0, len(pairs) - 1, POINTS).round().astype(int))
    return [pairs[i] for i in keep]


def sigma_change_of_state(state: dict, sigma_init: float) -> tuple:
    """The scripts' `sigma_change` from a saved agent's state dict: each Bayesian layer's rhos
    (`*.weight_rho` [in, out] and its `*.bias_rho`) against softplus(rho_0), rho_0 set from
    sigma_init / sqrt(fan-in) as the layer sets it."""
    import torch
    import torch.nn.functional as F

    changes = []
    for key in sorted(k for k in state if k.endswith("weight_rho")):
        rhos = (state[key], state[key[: -len("weight_rho")] + "bias_rho"])
        rho_0 = math.log(math.expm1(sigma_init / math.sqrt(state[key].shape[0])))
        ratios = [F.softplus(rho) / F.softplus(torch.full_like(rho, rho_0)) - 1 for rho in rhos]
        changes.append(torch.cat([r.flatten() for r in ratios]).abs().mean())
    if not changes:
        return None
    changes = torch.stack(changes)
    return changes.mean().item(), changes.std(correction=0).item()


def _saved_state(run_dir: str):
    """(global step, agent state dict, flags) of a run folder's model file, else of its checkpoint, else None."""
    import torch

    for path in sorted(glob.glob(os.path.join(run_dir, "*.model"))):
        saved = torch.load(path, weights_only=True)
        return saved["global_step"], saved["model"], saved["args"]
    if not os.path.isfile(os.path.join(run_dir, "checkpoint.pt")):
        return None
    from fwvpo_utils.checkpoints import load_checkpoint_file  # a checkpoint holds more than tensors: its safe loader

    saved = load_checkpoint_file(os.path.join(run_dir, "checkpoint.pt"))
    return saved["global_step"], saved["agent"], saved["args"]


def of_run_dir(run_dir: str):
    """A run's numbers, {"source", "sigma_change": [[step, mean, spread], ...], "share": {term: [[step, share], ...]}},
    or None for a run with no Bayesian layer or nothing to read them from."""
    scalars = read_scalars(run_dir)
    shares = {tag[len("grad_share/") :]: v for tag, v in scalars.items() if tag.startswith("grad_share/")}
    if "charts/sigma_change" in scalars:
        spread = dict(scalars["charts/sigma_change_spread"])
        sigma = [(step, value, spread[step]) for step, value in scalars["charts/sigma_change"]]
        source = "logged"
    else:
        saved = _saved_state(run_dir)
        change = saved and "sigma_init" in saved[2] and sigma_change_of_state(saved[1], saved[2]["sigma_init"])
        if not change:
            return None
        sigma, source = [(saved[0], *change)], "saved weights at its last step; shares from the logged gradient norms"
        surrogate = dict(scalars.get("grad_norm/surrogate", []))
        for tag, values in scalars.items():
            name = tag[len("grad_norm/") :]
            if tag.startswith("grad_norm/") and name != "surrogate":
                shares[name] = [(s, 0.0 if v == 0 else v / surrogate[s] if surrogate.get(s) else math.inf) for s, v in values]
    return dict(
        source=source,
        sigma_change=[[int(s), float(m), float(sd)] for s, m, sd in _thin(sigma)],
        share={name: [[int(s), float(v)] for s, v in _thin(values)] for name, values in sorted(shares.items())},
    )


def run_summary(mechanism: dict) -> dict:
    """One run's figures: sigma's change at its last sample (mean, spread over layers) and each term's
    median share over the run."""
    last = mechanism["sigma_change"][-1]
    share = {name: float(np.median([v for _, v in values])) for name, values in mechanism["share"].items() if values}
    return dict(sigma_change=(last[1], last[2]), share=share)


def label(sigma_change: float, shares: dict):
    """What an arm is when its name says more: a posterior that moved less than SIGMA_MOVED and terms whose
    median share stayed under SHARE_ACTS is PPO with fixed weight noise; a posterior that moved with such
    terms is a learned posterior without its regularisers; a posterior that hardly moved under terms that act is
    those terms on fixed weight noise; with no term at all (every alpha 0), a learned posterior and no regulariser.
    None: the arm is what it names."""
    acting = any(share >= SHARE_ACTS for share in shares.values())
    if acting:
        return None if sigma_change >= SIGMA_MOVED else "its terms on fixed weight noise (sigma moved < 5 %)"
    if sigma_change < SIGMA_MOVED:
        return "PPO with fixed weight noise"
    return "a learned posterior, its terms negligible" if shares else "a learned posterior, no regulariser"


def arm_row(stored_runs: list) -> dict:
    """An arm's row from its stored runs (benchmark/results/<claim>/<budget>/*.json): sigma's change (the
    mean over measured seeds of each one's last change and spread), each term's share (the largest over
    seeds of each one's median), how many seeds are measured of how many stored, and its label."""
    scripts = {run.get("spec", {}).get("script") if isinstance(run.get("spec"), dict) else None for run in stored_runs}
    measured = [run_summary(run["mechanism"]) for run in stored_runs if run.get("mechanism")]
    row = dict(sigma_change=None, shares=None, measured=len(measured), seeds=len(stored_runs), label=None)
    if scripts == {"ppo.py"}:
        row["label"] = "PPO: no Bayesian layer"
        return row
    if not measured:
        return row
    row["sigma_change"] = (
        float(np.mean([m["sigma_change"][0] for m in measured])),
        float(np.mean([m["sigma_change"][1] for m in measured])),
    )
    names = sorted({name for m in measured for name in m["share"]})
    row["shares"] = {name: max(m["share"].get(name, 0.0) for m in measured) for name in names}
    row["label"] = label(row["sigma_change"][0], row["shares"])
    return row


def attach(stored_path: str, run_dir: str) -> dict:
    """Writes a run folder's numbers into a stored result that lacks them, when the folder holds the same
    training: its episodes equal the stored curve's, step for step and return for return (to the stored 3
    decimals), so the stored run is this one. Refused in one line otherwise."""
    import json

    with open(stored_path) as f:
        stored = json.load(f)
    episodes = [[int(s), round(float(v), 3)] for s, v in read_scalars(run_dir)["charts/episodic_return"]]
    if episodes != stored.get("curve"):
        raise SystemExit(f"error: {run_dir}'s episodes are not {stored_path}'s curve: another training, not attached")
    mechanism = of_run_dir(run_dir)
    if mechanism is None:
        raise SystemExit(f"error: {run_dir} has no numbers to attach (no Bayesian layer, or nothing logged or saved)")
    stored["mechanism"] = dict(mechanism, source=f"{mechanism['source']}; the same training run again, its curve identical")
    with open(stored_path + ".tmp", "w") as f:
        json.dump(stored, f, separators=(",", ":"))
        f.write("\n")
    os.replace(stored_path + ".tmp", stored_path)
    return stored


def main():
    argv = sys.argv[1:]
    if argv[:1] == ["--attach"]:
        if len(argv) != 3:
            raise SystemExit("usage: python benchmark/mechanism.py --attach STORED_RESULT.json RUN_DIR")
        attach(argv[1], argv[2])
        print(f"{argv[1]}: numbers attached from {argv[2]}")
        return
    for run_dir in argv:
        mechanism = of_run_dir(run_dir)
        if mechanism is None:
            print(f"{run_dir}: not measured (no Bayesian layer, or no logged change and no saved weights)")
            continue
        s = run_summary(mechanism)
        shares = ", ".join(f"{name} {v:.3g}" for name, v in s["share"].items()) or "no regulariser term"
        print(
            f"{run_dir}: sigma moved {s['sigma_change'][0]:.3%} (spread over layers {s['sigma_change'][1]:.3%}); "
            f"median share of the surrogate's gradient: {shares} ({mechanism['source']})"
        )


if __name__ == "__main__":
    main()
