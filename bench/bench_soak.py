"""Soak figure of the REST service: a fixed load for a fixed time, per concurrency.

    python bench/bench_soak.py [--minutes 10] [--concurrency 4,16] [--dataroot D]
                               [--model models/superfusion-long.onnx]

One ``superfusion serve --backend ort --threads 1`` process on 127.0.0.1 (a fixed backend so
that the figure is reproducible, the serve default --max-concurrency 2 and queue), then for each
concurrency in turn, for --minutes: that many client threads, each sending multipart
POST /v1/map of the same few simulated frames (1 scene x 8 key frames simulated into a temp dir
unless --dataroot) back to back, recording every request's latency and status (or exception).
Every 30 s (and at each phase's start and end) the server's RSS (VmRSS of the serve process
plus its children) and open file descriptors are sampled. Writes bench/results/soak_load.json (per
concurrency: requests, errors by status / exception, p50/p95/p99 ms of the 200s, throughput,
RSS start/end/max MiB, fds start/end) and prints a table. Measures only; asserts nothing.
"""
from __future__ import annotations

import argparse
import collections
import os
import platform
import sys
import tempfile
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _results import write_results  # noqa: E402
from bench_service import frames_and_parts, start_serve  # noqa: E402

SAMPLE_S = 30.0


def _tree(pid: int) -> list[int]:
    """``pid`` and all its descendants (from /proc/<pid>/task/*/children)."""
    out, todo = [], [pid]
    while todo:
        p = todo.pop()
        out.append(p)
        try:
            for task in os.listdir(f"/proc/{p}/task"):
                with open(f"/proc/{p}/task/{task}/children") as f:
                    todo += [int(c) for c in f.read().split()]
        except OSError:
            pass  # exited meanwhile
    return out


def _rss_mib(pid: int) -> float:
    try:
        with open(f"/proc/{pid}/status") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return 0.0


def _fds(pid: int) -> int:
    try:
        return len(os.listdir(f"/proc/{pid}/fd"))
    except OSError:
        return 0


def sample(pid: int, t0: float) -> dict:
    """Server RSS (MiB) and open fds, summed over the serve process and its children."""
    pids = _tree(pid)
    return {"t_s": round(time.time() - t0, 2), "rss_mib": round(sum(_rss_mib(p) for p in pids), 2),
            "fds": sum(_fds(p) for p in pids), "processes": len(pids)}


