"""``superfusion realism``: how close a simulated dataset is to real sensor data.

    superfusion realism --real ../shared/real-nuscenes --sim data/sim --out realism/

Computes the LiDAR, camera and terrain statistics of ``superfusion.evaluation.realism``
on both dataroots, prints the table (with sim / real and a verdict per row) and writes
``realism.md``, ``realism.json``, ``realism_bev.png`` and ``realism_camera.jpg`` to --out.
"""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--real", required=True, help="a real nuScenes-format dataroot (partial tables are fine)")
    p.add_argument("--sim", required=True, help="a simulated dataroot")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--frames", type=int, default=40, help="key frames per dataroot (spread over it)")
    p.add_argument("--out", default=None, help="output folder (default: print only)")


def run(args) -> int:
    import json
    from pathlib import Path

    from superfusion.evaluation import realism
    from superfusion.runtime.files import write_atomic
    from superfusion.runtime.jsonable import jsonable

    real = realism.dataset_stats(args.real, args.version, args.frames, progress=True)
    sim = realism.dataset_stats(args.sim, args.version, args.frames, progress=True)
    rows = realism.compare(real, sim)
    table = realism.markdown(rows)
    print(f"real: {real['frames']} frames of {args.real}; simulated: {sim['frames']} frames of {args.sim}\n")
    print(table)
    fails = [r["label"] for r in rows if r["verdict"] == "FAIL"]
    print(f"\n{len(rows) - len(fails)} of {len(rows)} rows within their bands" + (f"; off: {fails}" if fails else ""))
    if args.out:
        out = Path(args.out)
        write_atomic(out / "realism.md", table + "\n", fsync=False)
        write_atomic(out / "realism.json", json.dumps(jsonable({"real": real, "sim": sim, "rows": rows}), indent=1),
                     fsync=False)
        pics = realism.pictures(args.real, args.sim, out, args.version)
        print(f"wrote {out / 'realism.md'}, {out / 'realism.json'}, " + ", ".join(str(p) for p in pics.values()))
    return 0
