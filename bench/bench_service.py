"""Service latency and throughput against the raw pipeline, side by side in one run.

    python bench/bench_service.py --model models/superfusion-long.onnx [--dataroot D] [--requests 40]

Raw = MapPipeline.predict in this process (engine + vectorise, no HTTP); service = a real
uvicorn process on 127.0.0.1, multipart POST /v1/map. Both at concurrency 1 and 4 with the
same frames and ORT threads. Writes bench/results/service.json; timings are medians/p99 of
this run only (the machine is shared and noisy).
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
from pathlib import Path

import numpy as np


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


def start_serve(model: str, threads: int, max_concurrency: int):
    """A ``superfusion serve`` process on a free 127.0.0.1 port: (process, base URL)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([sys.executable, "-m", "superfusion.cli.main", "serve", "--model", model,
                             "--port", str(port), "--threads", str(threads), "--max-concurrency", str(max_concurrency),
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
    return summarize(lat, time.perf_counter() - t0)


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="models/superfusion-long.onnx")
    ap.add_argument("--dataroot", default=None, help="simulated dataset (default: simulate 1 scene x 8)")
    ap.add_argument("--requests", type=int, default=40)
    ap.add_argument("--threads", type=int, default=1, help="ORT intra-op threads per inference")
    ap.add_argument("--out", default="bench/results/service.json")
    args = ap.parse_args()
    import httpx

    from superfusion.runtime.engine import Engine
    from superfusion.service.main import wait_until_ready
    from superfusion.service.pipeline import MapPipeline

    data = args.dataroot
    if data is None:
        from superfusion.datasets.sim.simulate import simulate

        data = tempfile.mkdtemp(prefix="sf-bench-")
        simulate(data, n_scenes=1, n_samples=8, seed=11, progress=False)
    items = frames_and_parts(data, 8)
    work = [items[i % len(items)] for i in range(args.requests)]
    pipe = MapPipeline(Engine(args.model, threads=args.threads))
    for f, _ in items:
        pipe.predict(f)  # warm the per-calibration caches

    proc, base = start_serve(args.model, args.threads, 4)
    results = {"model": args.model, "threads": args.threads, "requests": args.requests,
               "loadavg_start": os.getloadavg(), "raw": {}, "service": {}}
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
        for conc in (1, 4):
            results["raw"][str(conc)] = run_load(lambda it: pipe.predict(it[0]), work, conc)
            results["service"][str(conc)] = run_load(post, work, conc)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    results["loadavg_end"] = os.getloadavg()
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(results, indent=1))
    print("| path | concurrency | p50 ms | p99 ms | frames/s |\n|---|---|---|---|---|")
    for kind in ("raw", "service"):
        for conc, r in results[kind].items():
            print(f"| {kind} | {conc} | {r['p50_ms']:.1f} | {r['p99_ms']:.1f} | {r['throughput_fps']:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