def soak(base: str, items: list, concurrency: int, seconds: float, pid: int) -> dict:
    import httpx

    lock = threading.Lock()
    statuses: collections.Counter = collections.Counter()
    exceptions: collections.Counter = collections.Counter()
    lat_ok: list[float] = []
    t0 = time.time()
    deadline = time.monotonic() + seconds
    samples = [sample(pid, t0)]
    stop = threading.Event()

    def monitor():
        while not stop.wait(SAMPLE_S):
            samples.append(sample(pid, t0))

    def client(k: int):
        with httpx.Client(base_url=base, timeout=120) as c:
            i = k
            while time.monotonic() < deadline:
                img, pcd, calib = items[i % len(items)]
                i += 1
                t = time.perf_counter()
                try:
                    r = c.post("/v1/map", files={"image": ("c.jpg", img, "image/jpeg"),
                                                 "points": ("l.pcd.bin", pcd, "application/octet-stream")},
                               data={"calibration": calib})
                    dt = time.perf_counter() - t
                    with lock:
                        statuses[r.status_code] += 1
                        if r.status_code == 200:
                            lat_ok.append(dt)
                except Exception as e:  # counted, not raised: a soak reports what happened
                    with lock:
                        exceptions[type(e).__name__] += 1

    mon = threading.Thread(target=monitor, daemon=True)
    mon.start()
    wall0 = time.perf_counter()
    with ThreadPoolExecutor(concurrency) as ex:
        list(ex.map(client, range(concurrency)))
    wall = time.perf_counter() - wall0
    stop.set()
    mon.join(5)
    samples.append(sample(pid, t0))
    a = np.asarray(lat_ok) * 1e3 if lat_ok else np.full(1, np.nan)
    requests = sum(statuses.values()) + sum(exceptions.values())
    errors = {**{str(s): n for s, n in sorted(statuses.items()) if s != 200}, **dict(exceptions)}
    rss = [s["rss_mib"] for s in samples]
    return {"concurrency": concurrency, "seconds": round(wall, 1), "requests": requests, "ok": statuses[200],
            "errors": errors, "errors_total": sum(errors.values()),
            "latency_ms": {q: float(np.percentile(a, p)) for q, p in (("p50", 50), ("p95", 95), ("p99", 99))},
            "throughput_rps": statuses[200] / wall,
            "rss_mib": {"start": rss[0], "end": rss[-1], "max": max(rss)},
            "fds": {"start": samples[0]["fds"], "end": samples[-1]["fds"]},
            "loadavg_end": os.getloadavg(), "samples": samples}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--model", default="models/superfusion-long.onnx")
    ap.add_argument("--dataroot", default=None, help="simulated dataset (default: simulate 1 scene x 8)")
    ap.add_argument("--minutes", type=float, default=10.0, help="per concurrency")
    ap.add_argument("--concurrency", default="4,16", help="comma-separated client counts, run in turn")
    ap.add_argument("--max-concurrency", type=int, default=2, help="serve's --max-concurrency (its default)")
    ap.add_argument("--out", default="bench/results/soak_load.json")
    args = ap.parse_args()
    try:
        concs = [int(c) for c in args.concurrency.split(",")]
        if not concs or min(concs) < 1:
            raise ValueError
    except ValueError:
        ap.error(f"--concurrency: expected comma-separated positive integers, got {args.concurrency!r}")
    if args.minutes <= 0:
        ap.error(f"--minutes: expected a positive number, got {args.minutes}")
    from superfusion.service.main import wait_until_ready

    data = args.dataroot
    if data is None:
        from superfusion.datasets.sim.simulate import simulate

        data = tempfile.mkdtemp(prefix="sf-soak-")
        simulate(data, n_scenes=1, n_samples=8, seed=11, progress=False)
    items = [parts for _, parts in frames_and_parts(data, 8)]
    proc, base = start_serve(args.model, 1, args.max_concurrency, "ort")
    res: dict = {"model": args.model, "backend": "ort", "threads": 1, "max_concurrency": args.max_concurrency,
                 "minutes": args.minutes, "frames": len(items), "cpu": platform.processor() or platform.machine(),
                 "cores": os.cpu_count(), "loadavg_start": os.getloadavg(), "started_utc": time.strftime(
                     "%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "phases": {}}
    try:
        if not wait_until_ready(base, timeout_s=120, poll_s=0.25):
            print("serve did not become ready in 120 s", file=sys.stderr)
            return 1
        res["ready"] = sample(proc.pid, time.time())
        import httpx

        with httpx.Client(base_url=base, timeout=120) as c:  # warm-up: each frame once
            for img, pcd, calib in items:
                c.post("/v1/map", files={"image": ("c.jpg", img, "image/jpeg"), "points": ("l.pcd.bin", pcd, "x")},
                       data={"calibration": calib})
        for conc in concs:
            res["phases"][str(conc)] = soak(base, items, conc, args.minutes * 60, proc.pid)
            write_results(args.out, res, say=False)  # kept after each phase
    finally:
        proc.terminate()
        proc.wait(timeout=30)
    res["finished_utc"] = time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())
    write_results(args.out, res)
    print(f"{args.model}, backend ort, 1 thread, serve --max-concurrency {args.max_concurrency}, "
          f"{args.minutes:g} min per concurrency, {os.cpu_count()} cores")
    print("| concurrency | requests | errors | p50 ms | p95 ms | p99 ms | req/s | RSS start / end / max MiB "
          "| fds start / end |\n|---|---|---|---|---|---|---|---|---|")
    for conc, r in res["phases"].items():
        m, f, q = r["rss_mib"], r["fds"], r["latency_ms"]
        print(f"| {conc} | {r['requests']} | {r['errors_total']} | {q['p50']:.0f} | {q['p95']:.0f} | {q['p99']:.0f} "
              f"| {r['throughput_rps']:.2f} | {m['start']:.0f} / {m['end']:.0f} / {m['max']:.0f} "
              f"| {f['start']} / {f['end']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
