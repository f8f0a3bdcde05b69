"""The benchmarks, laid out by their jobs (see the README and docs/benchmarks.md for the commands):

- here, reproducing the paper's claims: `claims` (the figures as data), `reproduce` (runs a claim's grid,
  its statistics, figures and the report), `runner` (one run, local or on Ray, and its stored result),
  `stats`, `plots`, `mechanism` (what an arm is, read from its runs), `learning` (a script's seeds by hand)
  and `adopt` (those runs entered into a budget), `tune` and `tuned` (the coefficients' studies and what
  they chose), `direct_search` and `estimator_limits` (what a memoryless policy and the estimators can
  reach), `scalars` (the one reader of a run's logged scalars). These keep the paths REPRODUCTION.md names.
- `cost/`: what a script costs (throughput, phase times, the update's arithmetic, kernels, a change's cost)
  and the checks that a change made for speed leaves the numbers and the learning as they were.
- `inspect_runs/`: reading runs already made (the return at a step, a long curve's course, the posterior).
"""

import os

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))  # the checkout: the scripts, runs/, the reports
RESULTS = os.path.join(ROOT, "benchmark", "results")
