"""How often a simulated world's map shows a divider running across the view without a
pedestrian crossing ahead: the cue that teaches a camera "lines across the view are a
crossing" when every such frame has one. Per key frame of the placed scene worlds (the
geometry the simulator maps and renders, no sensors), in the ego frame 5-90 m ahead and
within 15 m to each side: is a crossing there, is a divider there whose direction is at
least 60 degrees off the ego's heading over 4 m or more, and both.

    python scripts/crossing_cue.py --seed 100 --scenes 24 --samples 40 --physics 13 15

A research probe for issue 33 (docs/realism.md, "What physics 15 changes"); it prints one
JSON line per physics and writes no file.
"""
from __future__ import annotations

import argparse
import json

import numpy as np
import shapely
from shapely.geometry import box

from superfusion.datasets.sim.physics import PHYSICS_MODELS
from superfusion.datasets.sim.simulate import SAMPLE_DT, _base_world, _scene_seed

AHEAD = box(5.0, -15.0, 90.0, 15.0)  # ego frame: x forward, y left (metres)
ACROSS_DEG = 60.0
ACROSS_MIN_M = 4.0


def _to_ego(geom, x: float, y: float, yaw: float):
    c, s = np.cos(yaw), np.sin(yaw)
    return shapely.affinity.affine_transform(geom, [c, s, -s, c, -(c * x + s * y), s * x - c * y])


def frame_cues(world, t: float) -> tuple[bool, bool]:
    """(a crossing ahead, a divider across the view ahead) at time ``t``."""
    x, y, yaw = (float(v) for v in world.ego_pose(t))
    crossing = any(_to_ego(p, x, y, yaw).intersects(AHEAD) for p in world.ped_crossings)
    across_m = 0.0
    for line in world.lane_dividers + world.road_dividers:
        g = _to_ego(line, x, y, yaw).intersection(AHEAD)
        for part in getattr(g, "geoms", [g]):
            if part.is_empty or part.geom_type != "LineString":
                continue
            seg = np.diff(np.asarray(part.coords), axis=0)
            lat = np.abs(seg[:, 1]) > np.tan(np.radians(ACROSS_DEG)) * np.abs(seg[:, 0])
            across_m += float(np.hypot(seg[lat, 0], seg[lat, 1]).sum())
    return crossing, across_m >= ACROSS_MIN_M


def count(seed: int, scenes: int, samples: int, physics: int, sweeps: int = 10) -> dict:
    n = {"frames": 0, "crossing_ahead": 0, "divider_across": 0, "divider_across_with_crossing": 0}
    for si in range(scenes):  # the scenes' worlds as `superfusion simulate --seed` maps them
        world = _base_world(_scene_seed(seed, si), samples, sweeps, PHYSICS_MODELS[physics])
        for k in range(samples):
            crossing, across = frame_cues(world, (sweeps - 1) * SAMPLE_DT / sweeps + k * SAMPLE_DT)
            n["frames"] += 1
            n["crossing_ahead"] += crossing
            n["divider_across"] += across
            n["divider_across_with_crossing"] += across and crossing
    return {"seed": seed, "scenes": scenes, "samples": samples, "physics": physics, **n}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seed", type=int, default=100)
    p.add_argument("--scenes", type=int, default=24)
    p.add_argument("--samples", type=int, default=40)
    p.add_argument("--physics", type=int, nargs="+", default=[13, 15])
    a = p.parse_args(argv)
    for physics in a.physics:
        print(json.dumps(count(a.seed, a.scenes, a.samples, physics)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
