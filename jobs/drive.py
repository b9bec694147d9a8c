"""Replay one scene of a nuScenes-format dataset through the drive API (``/v1/drives`` of a
running ``superfusion serve --drives-dir``): the work of ``superfusion drive``.

``replay_scene`` opens a drive (with the scene's map location, so the GeoJSON is WGS84),
posts the scene's key frames in time order, each as ``jobs.request.write_request`` writes it
(image, LiDAR key frame, earlier sweeps, calibration with ego_pose and token) with its
timestamp, logs per frame what the drive says (applied, version, elements), and at the end
fetches the map (and its GeoJSON) and, unless told to keep it, deletes the drive. Only the
standard library talks HTTP here (no extra needed), and nothing here imports the service:
``Client`` is a client of its routes (``service.drive_routes``).
"""
from __future__ import annotations

import json
import secrets
import tempfile
import time
import urllib.error
import urllib.request
from pathlib import Path

from .request import DEFAULT_SWEEPS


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


def replay_scene(client: Client, dataroot: str | Path, scene: str, version: str = "v1.0-mini",
                 sweeps: int = DEFAULT_SWEEPS, limit: int | None = None, out: str | Path | None = None,
                 keep: bool = False, log=print) -> dict:
    """Post the key frames of ``scene`` (the first ``limit``) to a new drive of ``client``'s
    service, one by one; write the final map's GeoJSON to ``out`` (when given) and delete the
    drive unless ``keep``. Returns the final map (``GET /v1/drives/{id}/map``)."""
    from superfusion.datasets.nuscenes import NuScenesReader

    reader = NuScenesReader(dataroot, version)
    tokens = reader.scene_samples(scene)[:limit]
    location = reader.location(tokens[0]) if tokens else None
    created = client.json("POST", "/v1/drives", json.dumps({"location": location}).encode(), "application/json")
    drive = created["drive_id"]
    log(f"drive {drive}: scene {scene} ({len(tokens)} key frames, location {location}) -> {client.url}")
    t_start = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="superfusion-drive-") as tmp:
        for i, tok in enumerate(tokens):
            r = post_frame(client, drive, reader, tok, Path(tmp) / "frame", sweeps)
            d = r["drive"]
            log(f"  {i + 1:3d}/{len(tokens)} {tok}: {'applied' if d['applied'] else 'already applied'}, "
                f"{len(r['elements'])} elements, map version {d['version']}, {d['frames']} frames, "
                f"{r['ms']:.0f} ms")
    m = client.json("GET", f"/v1/drives/{drive}/map")
    log(f"map: {len(m['elements'])} elements from {m['frames']} frames (version {m['version']}), extent "
        f"{m['extent']} m; {(time.perf_counter() - t_start):.1f} s in all")
    if out:
        from superfusion.runtime.files import write_atomic

        gj = client.call("GET", f"/v1/drives/{drive}/map?format=geojson")
        write_atomic(Path(out), gj)
        log(f"wrote {out}")
    if not keep:
        client.json("DELETE", f"/v1/drives/{drive}")
        log(f"deleted drive {drive}")
    return m


def post_frame(client: Client, drive: str, reader, token: str, folder: Path, sweeps: int) -> dict:
    """POST one key frame (as ``write_request`` writes it into ``folder``, with its LiDAR
    timestamp) to ``drive``; the drive's answer, with the request's time in ``ms``."""
    from superfusion.datasets.nuscenes import LIDAR

    from .request import write_request

    req = write_request(reader.dataroot, folder, version=reader.version, sample=token, sweeps=sweeps)
    names = {"image": "image", "points": "points", "calibration": "calibration", "sweeps": "sweeps"}
    fields = [(names[f], name, (Path(req["out"]) / name).read_bytes()) for f, name in req["parts"]]
    stamp = int(reader.key_sample_data(token, LIDAR)["timestamp"])
    body, ctype = _multipart(fields + [("timestamp", "", str(stamp).encode())])
    t0 = time.perf_counter()
    r = client.json("POST", f"/v1/drives/{drive}/frames", body, ctype)
    return {**r, "ms": (time.perf_counter() - t0) * 1e3}
