"""The run machinery of this project's scripts, kept once: none of it is part of any algorithm.

As CleanRL keeps `cleanrl_utils` beside its single-file algorithms, each script here holds its whole
algorithm and imports from this package only what acts around it:

- `flags`: the machinery of the two PPO bases (`--base paper|cleanrl`; their values are each script's
  Args and PRESETS) and the flag checks.
- `envs`: the paper's observation noise and env variants, the wrapper that refuses a NaN observation,
  and the observation normaliser a model carries.
- `checkpoints`: env and RNG state, checkpoints and model files, written whole or not at all.
- `runs`: a run's folder, log and lock, `--resume` and `--load-model`, signals and the stop line,
  episode and update logging, evaluation at the end, and the command line.
- `diagnostics`: what the updates do to a Bayesian actor's posterior (sigma, the functions' spread, each
  term's pull on q), logged by the four Bayesian scripts.
- `fastpath`: the rollout's written-out torch calls (the same numbers, without per-call dispatch).
- `kernels`: faster equivalents of the ops the update spends its time in (tanh, by `tanh.c` built at
  first use with the system's C compiler, a narrow layer's product, log-softmax over a few actions;
  each the plain op to float32 rounding), and the allocator setting `start_run` makes.

It imports nothing from the scripts: a script hands it what it needs (its name, its Args, its agent).
"""
