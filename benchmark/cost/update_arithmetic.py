"""A script's update against the arithmetic it has to do: trains a few iterations, times the update
(every pass over the batch: the loss, its backward, the optimiser's step, and under `--ratio mixture`
the per-update log-probabilities of q_old), and compares it with the time its matrix products alone take at this
machine's measured speed. The products and their shapes are those the update ran (torch's profiler, one
iteration: every product inside its phases, the regulariser's too); each is then replayed alone on fresh tensors
of its shapes, so the figure is what this CPU needs for the update's floating-point work, with nothing around it.

This machine's speed drifts by 2x within minutes, so update and products are measured in pairs: after each
timed iteration's update its products are replayed at once, call for call, and the ratio is each pair's, the
median reported with the range.

    python benchmark/cost/update_arithmetic.py --script bnn_kl_ppo.py --env-id CartPole-v1
    python benchmark/cost/update_arithmetic.py --script ppo.py --env-id Hopper-v4 -- --base cleanrl
    python benchmark/cost/update_arithmetic.py --script bnn_kl_ppo.py --env-id CartPole-v1 --compile

`--compile` runs the script's loss (`ppo_loss`) under `torch.compile`, from a cold compile cache, and
reports the wall time its first call and first backward pass take over the others' median (the
compile, whose C++ builds run in worker processes) apart from the update's.

Times are the main thread's CPU seconds at one torch thread, as the scripts run. Training flags for
the script go after `--`.
"""

import argparse
import bisect
import collections
import os
import statistics
import sys
import tempfile
import time
import warnings

import torch

from benchmark.runner import ROOT, load_script, script_args, split_at_dashes

MATMULS = ("aten::mm", "aten::bmm", "aten::addmm", "aten::baddbmm")
# kernels.bmm64's products (a C function the profiler does not see: counted by a wrapper), each as
# (a's shape, b's shape, with a bias, a given transposed).
BMM64 = "kernels.bmm64"
# The update's phases, module-level functions of the scripts (those a script has), and torch's own.
UPDATE = ("mixture_log_prob", "ppo_loss", "functional_regulariser")
PHASE = "update phase"  # the profiler's mark around each


def flops(name, shapes):
    """Floating-point operations of one product: 2 m k n per matrix (a multiply and an add)."""
    if name == BMM64:  # a [n, m, k] by b [n, k, 64]
        (n, m, k), _, _, _ = shapes
        return 2 * n * m * k * 64
    shapes = [s for s in shapes if s]  # baddbmm's and addmm's beta and alpha are scalars
    a, b = (shapes[0], shapes[1]) if name in ("aten::mm", "aten::bmm") else (shapes[1], shapes[2])
    batch = a[0] if len(a) == 3 else 1
    return 2 * batch * a[-2] * a[-1] * b[-1]


def replay_tensors(name, shapes):
    """Fresh tensors of one product's shapes, the arguments of its op (BMM64's: bias or None, a, b)."""
    if name == BMM64:
        (n, m, k), b_shape, with_bias, transposed = shapes
        a = torch.randn(n, k, m).mT if transposed else torch.randn(n, m, k)
        return [torch.randn(n, 1, 64) if with_bias else None, a, torch.randn(b_shape)]
    return [torch.randn(s) for s in shapes if len(s)]


def replay_seconds(calls, bmm64):
    """CPU seconds of each product of `calls` ({(name, shapes): count}) replayed alone, as many times as the update
    made it, on fresh tensors of its shapes, by the library that ran it (`bmm64`: the kernel, for BMM64's)."""
    seconds = {}
    for (name, shapes), n in calls.items():
        op = bmm64 if name == BMM64 else getattr(torch, name.split("::")[1])
        tensors = replay_tensors(name, shapes)
        op(*tensors)
        t = time.thread_time()
        for _ in range(n):
            op(*tensors)
        seconds[(name, shapes)] = time.thread_time() - t
    return seconds


