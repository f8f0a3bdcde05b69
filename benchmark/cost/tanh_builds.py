"""fwvpo_utils/tanh.c built for each instruction set this CPU has (plain x86-64 SSE2, AVX2, AVX-512), compared
bit for bit over every float32 there is (all 2^32 bit patterns, NaNs compared as NaN) against the SSE2 build,
and timed on an update's hidden layer, [10, 2000, 64]. `kernels.tanh_flags` picks the widest build torch's
CPU capability allows: this says whether that choice can change a float, and what it buys.

    python benchmark/cost/tanh_builds.py            # ~1 minute
    python benchmark/cost/tanh_builds.py --chunks 4  # the first 4 of the 64 chunks of 2^26 patterns

The times are this machine's at the moment: compare them within one run.
"""

import argparse
import os
import shutil
import statistics
import tempfile
import time

import numpy as np
import torch

from fwvpo_utils import kernels

CHUNK = 1 << 26  # bit patterns compared at a time
WIDER = ["DEFAULT", "AVX2", "AVX512"]  # each capability runs the builds for those before it too


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--chunks", type=int, default=(1 << 32) // CHUNK, help="chunks of 2^26 bit patterns compared")
    opts = parser.parse_args()
    if not 1 <= opts.chunks <= (1 << 32) // CHUNK:
        raise SystemExit(f"error: --chunks must be between 1 and {(1 << 32) // CHUNK}, got {opts.chunks}")
    compiler = shutil.which(os.environ.get("CC") or "cc")
    if compiler is None:
        raise SystemExit("error: no C compiler ($CC, else cc) to build tanh.c with")
    capability = torch.backends.cpu.get_cpu_capability()
    names = WIDER[: WIDER.index(capability) + 1] if capability in WIDER else WIDER[:1]
    base = [f for f in kernels.tanh_flags() if not f.startswith("-m")]
    folder = tempfile.mkdtemp()
    builds = {}
    for name in names:
        path = os.path.join(folder, f"tanh-{name}.so")
        kernels.build_library(kernels.TANH_SOURCE, path, base + kernels.TANH_ISA[name], compiler)
        builds[name] = kernels.load_tanh(path)
    print(f"torch's CPU capability {capability}; kernels.tanh_flags() {' '.join(kernels.tanh_flags())}")

    x = torch.randn(10, 2000, 64) * 2
    y = torch.empty_like(x)
    for name, fn in builds.items():
        times = []
        for _ in range(50):
            start = time.thread_time()
            fn(x.data_ptr(), y.data_ptr(), x.numel())
            times.append(time.thread_time() - start)
        print(f"  {name:8s} [10, 2000, 64]: {1e3 * statistics.median(times):.3f} ms a call (median of 50)")

    ys = {name: np.empty(CHUNK, np.float32) for name in names}
    differing = {name: 0 for name in names[1:]}
    for k in range(opts.chunks):
        inputs = np.arange(k * CHUNK, (k + 1) * CHUNK, dtype=np.uint64).astype(np.uint32).view(np.float32)
        for name, fn in builds.items():
            fn(inputs.ctypes.data, ys[name].ctypes.data, CHUNK)
        reference = ys[names[0]]
        for name in names[1:]:
            both_nan = np.isnan(reference) & np.isnan(ys[name])
            differing[name] += int(((reference.view(np.uint32) != ys[name].view(np.uint32)) & ~both_nan).sum())
    shutil.rmtree(folder)
    compared = opts.chunks * CHUNK
    for name, count in differing.items():
        print(f"  {name} against DEFAULT (SSE2): {count} of {compared:,} float32 inputs give another result")


if __name__ == "__main__":
    main()
