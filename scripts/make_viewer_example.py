"""Write the map viewer's bundled example (``service/static/viewer/example.json``).

    .venv/bin/python scripts/make_viewer_example.py [--model models/superfusion-long.onnx]

One simulated frame (a short drive of the simulator's realistic physics, seed 12, not a
training world), sent through the REST service in-process exactly as the page sends a
frame (``POST /v1/map/json?view=true``): the file holds that request (camera JPEG, the
key LiDAR frame and its earlier sweeps as float16 .npy in ego metres), the service's
answer, the frame view the page draws, and the simulator's GT map. ``?demo=1`` draws it
with no server work; "Send the example frame" sends the request to the served model.
Rerun after the bundled model changes (tests check the file matches the model's sha256).
"""
from __future__ import annotations

import argparse
import base64
import io
import json
import tempfile
from pathlib import Path

import numpy as np

OUT = Path(__file__).resolve().parents[1] / "service" / "static" / "viewer" / "example.json"


def npy_b64(points: np.ndarray) -> str:
    buf = io.BytesIO()
    np.save(buf, np.ascontiguousarray(points, dtype=np.float16))
    return base64.b64encode(buf.getvalue()).decode()


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--model", default="models/superfusion-long.onnx")
    ap.add_argument("--seed", type=int, default=12)
    ap.add_argument("--sample", type=int, default=3, help="which key frame of the drive")
    ap.add_argument("--out", default=str(OUT))
    args = ap.parse_args(argv)

    import cv2
    from fastapi.testclient import TestClient

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.datasets.sim.simulate import simulate
    from superfusion.postprocess.pipeline import MapPipeline
    from superfusion.runtime.engine import Engine
    from superfusion.service.app import create_app
    from superfusion.service.viewer import element_dicts

    engine = Engine(args.model, threads=2)
    with tempfile.TemporaryDirectory() as tmp:
        simulate(tmp, "v1.0-mini", n_scenes=1, n_samples=args.sample + 2, seed=args.seed, physics=2)
        reader = NuScenesReader(tmp, "v1.0-mini")
        token = reader.sample_tokens()[args.sample]
        frame = reader.frame(token, sweeps=engine.sweeps, **engine.frame_options)
        gt = reader.map_elements(token)
        cam_file = reader.path(reader.key_sample_data(token, "CAM_FRONT"))
        jpeg = cam_file.read_bytes()
    # the page shows the image at 800 px: a half-size JPEG keeps the file small
    img = cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR)
    assert img is not None, f"{cam_file}: not an image"
    h, w = img.shape[:2]
    small = cv2.resize(img, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    ok, enc = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, 80])
    assert ok
    c = frame.calibration
    pts = frame.points  # (N, 5) in key-frame ego metres, column 5 = dt of the sweep
    # only what the network can use: in front of the rear axle (the grid and the camera view)
    pts = pts[(pts[:, 0] > -1.0) & (np.abs(pts[:, 1]) < 70.0) & (pts[:, 0] < 100.0)]
    dts = sorted(set(np.round(pts[:, 4], 4).tolist()))
    key = pts[np.round(pts[:, 4], 4) == dts[0], :4]
    sweeps = [(dt, pts[np.round(pts[:, 4], 4) == dt, :4]) for dt in dts[1:]]
    eye = np.eye(4).tolist()
    request = {
        "image_b64": base64.b64encode(enc.tobytes()).decode(),
        "points_b64": npy_b64(key), "points_format": "npy",
        "sweeps_b64": [npy_b64(p) for _, p in sweeps],
        "calibration": {"intrinsics": np.round(c.intrinsics, 4).tolist(), "image_size": list(c.image_size),
                        "cam_to_ego": np.round(c.cam_to_ego, 6).tolist(),
                        "lidar_to_ego": np.round(c.lidar_to_ego, 6).tolist(),
                        "points_frame": "ego", "token": token,
                        "sweeps": [{"dt": float(dt), "sensor_to_key_ego": eye} for dt, _ in sweeps]},
    }
    app = create_app(lambda: MapPipeline(engine))
    with TestClient(app) as client:
        r = client.post("/v1/map/json?view=true", json=request)
        r.raise_for_status()
        response = r.json()
    view = response.pop("view")
    response.pop("rendering_png_b64", None)
    example = {"model": Path(args.model).name, "model_sha256": engine.sha256, "seed": args.seed,
               "request": request, "response": response, "view": view,
               "gt": element_dicts(gt, with_confidence=False)}
    Path(args.out).write_text(json.dumps(example, separators=(",", ":")))
    print(f"wrote {args.out}: {Path(args.out).stat().st_size / 1e3:.0f} kB, {len(response['elements'])} elements, "
          f"{len(key)} + {sum(len(p) for _, p in sweeps)} points, GT {len(gt)}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
