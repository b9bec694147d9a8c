"""``superfusion simulate``: write a synthetic driving world in nuScenes format."""
from __future__ import annotations

import argparse


def add_arguments(parser: argparse.ArgumentParser) -> None:
    from superfusion.datasets.sim.physics import PHYSICS  # a table of versions, no simulator

    parser.add_argument("--dataroot", required=True, help="output folder (nuScenes layout)")
    parser.add_argument("--version", default="v1.0-mini", help="table folder name (default v1.0-mini)")
    parser.add_argument("--scenes", type=int, default=10, help="number of scenes (default 10)")
    parser.add_argument("--samples", type=int, default=40, help="key frames per scene, 2 Hz (default 40)")
    parser.add_argument("--seed", type=int, default=0, help="random seed; same seed, same dataset")
    parser.add_argument("--sweeps", type=int, default=10, help="LiDAR sweeps per key frame (10 = 20 Hz)")
    parser.add_argument("--calib-error-deg", type=float, default=0.5,
                        help="max rotation error of the written calibration (degrees)")
    parser.add_argument("--calib-error-m", type=float, default=0.05,
                        help="max translation error of the written calibration (metres)")
    parser.add_argument("--all-cameras", action="store_true", help="also render the other five cameras")
    parser.add_argument("--weather", choices=["clear", "overcast", "dusk", "random"], default="random")
    parser.add_argument("--workers", type=int, default=1,
                        help="render scenes in this many processes (same output as 1)")
    parser.add_argument("--preview", action="store_true", help="write preview pictures to DATAROOT/preview")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--physics", type=int, default=None,
                        help=f"sensor / terrain model version (default {PHYSICS}; 12, 14 and 15 are on trial; "
                             "benchmarks pin one)")
    parser.add_argument("--no-true-depth", action="store_true",
                        help="do not write the cameras' true depth images (sim/<version>/depth/)")


def run(args: argparse.Namespace) -> int:
    import importlib
    import json
    from pathlib import Path

    from superfusion.datasets.sim.simulate import simulate

    summary = simulate(args.dataroot, version=args.version, n_scenes=args.scenes, n_samples=args.samples,
                       seed=args.seed, sweeps_per_sample=args.sweeps, calib_error_deg=args.calib_error_deg,
                       calib_error_m=args.calib_error_m, all_cameras=args.all_cameras, weather=args.weather,
                       progress=not args.quiet, workers=args.workers, true_depth=not args.no_true_depth,
                       **({"physics": args.physics} if args.physics is not None else {}))
    print(json.dumps(summary, indent=1))
    if args.preview:
        try:
            preview = importlib.import_module("superfusion.datasets.preview")
        except ModuleNotFoundError as e:
            if e.name != "superfusion.datasets.preview":
                raise
            print("previews are not available yet (superfusion.datasets.preview is missing)")
            return 0
        out_dir = Path(args.dataroot) / "preview"
        out = preview.write_previews(args.dataroot, args.version, out_dir=out_dir)
        n = len(out) if isinstance(out, (list, tuple)) else "the"
        print(f"previews: {n} pictures in {out_dir}")
    return 0
