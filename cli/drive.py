"""``superfusion drive``: replay one scene of a nuScenes-format dataset through the drive API.

``superfusion drive --dataroot D --scene S --url URL [--out map.geojson]`` is the example of
a client of ``/v1/drives`` (``service.drive_routes``): it opens a drive (with the scene's
map location, so the GeoJSON is WGS84), posts the scene's key frames in time order, each
as ``superfusion request`` writes it (image, LiDAR key frame, earlier sweeps, calibration
with ego_pose and token) with its timestamp, prints per frame what the drive says (applied,
version, elements), and at the end fetches the map (GeoJSON) and, unless ``--keep``,
deletes the drive. The bearer token comes from ``$SUPERFUSION_API_TOKEN`` when set.
The client and the replay: ``superfusion.jobs.drive``.
"""
from __future__ import annotations

import argparse
import os

from superfusion.jobs.request import DEFAULT_SWEEPS, DEFAULT_URL


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", required=True, help="nuScenes-format dataset folder")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--scene", required=True, help="scene name (superfusion predict lists them)")
    p.add_argument("--url", default=DEFAULT_URL, help=f"the service (default {DEFAULT_URL}; serve --drives-dir)")
    p.add_argument("--sweeps", type=int, default=DEFAULT_SWEEPS,
                   help=f"earlier LiDAR sweeps per frame (default {DEFAULT_SWEEPS}, the bundled model's)")
    p.add_argument("--limit", type=int, default=None, help="post only the first N key frames")
    p.add_argument("--out", default=None, help="write the drive's final map here (GeoJSON)")
    p.add_argument("--keep", action="store_true", help="leave the drive open at the end (default: DELETE it)")
    p.add_argument("--timeout", type=float, default=120.0, help="seconds per request")


def run(args) -> int:
    from superfusion.jobs.drive import Client, replay_scene

    client = Client(args.url, os.environ.get("SUPERFUSION_API_TOKEN") or None, args.timeout)
    replay_scene(client, args.dataroot, args.scene, version=args.version, sweeps=args.sweeps, limit=args.limit,
                 out=args.out, keep=args.keep)
    return 0
