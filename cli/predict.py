"""``superfusion predict``: batch offline map generation over a nuScenes-format dataset.

Layout of ``--out``:
  samples/<token>.json     one frame's vector map (written atomically, the resume unit)
  predictions.json         submission layout (SuperFusion / HDMapNet) of every sample done
  geojson/<scene>.geojson  each scene's frames in global coordinates
  render/<token>.png       camera view + BEV pictures (with --render)
  stitched/<scene>.geojson each scene's frames merged into ONE map in global coordinates,
                           with the ego path and poses (with --stitch; postprocess.stitch)
  stitched/<scene>.png     that map, north up, over the GT map where the dataset has one
  stitched/scores.json     the merged maps against the GT map (evaluation.stitched)
  summary.json             what was run (deterministic: no timings)
Resumable: samples whose file exists are skipped, so a rerun after a crash (even kill -9)
finishes the rest and leaves the same files as an uninterrupted run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

_STATE: dict = {}


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", required=True, help="nuScenes-format dataset folder")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--model", required=True, help="the .onnx model")
    p.add_argument("--out", required=True, help="output folder (created; reused to resume)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--split", help="official split name (mini_val, val, ...) or a text file of scene names")
    g.add_argument("--scenes", nargs="+", help="scene names")
    p.add_argument("--workers", type=int, default=1, help="worker processes, one model each")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime threads per worker")
    p.add_argument("--render", action="store_true", help="write PNG pictures per sample")
    p.add_argument("--limit", type=int, default=None, help="at most this many samples")
    p.add_argument("--stitch", action="store_true",
                   help="also merge each scene's frames into one global map (stitched/)")
    p.add_argument("--stitch-resolution", type=float, default=None,
                   help="cell size of the merged map in metres (default: the model's grid, at most 0.25)")
    p.add_argument("--stitch-min-share", type=float, default=0.3,
                   help="share of the frames that saw a cell which must agree on its class")
    p.add_argument("--ablate", choices=("camera", "lidar"), default=None,
                   help="test-time modality check: predict with an all-black camera image or without LiDAR "
                        "points (use a fresh --out)")


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write a file so that a crash leaves either the old file or the whole new one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    with open(tmp, "wb") as f:
        f.write(data.encode() if isinstance(data, str) else data)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def dumps(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


def _init(dataroot, version, model, threads, render, out, ablate=None):
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime.engine import Engine
    from superfusion.service.pipeline import MapPipeline

    engine = Engine(model, threads=threads)
    _STATE.update(reader=NuScenesReader(dataroot, version), pipeline=MapPipeline(engine), engine=engine,
                  render=render, out=Path(out), ablate=ablate)


def _work(token: str) -> tuple[str, dict]:
    from superfusion.postprocess.formats import to_submission

    reader, pipeline, out = _STATE["reader"], _STATE["pipeline"], _STATE["out"]
    from superfusion.runtime.preprocess import ablate

    frame = ablate(reader.frame(token, sweeps=_STATE["engine"].sweeps), _STATE.get("ablate"))
    pred, _ = pipeline.predict(frame)
    g = pipeline.grid
    record = {"token": token, "scene": frame.scene, "ego_pose": frame.ego_pose.round(6).tolist(),
              "grid": [g.resolution, g.xmin, g.xmax, g.ymin, g.ymax],
              "results": to_submission([pred])["results"].get(token, [])}
    if _STATE["render"]:
        import cv2

        from superfusion.service.render import encode_png, render_bev, render_camera

        gt = reader.map_elements(token)
        cam = render_camera(frame, pred.elements, width=800)
        bev = render_bev(pred.elements, pipeline.grid, scale=int(cam.shape[0] / 90) or 1, frame=frame, gt=gt)
        h = max(cam.shape[0], bev.shape[0])
        pad = lambda im: cv2.copyMakeBorder(im, 0, h - im.shape[0], 0, 0, cv2.BORDER_CONSTANT)
        write_atomic(out / "render" / f"{token}.png", encode_png(cv2.hconcat([pad(cam), pad(bev)])))
    write_atomic(out / "samples" / f"{token}.json", dumps(record))
    return token, pred.timings_ms


def run(args) -> int:
    from tqdm import tqdm

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime.errors import ModelError

    if not os.path.isfile(args.model):
        raise ModelError(f"--model: no such file {args.model!r}")
    out = Path(args.out)
    reader = NuScenesReader(args.dataroot, args.version)
    tokens = reader.sample_tokens(split=args.split, scenes=args.scenes)
    if args.limit is not None:
        tokens = tokens[: args.limit]
    check_ablation(out, args.ablate)
    todo = [t for t in tokens if not (out / "samples" / f"{t}.json").is_file()]
    print(f"predict: {len(tokens)} samples, {len(tokens) - len(todo)} already done, {len(todo)} to go -> {out}")
    if args.ablate:
        print(f"predict: --ablate {args.ablate}: every frame without its {args.ablate} "
              f"({'an all-black image' if args.ablate == 'camera' else 'no LiDAR points'})")
    init = (args.dataroot, args.version, args.model, args.threads, args.render, str(out), args.ablate)
    timings: list[dict] = []
    t0 = time.perf_counter()
    if todo:
        if args.workers <= 1:
            _init(*init)
            results = map(_work, todo)
            for _, tm in tqdm(results, total=len(todo), unit="frame", file=sys.stderr):
                timings.append(tm)
        else:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            with ProcessPoolExecutor(args.workers, mp_context=mp.get_context("spawn"), initializer=_init,
                                     initargs=init) as ex:
                for _, tm in tqdm(ex.map(_work, todo, chunksize=2), total=len(todo), unit="frame", file=sys.stderr):
                    timings.append(tm)
    wall = time.perf_counter() - t0
    scenes = write_outputs(out, tokens, args)
    if args.stitch:
        write_stitched(out, scenes, args, reader)
    if timings:
        import numpy as np

        stages = sorted({k for t in timings for k in t})
        med = {k: float(np.median([t[k] for t in timings if k in t])) for k in stages}
        print("median ms per stage: " + ", ".join(f"{k} {v:.1f}" for k, v in med.items()))
        print(f"{len(timings)} frames in {wall:.1f} s ({len(timings) / wall:.2f} frames/s)")
    print(f"wrote {out / 'predictions.json'} and {out / 'geojson'}/")
    return 0


def check_ablation(out: Path, ablate: str | None) -> None:
    """Refuse to resume into an --out written with another --ablate (the sample files of
    the two runs would mix)."""
    from superfusion.runtime.errors import InputError

    summary = out / "summary.json"
    if summary.is_file():
        try:
            before = json.loads(summary.read_text()).get("ablate")
        except (OSError, ValueError):
            return
        if before != ablate:
            raise InputError("--ablate", f"the setting {out} was written with ({before!r}); use a fresh --out",
                             repr(ablate))


def write_outputs(out: Path, tokens: list[str], args) -> dict[str, list]:
    """The aggregate files, rebuilt from the per-sample files (so a resumed run equals
    an uninterrupted one). Returns {scene: [(record, prediction with its ego pose)]}."""
    import numpy as np

    from superfusion.postprocess.formats import from_submission, to_geojson

    records = [json.loads((out / "samples" / f"{t}.json").read_text()) for t in tokens]
    ablated = getattr(args, "ablate", None)
    submission = {
        "meta": {"use_camera": ablated != "camera", "use_lidar": ablated != "lidar", "use_radar": False,
                 "use_map": False, "use_external": False, "model": os.path.basename(args.model),
                 **({"ablate": ablated} if ablated else {})},
        "results": {r["token"]: r["results"] for r in records},
    }
    write_atomic(out / "predictions.json", dumps(submission))
    by_scene: dict[str, list] = {}
    for r in records:
        pred = from_submission({"results": {r["token"]: r["results"]}})[0]
        pred.ego_pose = np.asarray(r["ego_pose"])
        by_scene.setdefault(r["scene"], []).append((r, pred))
    for scene, frames in by_scene.items():
        features = []
        for r, pred in frames:
            for f in to_geojson(pred, frame="global")["features"]:
                f["properties"]["sample_token"] = r["token"]
                features.append(f)
        write_atomic(out / "geojson" / f"{scene}.geojson", dumps({"type": "FeatureCollection", "features": features}))
    write_atomic(out / "summary.json", dumps({"samples": len(tokens), "scenes": sorted(by_scene),
                                              "dataroot": os.path.abspath(args.dataroot), "version": args.version,
                                              "ablate": ablated}))
    return by_scene


def write_stitched(out: Path, scenes: dict[str, list], args, reader) -> dict:
    """Merge each scene's frames (``write_outputs``' result) into one map; GeoJSON and a
    picture per scene, and scores against the GT map where the dataset has one."""
    import numpy as np

    from superfusion.evaluation.stitched import agreement_table, map_agreement
    from superfusion.postprocess.stitch import stitch
    from superfusion.runtime.errors import DatasetError
    from superfusion.runtime.grid import BEVGrid
    from superfusion.service.render import encode_png, render_stitched

    scores = {}
    for scene, frames in sorted(scenes.items()):
        first = frames[0][0]
        preds = [p for _, p in frames]
        grid = BEVGrid(*first["grid"])
        t0 = time.perf_counter()
        m = stitch(preds, grid, resolution=args.stitch_resolution, min_share=args.stitch_min_share)
        ms = (time.perf_counter() - t0) * 1e3
        write_atomic(out / "stitched" / f"{scene}.geojson", dumps(m.to_geojson(scene)))
        gt = None
        try:
            o, g = m.origin, m.grid
            gt = reader.map_expansion(reader.location(first["token"])).elements_in_patch(
                np.eye(4), (o[0], o[0] + g.xmax, o[1], o[1] + g.ymax))
        except DatasetError as e:  # no map expansion for this location: picture without GT
            print(f"{scene}: no GT map ({e}); stitched map not scored")
        img = render_stitched(m, gt, title=f"{scene}: {len(preds)} frames merged")
        write_atomic(out / "stitched" / f"{scene}.png", encode_png(img))
        line = f"{scene}: {len(preds)} frames -> {len(m.elements)} polylines ({ms:.0f} ms)"
        if gt is not None:
            scores[scene] = map_agreement(m, gt)
            f1 = scores[scene]["mean"]["f1"]
            line += f", F1 @1 m vs GT {100 * f1:.1f} %" if f1 is not None else ""
        print(line)
    if scores:
        write_atomic(out / "stitched" / "scores.json", dumps(scores))
        if len(scores) == 1:
            print(agreement_table(next(iter(scores.values()))))
    print(f"wrote {out / 'stitched'}/")
    return scores
