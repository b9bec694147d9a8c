"""``superfusion demo``: simulate a short drive, map it with the bundled model, score it.

Everything lands under ``--out``: data/ (the drive, nuScenes format), preview/ (what the
sensors and the ground truth look like), request/ (one frame as a ready ``POST /v1/map``
request: its files and curl.sh, ``superfusion request``), maps/ (vector maps, GeoJSON,
pictures) and eval/ (score tables and the IoU-against-distance plot). The work:
``superfusion.jobs.demo.run_demo``.
"""
from __future__ import annotations

import argparse

from superfusion.jobs.demo import BUNDLED, BUNDLED_PHYSICS


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo_out", help="output folder")
    p.add_argument("--model", default=None, help=f"ONNX model (default: the bundled {BUNDLED})")
    p.add_argument("--scenes", type=int, default=1)
    p.add_argument("--samples", type=int, default=12, help="key frames per scene (2 Hz)")
    p.add_argument("--seed", type=int, default=2024, help="seed of the simulated drive (not a training seed)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    p.add_argument("--physics", type=int, default=BUNDLED_PHYSICS,
                   help=f"simulator version of the drive (default {BUNDLED_PHYSICS}, the bundled model's)")


def run(args) -> int:
    from superfusion.jobs.demo import run_demo
    from superfusion.jobs.request import curl_line

    r = run_demo(args.out, args.model, scenes=args.scenes, samples=args.samples, seed=args.seed,
                 threads=args.threads, physics=args.physics)
    data, preview, previews, model = r["data"], r["preview"], r["previews"], r["model"]
    if model is None:
        print(f"demo: no model yet ({args.model or BUNDLED} not found); the drive and its previews are in "
              f"{data} and {preview} (e.g. {previews[0] if previews else '-'}), a REST request of one "
              f"frame in {r['request']['out']}")
        return 0
    maps, ev = r["maps"], r["eval"]
    print("\ndemo: done. Look at:")
    print(f"  {preview}/        sensors and ground truth of the first {len(previews)} frames, a picture each")
    print(f"  {maps / 'render'}/   camera view + BEV of each predicted vector map")
    print(f"  {maps / 'predictions.json'}  vector maps (submission layout); GeoJSON in {maps / 'geojson'}/")
    print(f"  {maps / 'stitched'}/ the drive merged into one global map (GeoJSON + picture, scores vs GT)")
    print(f"  {ev / 'report.md'}      score tables; plot: {ev / 'iou_vs_distance.png'}")
    print(f"  {r['request']['out']}/      one frame as a REST request; with `superfusion serve --model {model}` running,\n"
          f"      send it from that folder with: {curl_line(r['request']['parts'])}")
    print(f"  the map viewer over these maps: superfusion view {maps} --dataroot {data}")
    return 0
