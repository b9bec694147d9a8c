"""Time ``simulate`` stage by stage (measure only; nothing is asserted).

    python bench/bench_simulate.py [--scenes 2] [--samples 10] [--sweeps 10]

Prints the summary (seconds per stage, points per sweep, share of ground returns beyond
30 m) and per-item costs, and the 10 scenes x 40 samples time extrapolated from them.
"""
from __future__ import annotations

import argparse
import json
import tempfile

from superfusion.datasets.sim.simulate import simulate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--scenes", type=int, default=2)
    ap.add_argument("--samples", type=int, default=10)
    ap.add_argument("--sweeps", type=int, default=10)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        s = simulate(d, n_scenes=args.scenes, n_samples=args.samples, sweeps_per_sample=args.sweeps, progress=False)
    sec = s["seconds"]
    per = {"lidar_s_per_sweep": sec["lidar"] / s["sweeps"], "camera_s_per_image": sec["camera"] / s["images"],
           "world_s_per_scene": sec["world"] / s["scenes"]}
    other = (sec["total"] - sec["lidar"] - sec["camera"] - sec["world"]) / s["samples"]
    est = 10 * per["world_s_per_scene"] + 400 * (10 * per["lidar_s_per_sweep"] + per["camera_s_per_image"] + other)
    print(json.dumps({**s, "per_item": per, "extrapolated_10x40_s": est}, indent=1))


if __name__ == "__main__":
    main()
