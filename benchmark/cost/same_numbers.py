"""Bit for bit: does this checkout compute exactly what another checkout computes, on this machine?

    python benchmark/cost/same_numbers.py --before ../before            # every script x env x base of the test
    python benchmark/cost/same_numbers.py --before ../before --cases ppo fwvpo_ppo
    python benchmark/cost/same_numbers.py --before ../before --rows 2048   # one iteration of 2,048 rows

Each case of tests/test_same_numbers.py (a few tiny iterations of one script on one env under one base,
with the flags that test gives) is trained once with each checkout's scripts, in a process of its own,
and every final weight tensor, every logged scalar series (SPS and the wall-clock-dependent ones left
out), the files each run writes, the contents of its JSON files and what its model file holds beside
the weights (the args it was trained with) are compared exactly. A refactor must leave all of them
identical. The test's cases train on 128 rows an update; `--rows N` trains each on one iteration of N rows
instead (one env, N steps), so that what acts only on an update's whole batch, as `kernels.bmm64`'s chunked
sums of a weight's gradient over more than 128 rows, acts too.
tests/test_same_numbers.py compares against recorded values to a tolerance, since another CPU rounds
in another order; here both sides run on one machine, so nothing short of equality passes.
"""

import argparse
import glob
import hashlib
import io
import json
import os
import runpy
import subprocess
import sys
import tempfile
from contextlib import chdir, redirect_stdout

from benchmark.runner import ROOT, load_script
from benchmark.scalars import read_scalars

# Scalars that measure the machine, not the algorithm.
CLOCK_TAGS = ("charts/SPS",)


def case_settings() -> dict:
    """The cases and flags of this checkout's tests/test_same_numbers.py, the same for both sides: the
    test's file run for its values (the test owns them; no module of the package imports a test)."""
    return runpy.run_path(os.path.join(ROOT, "tests", "test_same_numbers.py"))


def fingerprint(root: str, case: str, rows: int = 0) -> dict:
    """Hashes of one case's final weights and logged scalars, trained with the scripts of `root` (on one
    iteration of `rows` rows, if given)."""
    import torch

    t = case_settings()
    script, env_id, base = case.split()
    module = load_script(os.path.join(root, f"{script}.py"))
    own = {"ppo": {}, "bnn_kl_ppo": t["BNN_TINY"], "fbnn_kl_ppo": t["FBNN_TINY"]}.get(script, t["FWVPO_TINY"])
    flags = dict(t["TINY"], **own, **(t["CLEANRL_TINY"] if base == "cleanrl" else {}))
    if rows:
        flags.update(num_envs=1, num_steps=rows, total_timesteps=rows)
    with tempfile.TemporaryDirectory() as tmp, chdir(tmp), redirect_stdout(io.StringIO()):
        module.main(module.Args(env_id=env_id, base=base, exp_name="same", **flags))
        (model,) = glob.glob(f"runs/*/{script}.model")
        run_dir = os.path.dirname(model)
        saved = torch.load(model, weights_only=True)
        weights = saved["model"]
        scalars = {tag: pairs for tag, pairs in read_scalars(run_dir).items() if tag not in CLOCK_TAGS}
        files = sorted(os.path.relpath(p, run_dir) for p in glob.glob(os.path.join(run_dir, "**"), recursive=True))
        # what a run writes as JSON (its args, its evaluation), read back: the same values, in any key order
        written = {name: json.load(open(os.path.join(run_dir, name))) for name in files if name.endswith(".json")}
        written["model file"] = {k: v for k, v in saved.items() if k != "model"}  # its args, steps, script
    files = [f for f in files if not f.startswith("events.out")]
    digest = {name: hashlib.sha256(w.cpu().contiguous().numpy().tobytes()).hexdigest() for name, w in weights.items()}
    return dict(weights=digest, scalars=scalars, files=files, json=written)


def run_case(root: str, case: str, rows: int) -> dict:
    out = subprocess.run(
        [sys.executable, __file__, "--fingerprint", root, case, "--rows", str(rows)],
        capture_output=True,
        text=True,
        env=dict(os.environ, OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1")),
    )
    if out.returncode != 0:
        raise SystemExit(f"error: {case} failed in {root}:\n{out.stderr[-2000:]}")
    return json.loads(out.stdout.splitlines()[-1])


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--before", help="the other checkout's root")
    parser.add_argument("--cases", nargs="+", default=None, help="only these scripts (by name without .py)")
    parser.add_argument("--rows", type=int, default=0, help="one iteration of this many rows (default: the test's flags)")
    parser.add_argument("--fingerprint", nargs=2, metavar=("ROOT", "CASE"), help=argparse.SUPPRESS)
    opts = parser.parse_args()
    if opts.rows < 0:
        raise SystemExit("error: --rows must not be negative")
    if opts.fingerprint:
        print(json.dumps(fingerprint(*opts.fingerprint, opts.rows)))
        return
    if opts.before is None or not os.path.isdir(opts.before):
        raise SystemExit("error: give --before DIR, a checkout of the code to compare with")
    cases = [f"{s} {e} {b}" for s, e, b in case_settings()["CASES"] if opts.cases is None or s in opts.cases]
    differing = []
    for case in cases:
        before, after = run_case(os.path.abspath(opts.before), case, opts.rows), run_case(ROOT, case, opts.rows)
        what = [k for k in ("weights", "scalars", "files", "json") if before[k] != after[k]]
        print(f"{case:40s} {'identical' if not what else 'DIFFERENT: ' + ', '.join(what)}", flush=True)
        if what:
            differing.append(case)
    print(f"{len(cases) - len(differing)} of {len(cases)} cases identical bit for bit")
    if differing:
        raise SystemExit(1)


if __name__ == "__main__":
    main()
