"""``superfusion drive``: replay one scene of a nuScenes-format dataset through the drive API.

``superfusion drive --dataroot D --scene S --url URL [--out map.geojson]`` is the example of
a client of ``/v1/drives`` (``service.drive_routes``): it opens a drive (with the scene's
map location, so the GeoJSON is WGS84), posts the scene's key frames in time order, each
as ``superfusion request`` writes it (image, LiDAR key frame, earlier sweeps, calibration
with ego_pose and token) with its timestamp, prints per frame what the drive says (applied,
version, elements), and at the end fetches the map (GeoJSON) and, unless ``--keep``,
deletes the drive. The bearer token comes from ``$SUPERFUSION_API_TOKEN`` when set.
Only the standard library talks HTTP here (no extra needed).
"""
from __future__ import annotations

import argparse
import json
import os
import secrets
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

from .request import DEFAULT_SWEEPS, DEFAULT_URL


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


def _multipart(fields: list[tuple[str, str, bytes]]) -> tuple[bytes, str]:
    """A multipart/form-data body of (name, filename or "", data); and its content type."""
    boundary = "superfusion-" + secrets.token_hex(12)
    out = []
    for name, filename, data in fields:
        disp = f'form-data; name="{name}"' + (f'; filename="{filename}"' if filename else "")
        out.append(f"--{boundary}\r\nContent-Disposition: {disp}\r\n"
                   f"Content-Type: {'application/octet-stream' if filename else 'text/plain'}\r\n\r\n".encode())
        out.append(data + b"\r\n")
    out.append(f"--{boundary}--\r\n".encode())
    return b"".join(out), f"multipart/form-data; boundary={boundary}"


class Client:
    """The drive API over urllib: JSON answers, the service's error body in the exception."""

    def __init__(self, url: str, token: str | None = None, timeout: float = 120.0):
        self.url, self.timeout = url.rstrip("/"), timeout
        self.headers = {"Authorization": f"Bearer {token}"} if token else {}

    def call(self, method: str, path: str, body: bytes | None = None, content_type: str | None = None) -> bytes:
        from superfusion.runtime.errors import InputError

        headers = dict(self.headers)
        if content_type:
            headers["Content-Type"] = content_type
        req = urllib.request.Request(self.url + path, data=body, method=method, headers=headers)
        try:
            with urllib.request.urlopen(req, timeout=self.timeout) as r:
                return r.read()
        except urllib.error.HTTPError as e:
            text = e.read().decode(errors="replace")
            try:
                err = json.loads(text)["error"]
                raise InputError(f"{method} {path} -> {e.code} {err['field']}", err["expected"], err["message"]) from None
            except (ValueError, KeyError, TypeError):
                raise InputError(f"{method} {path}", "a 2xx answer", f"{e.code} {text[:200]}") from None
        except urllib.error.URLError as e:
            raise InputError("--url", "a running superfusion serve --drives-dir", f"{self.url}: {e.reason}") from None

    def json(self, method: str, path: str, body: bytes | None = None, content_type: str | None = None) -> dict:
        return json.loads(self.call(method, path, body, content_type))


def run(args) -> int:
    from superfusion.datasets.nuscenes import LIDAR, NuScenesReader

    from .request import write_request

    reader = NuScenesReader(args.dataroot, args.version)
    tokens = reader.scene_samples(args.scene)[: args.limit]
    location = reader.location(tokens[0]) if tokens else None
    client = Client(args.url, os.environ.get("SUPERFUSION_API_TOKEN") or None, args.timeout)
    created = client.json("POST", "/v1/drives", json.dumps({"location": location}).encode(), "application/json")
    drive = created["drive_id"]
    print(f"drive {drive}: scene {args.scene} ({len(tokens)} key frames, location {location}) -> {args.url}")
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="superfusion-drive-") as tmp:
        for i, tok in enumerate(tokens):
            req = write_request(args.dataroot, Path(tmp) / "frame", version=args.version, sample=tok, sweeps=args.sweeps)
            names = {"image": "image", "points": "points", "calibration": "calibration", "sweeps": "sweeps"}
            fields = [(names[f], name, (Path(req["out"]) / name).read_bytes()) for f, name in req["parts"]]
            stamp = int(reader.key_sample_data(tok, LIDAR)["timestamp"])
            body, ctype = _multipart(fields + [("timestamp", "", str(stamp).encode())])
            t0 = time.perf_counter()
            r = client.json("POST", f"/v1/drives/{drive}/frames", body, ctype)
            d = r["drive"]
            print(f"  {i + 1:3d}/{len(tokens)} {tok}: {'applied' if d['applied'] else 'already applied'}, "
                  f"{len(r['elements'])} elements, map version {d['version']}, {d['frames']} frames, "
                  f"{(time.perf_counter() - t0) * 1e3:.0f} ms")
    m = client.json("GET", f"/v1/drives/{drive}/map")
    print(f"map: {len(m['elements'])} elements from {m['frames']} frames (version {m['version']}), extent "
          f"{m['extent']} m; {(time.perf_counter() - t_start):.1f} s in all")
    if args.out:
        from superfusion.runtime.files import write_atomic

        gj = client.call("GET", f"/v1/drives/{drive}/map?format=geojson")
        write_atomic(Path(args.out), gj)
        print(f"wrote {args.out}")
    if not args.keep:
        client.json("DELETE", f"/v1/drives/{drive}")
        print(f"deleted drive {drive}")
    return 0
