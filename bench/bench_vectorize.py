"""Vectorisation time per frame (median, p95), per stage, at 0.15 m and 0.3 m.

Frames are the synthetic layouts (evaluation.synthetic) with "perfect" and noisy head
outputs, plus noisy outputs of six frames of the simulator's worlds when available. Run on one core:
``OMP_NUM_THREADS=1 python bench/bench_vectorize.py``.
Writes bench/results/vectorize.json. Measures only; asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import platform
import time
from pathlib import Path

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _results import write_results  # noqa: E402  (bench/_results.py: this folder is on the path)

from superfusion.evaluation.synthetic import LAYOUTS, noisy_outputs, perfect_outputs  # noqa: E402
from superfusion.postprocess.vectorize import vectorize  # noqa: E402
from superfusion.runtime.grid import BEVGrid  # noqa: E402


def sim_maps() -> dict[str, list]:
    """GT elements of a few frames of the simulator's worlds (denser than the synthetic
    layouts: 8-21 elements), or {} when the simulator's API is not there."""
    try:
        import json
        import tempfile

        from superfusion.datasets.map_expansion import MapExpansion
        from superfusion.datasets.sim.map import MapBuilder
        from superfusion.datasets.sim.world import generate_world
        from superfusion.runtime.geometry import make_transform, yaw_to_quat
    except ImportError:
        return {}
    out = {}
    try:
        with tempfile.TemporaryDirectory() as tmp:
            for seed in (0, 1):
                world = generate_world(seed, 400.0)
                mb = MapBuilder("singapore-onenorth")
                mb.add_world(world)
                path = Path(tmp) / f"sim{seed}.json"
                path.write_text(json.dumps(mb.to_json()))
                exp = MapExpansion(path)
                for t in (0.0, 6.0, 12.0):
                    x, y, yaw = world.ego_pose(t)
                    pose = make_transform(yaw_to_quat(yaw), [x + world.origin[0], y + world.origin[1], 0.0])
                    out[f"sim{seed}_t{t:g}"] = exp.elements_in_patch(pose)
    except Exception as e:  # the simulator is another component: measure without it
        print(f"(simulator maps skipped: {e})")
        return {}
    return out


def bench(resolution: float, repeats: int, sims: dict) -> dict:
    grid = BEVGrid(resolution)
    frames = []
    for name, make in LAYOUTS.items():
        els = make()
        frames.append((f"{name}/perfect", perfect_outputs(els, grid)))
        frames.append((f"{name}/noisy", noisy_outputs(els, grid, seed=1)))
    for name, els in sims.items():
        frames.append((f"{name}/noisy", noisy_outputs(els, grid, seed=1)))
    per_frame, stages, counts = {}, {}, {}
    all_ms, all_cpu = [], []
    for name, (sem, emb, d) in frames:
        vectorize(sem, emb, d, grid)  # warm up
        ms, cpu = [], []
        for _ in range(repeats):
            t, c = time.perf_counter(), time.process_time()
            pred = vectorize(sem, emb, d, grid)
            ms.append((time.perf_counter() - t) * 1e3)
            cpu.append((time.process_time() - c) * 1e3)
            for k, v in pred.timings_ms.items():
                stages.setdefault(k, []).append(v)
        per_frame[name] = {"median_ms": float(np.median(ms)), "p95_ms": float(np.percentile(ms, 95)),
                           "min_ms": float(np.min(ms)), "cpu_median_ms": float(np.median(cpu))}
        counts[name] = len(pred.elements)
        all_ms += ms
        all_cpu += cpu
    return {
        "grid": f"{grid.W}x{grid.H} at {resolution} m",
        "median_ms": float(np.median(all_ms)),
        "p95_ms": float(np.percentile(all_ms, 95)),
        "min_ms": float(np.min(all_ms)),
        # each frame's fastest run is the one least disturbed by other processes: their
        # median estimates the time on a quiet core
        "median_of_frame_min_ms": float(np.median([v["min_ms"] for v in per_frame.values()])),
        "cpu_median_ms": float(np.median(all_cpu)),
        "cpu_p95_ms": float(np.percentile(all_cpu, 95)),
        "typical_frame": per_frame.get("busy/noisy"),
        "sim_frames": ({"median_ms": float(np.median([v["median_ms"] for k, v in per_frame.items() if k.startswith("sim")])),
                        "min_ms": float(np.min([v["min_ms"] for k, v in per_frame.items() if k.startswith("sim")]))}
                       if sims else None),
        "per_frame": per_frame,
        "stage_median_ms": {k: float(np.median(v)) for k, v in stages.items()},
        "elements": counts,
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=30)
    ap.add_argument("--out", default=str(Path(__file__).parent / "results" / "vectorize.json"))
    args = ap.parse_args()
    cv2.setNumThreads(1)
    sims = sim_maps()
    load_before = os.getloadavg()
    res = {
        "0.15": bench(0.15, args.repeats, sims),
        "0.3": bench(0.3, args.repeats, sims),
    }
    res["machine"] = {"cpu": platform.processor() or platform.machine(), "cores": os.cpu_count(),
                      "python": platform.python_version(), "threads": 1,
                      "load_avg_before": load_before, "load_avg_after": os.getloadavg(),
                      "note": "wall times include waiting for a shared CPU; cpu_* is this process's CPU time"}
    write_results(args.out, res, indent=2)
    for r in ("0.15", "0.3"):
        b = res[r]
        t = b["typical_frame"]
        print(f"{b['grid']}: median {b['median_ms']:.2f} ms, p95 {b['p95_ms']:.2f} ms, min {b['min_ms']:.2f} ms, "
              f"median of per-frame minima {b['median_of_frame_min_ms']:.2f} ms, "
              f"CPU median {b['cpu_median_ms']:.2f} ms; typical (busy/noisy) median {t['median_ms']:.2f} ms "
              f"p95 {t['p95_ms']:.2f} ms; simulator frames {b['sim_frames']}; "
              f"stages {({k: round(v, 2) for k, v in b['stage_median_ms'].items()})}")
    print(f"load average before/after: {res['machine']['load_avg_before']} / {res['machine']['load_avg_after']}")


if __name__ == "__main__":
    main()
