"""Service latency and throughput against the raw pipeline, side by side in one run.

    python bench/bench_service.py --model models/superfusion-long.onnx [--dataroot D] [--requests 40]

Raw = the service's own code path in this process, from the SAME encoded bytes the service
receives (decode the JPEG, the .pcd.bin and the calibration JSON, build the frame, predict,
shape the REST body, serialise it to JSON), without HTTP; service = a real uvicorn process
on 127.0.0.1, multipart POST /v1/map. Both at concurrency 1 and 4, with the same frames,
backend and threads, in alternating rounds (raw, service, raw, service, ...) so that the
machine's load hits both alike; the overhead is the ratio of the medians. Writes
bench/results/service.json (the machine is shared and noisy: compare the ratio, not the ms).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from _results import write_results  # bench/_results.py (this folder is on the path)


def frames_and_parts(dataroot: str, n: int):
    from superfusion.datasets.nuscenes import NuScenesReader

    r = NuScenesReader(dataroot)
    out = []
    for tok in r.sample_tokens()[:n]:
        cam, lidar = r.key_sample_data(tok, "CAM_FRONT"), r.key_sample_data(tok, "LIDAR_TOP")
        c = r.calibration(tok)
        calib = {**c.to_dict(), "token": tok}
        from superfusion.runtime.types import Frame

        f = r.frame(tok)
        raw = np.fromfile(r.path(lidar), dtype=np.float32).reshape(-1, 5)
        frame = Frame(f.image, np.c_[raw[:, :4], np.zeros(len(raw))].astype(np.float32), c, "lidar", token=tok)
        out.append((frame, (r.path(cam).read_bytes(), r.path(lidar).read_bytes(), json.dumps(calib))))
    return out


def start_serve(model: str, threads: int, max_concurrency: int, backend: str = "auto"):
    """A ``superfusion serve`` process on a free 127.0.0.1 port: (process, base URL)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "superfusion.cli.main", "serve", "--model", model,
                             "--port", str(port), "--threads", str(threads), "--max-concurrency", str(max_concurrency),
                             "--backend", backend,
                             "--log-level", "warning"])
    return proc, f"http://127.0.0.1:{port}"


def summarize(lat_s: list[float], wall: float) -> dict:
    a = np.asarray(lat_s) * 1e3
    return {"p50_ms": float(np.median(a)), "p99_ms": float(np.percentile(a, 99)), "mean_ms": float(a.mean()),
            "throughput_fps": len(a) / wall, "n": len(a)}


def run_load(fn, items, concurrency: int) -> dict:
    lat = []

    def one(x):
        t = time.perf_counter()
        fn(x)
        return time.perf_counter() - t

    t0 = time.perf_counter()
    with ThreadPoolExecutor(concurrency) as ex:
        lat = list(ex.map(one, items))
    wall = time.perf_counter() - t0
    return {**summarize(lat, wall), "wall_s": wall, "latencies_s": lat}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="models/superfusion-long.onnx")
    ap.add_argument("--dataroot", default=None, help="simulated dataset (default: simulate 1 scene x 8)")
    ap.add_argument("--requests", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1, help="intra-op threads per inference")
    ap.add_argument("--backend", default="auto", help="engine backend for both paths (auto, ort, openvino, ...)")
    ap.add_argument("--rounds", type=int, default=4, help="alternating raw / service rounds per concurrency")
    ap.add_argument("--out", default="bench/results/service.json")
    args = ap.parse_args()
    import cv2
    import httpx

    from superfusion.postprocess.formats import to_rest
    from superfusion.postprocess.pipeline import MapPipeline
    from superfusion.service.inputs import build_frame, decode_image, decode_points, parse_calibration
    from superfusion.service.main import service_engine, wait_until_ready

    cv2.setNumThreads(1)  # as the service's app (service.main.app_from_env): the same code path
    data = args.dataroot
    if data is None:
        from superfusion.datasets.sim.simulate import simulate

        data = tempfile.mkdtemp(prefix="sf-bench-")
        simulate(data, n_scenes=1, n_samples=8, seed=11, progress=False)
    items = frames_and_parts(data, 8)
    work = [items[i % len(items)] for i in range(args.requests)]
    engine = service_engine(args.model, args.threads, args.backend)  # the service's own engine
    pipe = MapPipeline(engine)
    for f, _ in items:
        pipe.predict(f)  # warm the per-calibration caches

    def raw(item):
        img_bytes, pcd, calib = item[1]
        img = decode_image(img_bytes)
        pts = decode_points(pcd, "l.pcd.bin")
        frame = build_frame(img, pts, parse_calibration(calib, (img.shape[1], img.shape[0])))
        json.dumps(to_rest(pipe.predict(frame), engine.sha256))

    proc, base = start_serve(args.model, args.threads, 4, args.backend)
    results = {"model": args.model, "threads": args.threads, "backend": engine.backend, "requests": args.requests,
               "rounds": args.rounds, "loadavg_start": os.getloadavg(), "raw": {}, "service": {}, "overhead": {}}
    try:
        wait_until_ready(base, timeout_s=60, poll_s=0.25)
        client = httpx.Client(base_url=base, timeout=120, limits=httpx.Limits(max_connections=8))

        def post(item):
            img, pcd, calib = item[1]
            r = client.post("/v1/map", files={"image": ("c.jpg", img, "image/jpeg"), "points": ("l.pcd.bin", pcd, "x")},
                            data={"calibration": calib})
            r.raise_for_status()

        for it in items:
            post(it)  # warm-up
            raw(it)
        for conc in (1, 4):
            lat: dict[str, list[float]] = {"raw": [], "service": []}
            walls = {"raw": 0.0, "service": 0.0}
            for _ in range(args.rounds):
                for kind, fn in (("raw", raw), ("service", post)):
                    r = run_load(fn, work, conc)
                    lat[kind] += r.pop("latencies_s")
                    walls[kind] += r["wall_s"]
            for kind in lat:
                results[kind][str(conc)] = summarize(lat[kind], walls[kind])
            results["overhead"][str(conc)] = {
                "p50": results["service"][str(conc)]["p50_ms"] / results["raw"][str(conc)]["p50_ms"] - 1,
                "throughput": results["raw"][str(conc)]["throughput_fps"]
                / results["service"][str(conc)]["throughput_fps"] - 1}
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    write_results(args.out, results)
    print(f"backend {results['backend']}, {args.threads} thread(s), {args.rounds} alternating rounds of "
          f"{args.requests} requests")
    print("| path | concurrency | p50 ms | p99 ms | frames/s |\n|---|---|---|---|---|")
    for kind in ("raw", "service"):
        for conc, r in results[kind].items():
            print(f"| {kind} | {conc} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['throughput_fps']:.2f} |")
    for conc, o in results["overhead"].items():
        print(f"service overhead at concurrency {conc}: p50 {100 * o['p50']:+.1f} %, throughput {100 * o['throughput']:+.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
