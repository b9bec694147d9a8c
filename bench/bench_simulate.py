"""Time ``simulate`` stage by stage, for each physics version side by side (measure only;
nothing is asserted).

    python bench/bench_simulate.py [--scenes 2] [--samples 10] [--sweeps 10] [--physics 1 2]

Prints, per physics version, the summary (seconds per stage, points per sweep, share of
ground returns beyond 30 m), per-item costs and the 10 scenes x 40 samples time
extrapolated from them (one worker), then the ratio of each version to the first. The
versions run one after the other in one process, on the same scenes and seed.
"""
from __future__ import annotations

import argparse
import json
import tempfile

from superfusion.datasets.sim.simulate import simulate


def run(scenes: int, samples: int, sweeps: int, physics: int) -> dict:
    with tempfile.TemporaryDirectory() as d:
        s = simulate(d, n_scenes=scenes, n_samples=samples, sweeps_per_sample=sweeps, progress=False, physics=physics)
    sec = s["seconds"]
    per = {"lidar_s_per_sweep": sec["lidar"] / s["sweeps"], "camera_s_per_image": sec["camera"] / s["images"],
           "true_depth_s_per_image": sec["true_depth"] / s["images"], "world_s_per_scene": sec["world"] / s["scenes"]}
    other = (sec["total"] - sec["lidar"] - sec["camera"] - sec["true_depth"] - sec["world"]) / s["samples"]
    est = 10 * per["world_s_per_scene"] + 400 * (sweeps * per["lidar_s_per_sweep"] + per["camera_s_per_image"]
                                                 + per["true_depth_s_per_image"] + other)
    return {**s, "physics": physics, "per_item": per, "extrapolated_10x40_s": est}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--sweeps", type=int, default=10)
    ap.add_argument("--physics", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    res = [run(args.scenes, args.samples, args.sweeps, p) for p in args.physics]
    for r in res:
        print(json.dumps(r, indent=1))
    base = res[0]
    print("| physics | lidar s/sweep | camera s/image | true depth s/image | 10x40 s (1 worker) | vs first |")
    print("|---|---:|---:|---:|---:|---:|")
    for r in res:
        p = r["per_item"]
        print(f"| {r['physics']} | {p['lidar_s_per_sweep']:.3f} | {p['camera_s_per_image']:.3f} | "
              f"{p['true_depth_s_per_image']:.3f} | {r['extrapolated_10x40_s']:.0f} | "
              f"x{r['extrapolated_10x40_s'] / base['extrapolated_10x40_s']:.2f} |")


if __name__ == "__main__":
    main()
