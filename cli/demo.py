"""``superfusion demo``: simulate a short drive, map it with the bundled model, score it.

Everything lands under ``--out``: data/ (the drive, nuScenes format), preview/ (what the
sensors and the ground truth look like), request/ (one frame as a ready ``POST /v1/map``
request: its files and curl.sh, ``superfusion request``), maps/ (vector maps, GeoJSON,
pictures) and eval/ (score tables and the IoU-against-distance plot).
"""
from __future__ import annotations

import argparse
from pathlib import Path

BUNDLED = "models/superfusion-long.onnx"
#: the simulator version the bundled model was trained on (benchmarks/sim-v2.json): the demo
#: drive is made with it, so the demo shows the model on the data it was built for
BUNDLED_PHYSICS = 2


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", default="demo_out", help="output folder")
    p.add_argument("--model", default=None, help=f"ONNX model (default: the bundled {BUNDLED})")
    p.add_argument("--scenes", type=int, default=1)
    p.add_argument("--samples", type=int, default=12, help="key frames per scene (2 Hz)")
    p.add_argument("--seed", type=int, default=2024, help="seed of the simulated drive (not a training seed)")
    p.add_argument("--threads", type=int, default=2, help="onnxruntime threads")
    p.add_argument("--physics", type=int, default=BUNDLED_PHYSICS,
                   help=f"simulator version of the drive (default {BUNDLED_PHYSICS}, the bundled model's)")


def bundled_model() -> Path | None:
    for base in (Path.cwd(), Path(__file__).resolve().parents[1]):
        if (base / BUNDLED).is_file():
            return base / BUNDLED
    return None


def run(args) -> int:
    from superfusion.datasets.preview import write_previews
    from superfusion.datasets.sim.simulate import simulate

    out = Path(args.out)
    data = out / "data"
    version = "v1.0-mini"
    if not (data / version / "sample.json").is_file():
        print(f"demo: simulating {args.scenes} scene(s) x {args.samples} key frames (seed {args.seed}) -> {data}")
        simulate(data, version, n_scenes=args.scenes, n_samples=args.samples, seed=args.seed, physics=args.physics)
    else:
        print(f"demo: reusing the simulated drive in {data}")
    previews = write_previews(data, version, out / "preview", max_samples=3)
    model = Path(args.model) if args.model else bundled_model()
    from .request import DEFAULT_SWEEPS, curl_line, model_sweeps, write_request

    sweeps = model_sweeps(model) if model is not None and model.is_file() else DEFAULT_SWEEPS
    req = write_request(data, out / "request", version=version, sweeps=sweeps)
    if model is None or not model.is_file():
        print(f"demo: no model yet ({args.model or BUNDLED} not found); the drive and its previews are in "
              f"{data} and {out / 'preview'} (e.g. {previews[0] if previews else '-'}), a REST request of one "
              f"frame in {out / 'request'}")
        return 0
    from .batch import predict_dataset
    from .evaluate import evaluate_predictions

    maps = out / "maps"
    predict_dataset(data, model, maps, version=version, threads=args.threads, render=True, stitch=True)
    evaluate_predictions(maps / "predictions.json", data, version=version, out=out / "eval")
    print("\ndemo: done. Look at:")
    print(f"  {out / 'preview'}/        sensors and ground truth of the first {len(previews)} frames, a picture each")
    print(f"  {maps / 'render'}/   camera view + BEV of each predicted vector map")
    print(f"  {maps / 'predictions.json'}  vector maps (submission layout); GeoJSON in {maps / 'geojson'}/")
    print(f"  {maps / 'stitched'}/ the drive merged into one global map (GeoJSON + picture, scores vs GT)")
    print(f"  {out / 'eval' / 'report.md'}      score tables; plot: {out / 'eval' / 'iou_vs_distance.png'}")
    print(f"  {out / 'request'}/      one frame as a REST request; with `superfusion serve --model {model}` running,\n"
          f"      send it from that folder with: {curl_line(req['parts'])}")
    print(f"  the map viewer over these maps: superfusion view {maps} --dataroot {data}")
    return 0
