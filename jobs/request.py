"""One frame of a nuScenes-format dataset as a ready REST request (``superfusion request``,
the demo and ``superfusion drive`` write it with ``write_request``).

``write_request(dataroot, DIR, sample=TOKEN, sweeps=N)`` writes into DIR the parts
``POST /v1/map`` takes (``service.routes.map_multipart``):

- ``cam.jpg`` (or ``cam.png``): the CAM_FRONT key frame image, as stored;
- ``lidar.pcd.bin``: the LIDAR_TOP key frame, as stored (sensor frame, float32 x5);
- ``sweep-1.pcd.bin`` ... ``sweep-N.pcd.bin``: the N LiDAR sweeps before it, newest first;
- ``calib.json``: intrinsics, cam_to_ego, lidar_to_ego, image_size, ego_pose (ego ->
  global), token, and per sweep {dt, sensor_to_key_ego}, as the service reads them
  (``service.inputs.parse_calibration``);
- ``curl.sh``: the curl command that sends them (``sh DIR/curl.sh``; the URL from
  ``$SUPERFUSION_URL``, default http://127.0.0.1:8000); ``curl_line`` gives it as one line.

The service builds from these parts the same points as ``NuScenesReader.frame`` (every
sweep moved into the key frame's ego frame, its time lag in the fifth column), except
that the reader leaves out the returns within 1 m of the sensor. ``N`` is how many
earlier sweeps the model was trained with (``model_sweeps`` reads it from the model; the
bundled one takes 2); with fewer the service answers with a ``lidar_sweeps`` warning.
"""
from __future__ import annotations

import json
import shlex
from pathlib import Path

#: earlier LiDAR sweeps the bundled model (models/superfusion-long.onnx) takes per key frame
DEFAULT_SWEEPS = 2
DEFAULT_URL = "http://127.0.0.1:8000"


def model_sweeps(model: str | Path) -> int:
    """The earlier LiDAR sweeps a model takes per key frame (its config's lidar_sweeps - 1)."""
    import onnxruntime as ort

    from superfusion.runtime.config import ModelConfig
    from superfusion.runtime.errors import ModelError

    if not Path(model).is_file():
        raise ModelError(f"--model: no such file {str(model)!r}")
    try:
        meta = ort.InferenceSession(str(model), providers=["CPUExecutionProvider"]).get_modelmeta()
    except Exception as e:  # onnxruntime raises its own exception types
        raise ModelError(f"--model: onnxruntime cannot load {str(model)!r} ({e})") from None
    return max(0, int(ModelConfig.from_metadata(meta.custom_metadata_map).lidar_sweeps) - 1)


def curl_line(parts: list[tuple[str, str]], url: str = DEFAULT_URL) -> str:
    """The curl command (run in the request's folder) that POSTs ``parts`` [(field, file)]
    as multipart to ``url``/v1/map."""
    fields = " ".join(f"-F {shlex.quote(f'{field}=@{name}')}" for field, name in parts)
    return f"curl -s {fields} {url.rstrip('/')}/v1/map"


def write_request(dataroot: str | Path, out: str | Path, version: str = "v1.0-mini", sample: str | None = None,
                  sweeps: int = DEFAULT_SWEEPS) -> dict:
    """Write the request of one sample (module docstring) into ``out``; returns {"token",
    "out", "sweeps" (written), "parts" [(form field, file name)], "files", "warnings"}."""
    from superfusion.datasets.nuscenes import CAMERA, LIDAR, NuScenesReader
    from superfusion.runtime.errors import DatasetError, InputError
    from superfusion.runtime.files import write_atomic
    from superfusion.runtime.geometry import invert_transform
    from superfusion.runtime.images import image_header

    if sweeps < 0:
        raise InputError("--sweeps", "an integer >= 0", str(sweeps))
    reader = NuScenesReader(dataroot, version)
    tokens = reader.sample_tokens()
    if not tokens:
        raise DatasetError(f"{reader.table_dir}: no samples")

    def earlier(tok: str) -> list[dict]:  # the earlier sweeps whose files are there, newest first
        return [sd for sd in reader.lidar_sweeps(tok, sweeps)[1:] if reader.path(sd).is_file()]

    if sample is None:
        sample = next((t for t in tokens if len(earlier(t)) >= sweeps), tokens[0])
    elif sample not in set(tokens):
        raise InputError("--sample", f"a sample token of {reader.table_dir}", repr(sample))
    cam, key = reader.key_sample_data(sample, CAMERA), reader.key_sample_data(sample, LIDAR)
    image = reader.path(cam).read_bytes()
    kind, width, height = image_header(image, str(reader.path(cam)))
    calib = reader.calibration(sample)
    calib.image_size = (width, height)
    key_to_global = reader.ego_pose(key)
    global_to_key = invert_transform(key_to_global)
    found = earlier(sample)
    body = {**calib.to_dict(), "ego_pose": key_to_global.tolist(), "points_frame": "lidar", "token": sample,
            "sweeps": [{"dt": (int(key["timestamp"]) - int(sd["timestamp"])) * 1e-6,
                        "sensor_to_key_ego": (global_to_key @ reader.ego_pose(sd) @ reader.sensor_to_ego(sd)).tolist()}
                       for sd in found]}
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    image_name = "cam.png" if kind == "png" else "cam.jpg"
    files = {image_name: image, "lidar.pcd.bin": reader.path(key).read_bytes()}
    files.update({f"sweep-{i}.pcd.bin": reader.path(sd).read_bytes() for i, sd in enumerate(found, 1)})
    files["calib.json"] = (json.dumps(body, indent=1) + "\n").encode()
    parts = [("image", image_name), ("points", "lidar.pcd.bin"), ("calibration", "calib.json")]
    parts += [("sweeps", f"sweep-{i}.pcd.bin") for i in range(1, len(found) + 1)]
    url = '"${SUPERFUSION_URL:-' + DEFAULT_URL + '}"'
    files["curl.sh"] = ("#!/bin/sh\n# POST /v1/map with the frame in this folder (superfusion request); "
                        "the service's URL from $SUPERFUSION_URL\n"
                        'cd "$(dirname "$0")" || exit 1\n'
                        f"exec {curl_line(parts, url)}\n").encode()
    for name, data in files.items():
        write_atomic(out / name, data)
    (out / "curl.sh").chmod(0o755)
    for stale in out.glob("sweep-*.pcd.bin"):  # sweeps of an earlier, longer request into the same folder
        if stale.name not in files:
            stale.unlink()
    warnings = []
    if len(found) < sweeps:
        warnings.append(f"sample {sample} has {len(found)} earlier sweep(s) on disk, not {sweeps}: the service "
                        "will answer with a lidar_sweeps warning")
    return {"token": sample, "out": str(out), "sweeps": len(found), "parts": parts,
            "files": sorted(files), "warnings": warnings}
