"""``superfusion view OUT``: the map viewer over a ``superfusion predict`` output folder.

The page (``superfusion.service.viewer``) lists the scenes and frames of OUT, shows each
frame on its camera image and in BEV with the LiDAR points and the GT map, and the
stitched scene maps (``predict --stitch``) on a pan / zoom canvas in global metres. The
camera, LiDAR and GT come from the dataset the run mapped (``summary.json`` names it;
``--dataroot`` when it moved); without it the page shows the predicted maps only.
"""
from __future__ import annotations

import argparse
from pathlib import Path


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("out", help="a `superfusion predict` output folder")
    p.add_argument("--dataroot", default=None, help="the dataset it mapped (default: the one summary.json names)")
    p.add_argument("--version", default=None, help="its table version (default: summary.json's, else v1.0-mini)")
    p.add_argument("--host", default="127.0.0.1", help="address to listen on (default loopback only)")
    p.add_argument("--port", type=int, default=8001)


def view_app(out: str | Path, dataroot: str | Path | None = None, version: str | None = None):
    """The viewer app over ``out`` (what ``run`` serves; tests build it directly)."""
    from superfusion.jobs.view import DatasetFrames
    from superfusion.runtime.errors import SuperfusionError
    from superfusion.service.viewer import BatchOutput, create_view_app

    summary = BatchOutput(out).summary
    root = dataroot or summary.get("dataroot")
    version = str(version or summary.get("version") or "v1.0-mini")
    source, why = None, None
    if root is None:
        why = "summary.json names no dataset; pass --dataroot"
    else:
        try:
            source = DatasetFrames(root, version)
        except (SuperfusionError, OSError) as e:
            why = f"{root}: {e}"
    return create_view_app(out, source, source_error=lambda: why)


def run(args) -> int:
    import uvicorn

    app = view_app(args.out, args.dataroot, args.version)
    print(f"superfusion view: http://{args.host}:{args.port}/viewer/  (Ctrl-C to stop)", flush=True)
    # the same HTTP layer as `superfusion serve`: h11 with header size / time and body-rate limits
    uvicorn.run(app, host=args.host, port=args.port, log_level="warning",
                http="superfusion.service.transport:LimitedH11Protocol")
    return 0