def wrap_phases(module, wrap):
    """Puts `wrap(name, fn)` in place of each phase of the update: UPDATE's functions of the script (those it has),
    `Tensor.backward` ("backward") and `Adam.step` ("optimizer"). Returns a function that puts torch's two back."""
    for name in UPDATE:
        if hasattr(module, name):
            setattr(module, name, wrap(name, getattr(module, name)))
    backward, step = torch.Tensor.backward, torch.optim.Adam.step
    torch.Tensor.backward, torch.optim.Adam.step = wrap("backward", backward), wrap("optimizer", step)

    def restore():
        torch.Tensor.backward, torch.optim.Adam.step = backward, step

    return restore


def main():
    # gymnasium warns at every make of an older env version; the scripts say it once, plainly
    warnings.filterwarnings("ignore", message=".*is out of date.*", category=DeprecationWarning)
    argv = sys.argv[1:]
    argv, extra = split_at_dashes(argv)
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--script", default="bnn_kl_ppo.py")
    parser.add_argument("--env-id", default="CartPole-v1")
    parser.add_argument(
        "--iterations", type=int, default=3, help="iterations timed, each a pair with its products (one more is profiled)"
    )
    parser.add_argument("--compile", action="store_true", help="the loss under torch.compile, its compile time apart")
    opts = parser.parse_args(argv)
    if opts.iterations <= 0:
        raise SystemExit("error: --iterations must be positive")
    if not os.path.isfile(os.path.join(ROOT, opts.script)):
        raise SystemExit(f"error: no script {opts.script}")
    torch.set_num_threads(1)
    os.chdir(tempfile.mkdtemp())  # the runs' logs go to a scratch folder
    module = load_script(os.path.join(ROOT, opts.script))
    flags = ["--env-id", opts.env_id, "--eval-episodes", "0", "--checkpoint-every", "0", *extra]
    args = module.resolve_args(script_args(module, flags))
    batch = args.num_steps * args.num_envs

    # 1. The products one update runs: every product made inside its phases (the loss, the regulariser, the
    # backward passes, the optimiser's steps), whatever its rows, and nothing of the rollout's.
    calls, others = collections.Counter(), collections.Counter()
    kernels = getattr(module, "kernels", None)  # ppo.py has none: MKL takes all its products
    bmm64 = kernels.bmm64 if kernels else None
    inside = 0  # the update's phases now running

    def counted_bmm64(bias, a, b):
        if inside:
            transposed = a.stride(-2) == 1 and a.stride(-1) != 1
            calls[(BMM64, (tuple(a.shape), tuple(b.shape), bias is not None, transposed))] += 1
        return bmm64(bias, a, b)

    def marked(name, fn):
        def wrapper(*a, **k):
            nonlocal inside
            inside += 1
            try:
                if inside > 1:
                    return fn(*a, **k)
                with torch.profiler.record_function(PHASE):
                    return fn(*a, **k)
            finally:
                inside -= 1

        return wrapper

    restore = wrap_phases(module, marked)
    if kernels:
        kernels.bmm64 = counted_bmm64
    with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU], record_shapes=True) as prof:
        module.main(script_args(module, [*flags, "--total-timesteps", str(batch)]))
    if kernels:
        kernels.bmm64 = bmm64
    restore()
    events = prof.events()
    phases = sorted((e.time_range.start, e.time_range.end) for e in events if e.name == PHASE)
    starts = [start for start, _ in phases]
    for event in events:
        i = bisect.bisect_right(starts, event.time_range.start) - 1
        if event.name == PHASE or i < 0 or event.time_range.start > phases[i][1]:
            continue
        if event.name in MATMULS:
            calls[(event.name, tuple(tuple(s) for s in event.input_shapes))] += 1
        else:  # self time under the profiler, which adds its own cost to every call: a ranking
            others[event.name] += event.self_cpu_time_total / 1e6

    # 2. Each iteration's update, its phases timed as benchmark/cost/phase_times.py times them, and right after
    # it (at the next iteration's advantages, or the run's end) its products replayed alone: one pair.
    module = load_script(os.path.join(ROOT, opts.script))
    durations, walls = collections.defaultdict(list), collections.defaultdict(list)
    running = 0
    pairs = []  # (each phase's seconds, each product's seconds) per iteration
    marks = collections.Counter()  # each phase's calls up to the last pair's end

    def close_pair():
        phases = {name: sum(d[marks[name] :]) for name, d in durations.items()}
        marks.update({name: len(d) - marks[name] for name, d in durations.items()})
        pairs.append((phases, replay_seconds(calls, bmm64)))

    def timed(name, fn):
        def wrapper(*a, **k):
            nonlocal running
            if running:
                return fn(*a, **k)
            running += 1
            t, wall = time.thread_time(), time.perf_counter()
            try:
                return fn(*a, **k)
            finally:
                durations[name].append(time.thread_time() - t)
                walls[name].append(time.perf_counter() - wall)
                running -= 1

        return wrapper

    def pair_ending(fn):
        def wrapper(*a, **k):
            if durations:  # an update has run since the last pair
                close_pair()
            return fn(*a, **k)

        return wrapper

    if opts.compile:
        from torch._functorch import config as functorch_config
        from torch._inductor import config as inductor_config

        inductor_config.fallback_random = True  # the weight draws from torch's own generator, as in eager
        functorch_config.donated_buffer = False  # the gradient norms' logging differentiates the loss twice
        os.environ["TORCHINDUCTOR_CACHE_DIR"] = tempfile.mkdtemp()  # a cold compile, as a first run has it
        module.ppo_loss = torch.compile(module.ppo_loss)
    restore = wrap_phases(module, timed)
    module.advantages_and_returns = pair_ending(module.advantages_and_returns)
    torch.optim.Adam([torch.zeros(1, requires_grad=True)])  # torch._dynamo's import, start-up
    module.main(script_args(module, [*flags, "--total-timesteps", str(opts.iterations * batch)]))
    restore()
    close_pair()
    compile_s = 0.0
    if opts.compile:  # the first call of each compiles: its time over the others' median is the compile
        for name in ("ppo_loss", "backward"):
            pairs[0][0][name] -= durations[name][0] - statistics.median(durations[name])
            compile_s += walls[name][0] - statistics.median(walls[name])  # its workers' time too

    updates = [sum(phases.values()) for phases, _ in pairs]
    products = [sum(replayed.values()) for _, replayed in pairs]
    ratios = [u / p for u, p in zip(updates, products)]
    print(
        f"\n{opts.script} on {opts.env_id}: an update of {batch} rows, {args.update_epochs} epochs of {args.num_minibatches} minibatches"
    )
    print(
        f"  the update                 {statistics.median(updates):7.3f} s  (median of {len(pairs)}; "
        + ", ".join(f"{name} {statistics.median(p[name] for p, _ in pairs):.3f}" for name in pairs[0][0])
        + ")"
    )
    if opts.compile:
        print(
            f"  compiling the loss         {compile_s:7.3f} s  wall (its first call and backward over their median; not in the update's time)"
        )
    total_flops = sum(n * flops(name, shapes) for (name, shapes), n in calls.items())
    print(
        f"  its matrix products alone  {statistics.median(products):7.3f} s  ({sum(calls.values())} products, {total_flops / 1e9:.1f} GFLOP, "
        f"{total_flops / statistics.median(products) / 1e9:.1f} GFLOP/s)"
    )
    print(
        f"  update / products          {statistics.median(ratios):7.2f}  (each pair: "
        + ", ".join(f"{u:.3f} / {p:.3f} = {r:.2f}" for u, p, r in zip(updates, products, ratios))
        + ")"
    )
    print("  the costliest products (seconds an update, median over the pairs; op, shapes, calls, GFLOP/s):")
    rows = []
    for key, n in calls.items():
        secs = statistics.median(replayed[key] for _, replayed in pairs)
        name, shapes = key
        rows.append((secs, name, shapes, n, n * flops(name, shapes) / secs / 1e9))
    for secs, name, shapes, n, rate in sorted(rows, reverse=True)[:6]:
        print(f"    {secs:6.3f} s  {name:13s} {shapes}  x{n}  {rate:.1f}")
    print("  the costliest other operations (self seconds under the profiler):")
    for name, secs in others.most_common(8):
        print(f"    {secs:6.3f} s  {name}")


if __name__ == "__main__":
    main()
