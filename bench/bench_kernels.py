"""Preprocessing with and without the compiled kernels (runtime/kernels.py, numba), side by
side on the same frames.

    python bench/bench_kernels.py --model M --dataroot D [--frames 20 --rounds 3]
        [--json bench/results/kernels.json]

Per frame, interleaved (the order of the two paths alternating round by round), CPU time
of one thread: the sparse depth image, the frustum index, pillarisation, and the whole
``Engine.prepare`` (decode excluded; the frustum cache cleared first, as a moving car's
camera pose differs every frame). Both paths give the same arrays (tests/test_preprocess.py);
this measures only their cost. Also the one-off cost of the kernels in a new process:
importing numba and compiling (cold cache) or loading them (warm cache).
"""
from __future__ import annotations

import argparse
import os
import platform
import subprocess
import sys
import time

import numpy as np
from _results import write_results  # bench/_results.py (this folder is on the path)

_FIRST_CALL = """
import time
t0 = time.perf_counter()
from superfusion.runtime.engine import warm_kernels
warm_kernels()
print(time.perf_counter() - t0)
"""


def first_call_s(cold: bool) -> float:
    """Seconds for a new process to have every kernel ready (compiling them when ``cold``:
    the cache is pointed at an empty folder)."""
    import tempfile

    env = dict(os.environ)
    env.pop("SUPERFUSION_KERNELS", None)
    with tempfile.TemporaryDirectory() as d:
        if cold:
            env["NUMBA_CACHE_DIR"] = d
        out = subprocess.run([sys.executable, "-c", _FIRST_CALL], env=env, capture_output=True, text=True,
                             check=True).stdout
    return float(out.split()[-1])


def _cpu_model() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            return next((ln.split(":", 1)[1].strip() for ln in f if ln.startswith("model name")), platform.machine())
    except OSError:
        return platform.machine()


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--model", required=True)
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--frames", type=int, default=20)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default=os.path.join(os.path.dirname(__file__), "results", "kernels.json"))
    args = ap.parse_args()

    import cv2

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime import kernels
    from superfusion.runtime.engine import Engine, warm_kernels
    from superfusion.runtime.frustum import frustum_index
    from superfusion.runtime.pillars import pillarize
    from superfusion.runtime.preprocess import network_image, one_thread_numpy_blas, points_in_ego, sparse_depth_image

    if not kernels.available():
        print("numba is not installed (pip install '.[fast]') or SUPERFUSION_KERNELS=numpy is set", file=sys.stderr)
        return 2
    one_thread_numpy_blas()
    cv2.setNumThreads(1)
    load_before = os.getloadavg()
    eng = Engine(args.model, threads=1)
    cfg = eng.config
    reader = NuScenesReader(args.dataroot, args.version)
    frames = [reader.frame(t, sweeps=eng.sweeps) for t in reader.sample_tokens()[:args.frames]]
    warm_kernels()
    ms: dict[tuple[str, str], list[float]] = {}
    for r in range(args.rounds):
        for f in frames:
            for path in (("compiled", "numpy") if r % 2 == 0 else ("numpy", "compiled")):
                if path == "numpy":
                    os.environ[kernels.ENV] = "numpy"
                else:
                    os.environ.pop(kernels.ENV, None)
                image, K = network_image(f.image, f.calibration.intrinsics, cfg.image_size, cfg.image_crop)
                pts, T = points_in_ego(f), f.calibration.cam_to_ego
                steps = (("sparse_depth", lambda: sparse_depth_image(pts, K, T, cfg.image_size)),
                         ("frustum_index", lambda: frustum_index(K, T, cfg)),
                         ("pillarize", lambda: pillarize(pts, cfg)))
                for name, fn in steps:
                    t0 = time.thread_time()
                    fn()
                    ms.setdefault((name, path), []).append((time.thread_time() - t0) * 1e3)
                eng.frustums = type(eng.frustums)(cfg)
                t0 = time.thread_time()
                eng.prepare(f)
                ms.setdefault(("prepare", path), []).append((time.thread_time() - t0) * 1e3)
    os.environ.pop(kernels.ENV, None)
    rows = {}
    print("| step | numpy ms | compiled ms | x |\n|---|---:|---:|---:|")
    for name in ("sparse_depth", "frustum_index", "pillarize", "prepare"):
        a, b = float(np.median(ms[(name, "numpy")])), float(np.median(ms[(name, "compiled")]))
        rows[name] = {"numpy_ms": a, "compiled_ms": b, "speedup": a / b}
        print(f"| {name} | {a:.2f} | {b:.2f} | x{a / b:.2f} |")
    cold, warm = first_call_s(True), first_call_s(False)
    print(f"a new process: kernels ready after {cold:.1f} s (cold cache, compiling) / {warm:.1f} s (cached)")
    import numba

    write_results(args.json, {
        "model": args.model, "dataroot": args.dataroot, "frames": len(frames), "rounds": args.rounds,
        "points_per_frame_median": float(np.median([len(f.points) for f in frames])),
        "cpu_ms_median": rows, "first_call_s": {"cold_cache": cold, "warm_cache": warm},
        "timed": "CPU time of one thread (time.thread_time), per frame, the two paths interleaved",
        "numba": numba.__version__, "numpy": np.__version__, "python": platform.python_version(),
        "cpu": _cpu_model(), "loadavg_start": load_before,
    })
    return 0


if __name__ == "__main__":
    sys.exit(main())
