"""Online drive map: the cost of one frame against the drive's length.

A long synthetic drive (a winding two-lane road: two boundaries and a divider, frames
every ``--step`` m, each frame's elements = the road inside its 90 m x 30 m patch, moved
sideways by a little noise, plus one false divider piece) is added frame by frame

- ``memory``: to a ``postprocess.drive_map.DriveMap`` (add + refresh), all tiles in memory;
- ``store``: through ``service.drives.DriveStore.add_frame`` (add, refresh, the commit to
  disk), at most ``--resident-tiles`` tiles per drive in memory, the rest on disk;

and per-frame time (median of the 10 frames up to the checkpoint), the process's RSS after
it, the tiles so far, and the time to read the whole map (``elements()``: grows with the
map, as any read of the whole map must) are recorded at frames 10, 100, 1000 (and every
power of ten up to ``--frames``). Synthetic MapPredictions, not the network (its cost per
frame does not depend on the drive). Run on one core:
``OMP_NUM_THREADS=1 .venv/bin/python bench/drive.py``. Writes bench/results/drive.json.
Measures only; asserts nothing.
"""
from __future__ import annotations

import argparse
import os
import platform
import tempfile
import time

for _v in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")

import cv2  # noqa: E402
import numpy as np  # noqa: E402
from _results import write_results  # noqa: E402

from superfusion.postprocess.drive_map import DriveMap  # noqa: E402
from superfusion.runtime.grid import X_RANGE, Y_RANGE, BEVGrid  # noqa: E402
from superfusion.runtime.types import MapElement, MapPrediction  # noqa: E402


def _rss_mb() -> float:
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


class Road:
    """A gently winding road in global metres, sampled every metre: centre line, heading
    (between about 16 and 23 degrees, so that each frame's box on the lattice, and
    with it the tiles it touches, is about the same size all along the drive)."""

    def __init__(self, length_m: float, seed: int = 0):
        s = np.arange(0.0, length_m + 200.0)
        rng = np.random.default_rng(seed)
        k = sum(a * np.sin(2 * np.pi * s / w + p) for a, w, p in
                zip(rng.uniform(0.0002, 0.0006, 3), rng.uniform(300, 900, 3), rng.uniform(0, 6, 3)))
        self.heading = np.cumsum(k) + 0.4  # curvature integrated (1 m steps)
        self.centre = np.cumsum(np.stack([np.cos(self.heading), np.sin(self.heading)], 1), axis=0) + [500.0, 800.0]
        normal = np.stack([-np.sin(self.heading), np.cos(self.heading)], 1)
        self.lines = [(3, self.centre + 5.0 * normal), (3, self.centre - 5.0 * normal), (1, self.centre)]

    def pose(self, s: float) -> np.ndarray:
        i = int(round(s))
        T = np.eye(4)
        c, sn = np.cos(self.heading[i]), np.sin(self.heading[i])
        T[:2, :2] = [[c, -sn], [sn, c]]
        T[:2, 3] = self.centre[i]
        return T

    def frame(self, token: str, s: float, rng) -> MapPrediction:
        T = self.pose(s)
        i0, i1 = max(0, int(s) - 40), int(s) + 140
        els = []
        for cls, line in self.lines:
            xy = (line[i0:i1] - T[:2, 3]) @ T[:2, :2]
            xy = xy[(xy[:, 0] >= X_RANGE[0]) & (xy[:, 0] < X_RANGE[1]) & (xy[:, 1] >= Y_RANGE[0]) & (xy[:, 1] < Y_RANGE[1])]
            if len(xy) >= 4:
                els.append(MapElement(cls, xy[1:-1] + [0.0, rng.normal(0, 0.15)], 0.9))
        x0, y0 = rng.uniform(10, 80), rng.uniform(-12, 12)
        els.append(MapElement(1, np.array([[x0, y0], [x0 + 4, y0 + rng.uniform(-1, 1)]]), 0.5))
        return MapPrediction(token, els, T)


def run(mode: str, n: int, step: float, resident: int, grid: BEVGrid) -> dict:
    road = Road(n * step + 100)
    rng = np.random.default_rng(1)
    checkpoints = sorted({c for c in (10, 100, 1000, 5000, 10000) if c <= n} | {n})
    times, out = [], []
    tmp = tempfile.TemporaryDirectory(prefix="bench_drive_")
    if mode == "store":
        from superfusion.service.drives import DriveLimits, DriveStore

        store = DriveStore(tmp.name, grid, DriveLimits(max_frames=n + 1, max_tiles=100_000, resident_tiles=resident))
        drive = store.create()
        m = None
    else:
        m = DriveMap(grid)
    rss0 = _rss_mb()
    for i in range(n):
        pred = road.frame(f"f{i:06d}", i * step, rng)
        t0 = time.perf_counter()
        if mode == "store":
            store.add_frame(drive, pred)
        else:
            assert m is not None
            m.add(pred)
            m.refresh()
        times.append(time.perf_counter() - t0)
        if i + 1 in checkpoints:
            t1 = time.perf_counter()
            if mode == "store":
                with store.reading(drive) as (dm, _):
                    els, tiles = dm.elements(), len(dm.known)
            else:
                assert m is not None
                els, tiles = m.elements(), len(m.known)
            read_ms = (time.perf_counter() - t1) * 1e3
            w = np.array(times[-10:]) * 1e3
            row = {"frame": i + 1, "frame_ms_median_last10": round(float(np.median(w)), 2),
                   "frame_ms_max_last10": round(float(w.max()), 2), "rss_mb": round(_rss_mb(), 1),
                   "rss_growth_mb": round(_rss_mb() - rss0, 1), "tiles": tiles, "elements": len(els),
                   "read_whole_map_ms": round(read_ms, 1), "drive_km": round((i + 1) * step / 1000, 2)}
            if mode == "store":
                row["disk_mb"] = round(sum(f.stat().st_size for f in __import__("pathlib").Path(tmp.name).rglob("*")
                                           if f.is_file()) / 2**20, 1)
            print(mode, row, flush=True)
            out.append(row)
    tmp.cleanup()
    return {"mode": mode, "frames": n, "step_m": step, "checkpoints": out,
            "frame_ms_median_all": round(float(np.median(times)) * 1e3, 2)}


def main() -> None:
    ap = argparse.ArgumentParser(description="online drive map: per-frame cost against drive length")
    ap.add_argument("--frames", type=int, default=1000)
    ap.add_argument("--step", type=float, default=5.0, help="metres between frames (2 Hz key frames at 36 km/h)")
    ap.add_argument("--resident-tiles", type=int, default=32)
    ap.add_argument("--modes", default="store,memory")
    ap.add_argument("--json", default="bench/results/drive.json")
    a = ap.parse_args()
    cv2.setNumThreads(1)
    grid = BEVGrid(0.5)  # the small / long presets' grid; the drive map's cells are 0.25 m
    out = {"what": "per-frame cost of the online drive map against drive length (bench/drive.py)",
           "machine": platform.processor() or platform.machine(), "cpus": os.cpu_count(),
           "loadavg_start": os.getloadavg(), "grid": "90 m x 30 m frames, drive map 0.25 m cells, 64 m tiles",
           "runs": [run(mode, a.frames, a.step, a.resident_tiles, grid) for mode in a.modes.split(",")]}
    write_results(a.json, out)


if __name__ == "__main__":
    main()
