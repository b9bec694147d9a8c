"""Soak the REST service: N concurrent clients for M minutes against a real uvicorn process
with the bundled model, one request in ten hostile; the server's RSS sampled all along.

    python bench/soak_service.py [--minutes 10] [--clients 8] [--model models/superfusion-long.onnx]

Passes when no answer is a 5xx, every valid request gets a 200 or a 503 (load shedding), and
the server's RSS after the warm-up stays within 10 % (max vs the first sample after the first
minute). Writes bench/results/soak.json and prints a summary (statuses, latency p50/p99,
RSS first / last / max, /healthz worst).
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import random
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import write_results  # noqa: E402
from bench_service import frames_and_parts, start_serve  # noqa: E402


def rss_mb(pid: int) -> float:
    with open(f"/proc/{pid}/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def hostile(rng: random.Random, img: bytes, pcd: bytes, calib: str) -> dict:
    kind = rng.choice(["nan", "cut_image", "bomb", "cut_points", "deep"])
    c = json.loads(calib)
    if kind == "nan":
        c["intrinsics"][0][0] = float("nan")
    if kind == "cut_image":
        img = img[: len(img) // 3]
    if kind == "bomb":
        i = img.find(b"\xff\xc0")
        b = bytearray(img)
        b[i + 5:i + 9] = (30000).to_bytes(2, "big") * 2
        img = bytes(b)
    if kind == "cut_points":
        pcd = pcd[: len(pcd) - 7]
    text = json.dumps(c, allow_nan=True)
    if kind == "deep":
        text = "[" * 5000 + "]" * 5000
    return {"files": {"image": ("c.jpg", img, "image/jpeg"), "points": ("l.pcd.bin", pcd, "x")},
            "data": {"calibration": text}}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="models/superfusion-long.onnx")
    ap.add_argument("--minutes", type=float, default=10.0)
    ap.add_argument("--clients", type=int, default=8)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--out", default="bench/results/soak.json")
    args = ap.parse_args()
    import httpx

    from superfusion.datasets.sim.simulate import simulate
    from superfusion.service.main import wait_until_ready

    data = tempfile.mkdtemp(prefix="sf-soak-")
    simulate(data, n_scenes=1, n_samples=8, seed=11, progress=False)
    items = [parts for _, parts in frames_and_parts(data, 8)]
    proc, base = start_serve(args.model, args.threads, 2)
    statuses: collections.Counter = collections.Counter()
    bad: list = []
    lat: list[float] = []
    rss: list[tuple[float, float]] = []
    health: list[float] = []
    lock = threading.Lock()
    stop = threading.Event()
    try:
        wait_until_ready(base, timeout_s=120, poll_s=0.25)
        t_start = time.time()
        t_end = t_start + args.minutes * 60

        def client(k: int):
            rng = random.Random(k)
            with httpx.Client(base_url=base, timeout=120) as c:
                while time.time() < t_end:
                    img, pcd, calib = items[rng.randrange(len(items))]
                    evil = rng.random() < 0.1
                    kw = hostile(rng, img, pcd, calib) if evil else {
                        "files": {"image": ("c.jpg", img, "image/jpeg"), "points": ("l.pcd.bin", pcd, "x")},
                        "data": {"calibration": calib}}
                    t0 = time.perf_counter()
                    r = c.post("/v1/map", **kw)
                    dt = time.perf_counter() - t0
                    with lock:
                        statuses[r.status_code] += 1
                        if r.status_code >= 500 and r.status_code != 503 or (not evil and r.status_code not in (200, 503)):
                            bad.append((evil, r.status_code, r.text[:200]))
                        if r.status_code == 200:
                            lat.append(dt)

        def monitor():
            with httpx.Client(base_url=base, timeout=30) as c:
                while not stop.is_set():
                    rss.append((time.time() - t_start, rss_mb(proc.pid)))
                    t0 = time.perf_counter()
                    c.get("/healthz")
                    health.append(time.perf_counter() - t0)
                    stop.wait(5.0)

        mon = threading.Thread(target=monitor, daemon=True)
        mon.start()
        threads = [threading.Thread(target=client, args=(k,)) for k in range(args.clients)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        stop.set()
        mon.join(10)
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    import numpy as np

    after = [m for t, m in rss if t >= 60.0] or [m for _, m in rss]
    a = np.asarray(lat) * 1e3 if lat else np.zeros(1)
    res = {"minutes": args.minutes, "clients": args.clients, "model": args.model, "threads": args.threads,
           "statuses": dict(sorted(statuses.items())), "bad": bad[:20], "requests": sum(statuses.values()),
           "latency_ms": {"p50": float(np.median(a)), "p99": float(np.percentile(a, 99))},
           "rss_mb": {"first_after_warmup": after[0], "last": after[-1], "max": max(after), "min": min(after)},
           "rss_growth_pct": 100.0 * (max(after) - after[0]) / after[0],
           "healthz_worst_ms": 1000 * max(health) if health else None, "rss_samples": rss,
           "loadavg": os.getloadavg()}
    res["passed"] = not bad and res["rss_growth_pct"] <= 10.0
    write_results(args.out, res, say=False)
    print(json.dumps({k: v for k, v in res.items() if k != "rss_samples"}, indent=1))
    return 0 if res["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
