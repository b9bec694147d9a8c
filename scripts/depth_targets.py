"""Depth-target accuracy against the simulator's true depth, per distance band.

    .venv/bin/python scripts/depth_targets.py --dataroot D [--presets small long paper] [--stride 3]

For every preset, the depth targets of every ``--stride``-th sample of D are built both
ways (``ipbasic``: the paper's IP-Basic completion + block minimum; ``lidar``: the
project's per-cell construction, ``datasets.depth.lidar_depth_target``) and compared with
the true depth at the feature cells' centre rays (``scripts/depth_check.py``). Prints a
Markdown table per preset and writes the numbers as JSON (``--json``).
"""
from __future__ import annotations

import argparse
import json
import time
from pathlib import Path


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--dataroot", required=True, help="a simulated dataroot written with true depth")
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--presets", nargs="+", default=["small", "long", "paper"])
    ap.add_argument("--stride", type=int, default=3, help="every k-th sample")
    ap.add_argument("--json", default=None)
    args = ap.parse_args(argv)
    from depth_check import markdown, measure  # scripts/depth_check.py, beside this script

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime.config import preset

    reader = NuScenesReader(args.dataroot, args.version)
    tokens = reader.sample_tokens()[:: args.stride]
    out = {"dataroot": str(Path(args.dataroot).resolve()), "samples": len(tokens), "presets": {}}
    for name in args.presets:
        cfg = preset(name)
        t0 = time.perf_counter()
        res = measure(reader, tokens, cfg.image_size, cfg.feature_stride, image_crop=cfg.image_crop,
                      dmin=cfg.depth_min, dmax=cfg.depth_max, step=cfg.depth_step)
        out["presets"][name] = res
        print(f"\n### {name} ({cfg.image_size[0]}x{cfg.image_size[1]}, stride {cfg.feature_stride}), "
              f"{len(tokens)} frames ({time.perf_counter() - t0:.0f} s)\n")
        print(markdown(res))
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
