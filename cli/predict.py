"""``superfusion predict``: batch offline map generation over a nuScenes-format dataset.

The work is ``superfusion.jobs.batch.predict_dataset`` (its docstring lists the outputs);
this module only parses the flags.
"""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    from superfusion.runtime.registry import cli_choices

    p.add_argument("--dataroot", required=True, help="nuScenes-format dataset folder")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--model", required=True, help="the .onnx model")
    p.add_argument("--out", required=True, help="output folder (created; reused to resume)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--split", help="official split name (mini_val, val, ...) or a text file of scene names")
    g.add_argument("--scenes", nargs="+", help="scene names")
    p.add_argument("--workers", type=int, default=1,
                   help="workers, one model each: processes (--engine local) or Ray actors (--engine ray)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads per worker")
    p.add_argument("--backend", choices=cli_choices("predict"), default="auto",
                   help="inference backend (openvino*: pip install 'superfusion[openvino]'); auto (default): "
                        "the fastest of onnxruntime and OpenVINO's (where it is installed) whose argmax agrees "
                        "with onnxruntime's on the dataset's first frames (int8 >= 98 %% of the cells, float "
                        ">= 99 %%), timed on this CPU; the choice is cached (--backend-cache)")
    p.add_argument("--backend-cache", default=None, metavar="DIR|off",
                   help="folder where --backend auto keeps its choice and timings per model file, CPU, runtime "
                        "versions and thread count, so that the next run skips the trial; off: measure every "
                        "time (default: $SUPERFUSION_CACHE_DIR, else $XDG_CACHE_HOME/superfusion, else "
                        "~/.cache/superfusion)")
    p.add_argument("--engine", choices=("local", "ray"), default="local",
                   help="where the frames run: this machine's processes (local, default) or a Ray Data actor pool "
                        "(ray; pip install 'superfusion[ray]'). The Ray actors write the sample files themselves: "
                        "they run on this machine or on cluster nodes that see --dataroot, --model and --out at "
                        "the same absolute paths (a shared filesystem), with superfusion installed")
    p.add_argument("--address", default=None,
                   help="with --engine ray: the running Ray cluster to use (host:port, ray://host:port or auto); "
                        "default: start a local Ray with --workers CPUs and stop it afterwards")
    p.add_argument("--render", action="store_true", help="write PNG pictures per sample")
    p.add_argument("--limit", type=int, default=None, help="at most this many samples")
    p.add_argument("--stitch", action="store_true",
                   help="also merge each scene's frames into one global map (stitched/)")
    p.add_argument("--stitch-resolution", type=float, default=None,
                   help="cell size of the merged map in metres (default: the model's grid, at most 0.25)")
    p.add_argument("--stitch-min-share", type=float, default=0.3,
                   help="share of the frames that saw a cell which must agree on its class")
    p.add_argument("--crs", choices=("wgs84", "local"), default="wgs84",
                   help="GeoJSON coordinates: WGS84 longitude/latitude (default; GIS tools place them) or "
                        "nuScenes map metres (local)")
    p.add_argument("--allow-failures", type=int, default=0, metavar="N",
                   help="exit 0 although up to N samples failed (skipped: unreadable files, broken tables); "
                        "default 0: any failed sample makes the exit status 1")
    p.add_argument("--ablate", choices=("camera", "lidar"), default=None,
                   help="test-time modality check: predict with an all-black camera image or without LiDAR "
                        "points (use a fresh --out)")


def run(args) -> int:
    from superfusion.jobs.batch import predict_dataset
    from superfusion.runtime.errors import InputError

    if args.allow_failures < 0:
        raise InputError("--allow-failures", "a count of samples, 0 or more", str(args.allow_failures))
    summary = predict_dataset(args.dataroot, args.model, args.out, version=args.version, split=args.split,
                    scenes=args.scenes, workers=args.workers, threads=args.threads, render=args.render,
                    limit=args.limit, stitch=args.stitch, stitch_resolution=args.stitch_resolution,
                    stitch_min_share=args.stitch_min_share, ablate=args.ablate, crs=args.crs, engine=args.engine,
                    address=args.address, backend=args.backend, backend_cache=args.backend_cache)
    return exit_status(summary, args.allow_failures)


def exit_status(summary: dict, allow_failures: int = 0, log=print) -> int:
    """Say in one (last) line how many samples failed and return the exit status: 1 when
    more than ``allow_failures`` did (``summary`` is ``predict_dataset``'s), else 0."""
    failed, total = len(summary.get("failed") or {}), summary.get("samples", 0)
    if not failed:
        log(f"predict: all {total} samples mapped")
        return 0
    allowed = failed <= allow_failures
    log(f"predict: {failed} of {total} samples FAILED (see the 'skipped sample' lines and summary.json); "
        + (f"exit 0: --allow-failures {allow_failures}" if allowed else
           f"exit 1{f' (--allow-failures {allow_failures})' if allow_failures else ''}"))
    return 0 if allowed else 1
