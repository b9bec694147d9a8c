"""Do this machine's cores scale? The same compute-bound kernel alone, twice side by side
(two processes, one thread each) and once on two threads.

    python bench/bench_cores.py [--seconds 4] [--json bench/results/cores.json]

Why: 2 intra-op threads of the inference backends gain far less than 2x here
(bench/README.md). If two single-threaded processes side by side each keep their solo
speed, the two cores are real and the shortfall is the runtime's; if each slows down, the
two virtual CPUs share one physical core's vector units (hyper-threads of one core under
the hypervisor) or the host takes the cycles, and no runtime can scale on them.

Kernels: an fp32 matrix product (numpy's OpenBLAS, AVX-512 FMA) and a bf16 one (torch,
oneDNN on AMX when the CPU has it; skipped without torch). Each runs for ``--seconds``
and reports GFLOP/s; the ratios are what matter (the machine may be shared).
"""
from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import sys
import time

from _results import write_results  # bench/_results.py (this folder is on the path)

N = 1024  # matrix side: 2.1 GFLOP per product, inside the L2 + L3 of one core's share


def _kernel(kind: str, seconds: float, threads: int, start: float | None = None) -> float:
    """GFLOP/s of ``kind`` ("fp32" numpy, "bf16" torch) on ``threads`` threads for ``seconds``."""
    if kind == "fp32":
        import numpy as np
        from threadpoolctl import threadpool_limits

        rng = np.random.default_rng(0)
        a, b = rng.standard_normal((N, N), np.float32), rng.standard_normal((N, N), np.float32)
        ctx = threadpool_limits(limits=threads, user_api="blas")

        def step():
            return a @ b
    else:
        import torch

        torch.set_num_threads(threads)
        a = torch.randn(N, N, dtype=torch.bfloat16)
        b = torch.randn(N, N, dtype=torch.bfloat16)
        import contextlib

        ctx = contextlib.nullcontext()

        def step():
            return a @ b
    with ctx:
        t0 = time.perf_counter()
        while time.perf_counter() - t0 < 1.0:  # warm-up: kernel selection, page faults, clocks
            step()
        if start is not None:  # side-by-side runs start together
            time.sleep(max(0.0, start - time.time()))
        n, t0 = 0, time.perf_counter()
        while time.perf_counter() - t0 < seconds:
            step()
            n += 1
        dt = time.perf_counter() - t0
    return 2 * N ** 3 * n / dt / 1e9


def _worker(args):
    return _kernel(*args)


def measure(kind: str, seconds: float) -> dict:
    solo = _kernel(kind, seconds, 1)
    ctx = mp.get_context("spawn")
    with ctx.Pool(2) as pool:
        start = time.time() + 3.0  # both processes imported and warmed up by then
        pair = pool.map(_worker, [(kind, seconds, 1, start)] * 2)
    two_threads = _kernel(kind, seconds, 2)
    return {"solo_1_thread_gflops": solo, "side_by_side_2_processes_gflops": pair,
            "one_process_2_threads_gflops": two_threads,
            "per_process_speed_side_by_side_vs_solo": min(pair) / solo,
            "two_processes_total_vs_solo": sum(pair) / solo,
            "two_threads_vs_one": two_threads / solo}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=4.0)
    ap.add_argument("--json", default="bench/results/cores.json")
    args = ap.parse_args()
    out: dict = {"cpus": os.cpu_count(), "loadavg_start": os.getloadavg(), "matrix": N, "kernels": {}}
    kinds = ["fp32"]
    try:
        import torch  # noqa: F401

        kinds.append("bf16")
    except ImportError:
        print("torch not installed: bf16 skipped", file=sys.stderr)
    for kind in kinds:
        r = measure(kind, args.seconds)
        out["kernels"][kind] = r
        print(f"{kind}: solo {r['solo_1_thread_gflops']:.0f} GFLOP/s; two processes side by side "
              f"{' + '.join(f'{g:.0f}' for g in r['side_by_side_2_processes_gflops'])} "
              f"(each at {100 * r['per_process_speed_side_by_side_vs_solo']:.0f} % of solo, together "
              f"x{r['two_processes_total_vs_solo']:.2f}); one process on 2 threads "
              f"{r['one_process_2_threads_gflops']:.0f} (x{r['two_threads_vs_one']:.2f})")
    write_results(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
