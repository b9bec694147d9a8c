"""Batch map generation over a nuScenes-format dataset, as a library function
(``predict_dataset``); ``superfusion predict`` and ``superfusion demo`` call it.

Layout of ``out``:
  samples/<token>.json     one frame's vector map (written atomically, the resume unit)
  predictions.json         submission layout (SuperFusion / HDMapNet) of every sample done
  geojson/<scene>.geojson  each scene's frames in global coordinates: WGS84 longitude /
                           latitude where the map location is known (``crs="local"``:
                           nuScenes map metres)
  render/<token>.png       camera view + BEV pictures (with ``render``)
  stitched/<scene>.geojson each scene's frames merged into ONE map in global coordinates,
                           with the ego path and poses (with ``stitch``; postprocess.stitch)
  stitched/<scene>.png     that map, north up, over the GT map where the dataset has one
  stitched/scores.json     the merged maps against the GT map (evaluation.stitched)
  summary.json             what was run (deterministic: no timings)
Resumable: samples whose file exists are skipped, so a rerun after a crash (even kill -9)
finishes the rest and leaves the same files as an uninterrupted run.

Engines (where the per-frame work runs; the files are the same, byte for byte):
  local  in this process (workers <= 1) or in ``workers`` spawned processes
  ray    a Ray Data actor pool of ``workers`` actors (the optional ``ray`` extra), on a Ray
         started for the run on this machine or on an existing cluster (``address``). The
         actors write the sample files themselves, so on a cluster every node must see the
         dataroot, the model and ``out`` at the same absolute paths (a shared filesystem)
         and have superfusion installed.
The driver (this process) always writes the aggregate files from the sample files.

This is a job (``superfusion.jobs``): it joins the reader (datasets), the frame pipeline
and the renderers (postprocess), stitching (postprocess) and the stitched-map scores
(evaluation), and it never imports the web service (docs/design.md).
"""
from __future__ import annotations

import contextlib
import json
import logging
import os
import sys
import time
import traceback
from pathlib import Path

from superfusion.runtime import registry
from superfusion.runtime.files import safe_name, write_atomic

_STATE: dict = {}


def _dumps(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"))


#: frames of the dataset that ``--backend auto``'s trial runs on (the first ones of the
#: whole sample list, not of what is left to do, so a resumed run chooses the same backend)
AUTO_TRIAL_FRAMES = 3  # (broken ones among them are left out)


def _engine(reader, model, threads, backend="auto", trial_tokens=(), backend_cache=None):
    """The run's engine: ``backend`` as the command line names it; ``auto``'s trial runs on
    the samples ``trial_tokens`` (read only when the trial runs: not when its choice comes
    from ``backend_cache``, a folder or None for no cache)."""
    from superfusion.runtime.engine import Engine

    def trial_frames(config):
        from superfusion.runtime.errors import DatasetError
        from superfusion.runtime.public import reader_options

        sweeps = max(0, int(config.lidar_sweeps) - 1)
        options = reader_options(config)
        frames = []
        for t in trial_tokens:
            try:
                frames.append(reader.frame(t, sweeps=sweeps, skip_missing_sweeps=True, **options))
            except DatasetError:  # a broken sample: the batch reports it; the trial does without it
                pass
        return frames or None

    return Engine(model, threads=threads, backend=backend,
                  auto_frames=trial_frames if backend == "auto" else None,
                  auto_cache=backend_cache if backend == "auto" else None)


def _init(dataroot, version, model, threads, render, out, ablate=None, backend="auto", trial_tokens=(),
          backend_cache=None):
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.postprocess.pipeline import MapPipeline

    reader = NuScenesReader(dataroot, version)
    engine = _engine(reader, model, threads, backend, trial_tokens, backend_cache)
    _STATE.update(reader=reader, pipeline=MapPipeline(engine), engine=engine,
                  render=render, out=Path(out), ablate=ablate)




def _backend_line(engine) -> str:
    """predict's line saying which backend runs, and for ``auto`` what it chose and why."""
    from superfusion.runtime.engine import describe_auto

    trial = engine.auto_trial
    return f"predict: inference on {engine.backend}" + (f"; {describe_auto(trial)}" if trial else "")


def _work(token: str, read=None) -> tuple[str, dict | None, list[str], str | None]:
    """One sample; a sample whose files are broken (truncated LiDAR or image) is reported
    (4th item) and skipped, not fatal for the batch, and has no sample file afterwards.
    ``read``: a function giving the sample's ``_read`` result (e.g. a read-ahead's), instead
    of reading it here."""
    from superfusion.runtime.errors import DatasetError

    try:
        tm, warns = _work_one(token, read)
    except DatasetError as e:
        return token, None, [], str(e)
    return token, tm, warns, None


def _read(token: str):
    """Stage one of a sample: its frame (read and decoded) and the network's inputs."""
    from superfusion.runtime.preprocess import ablate

    engine = _STATE["engine"]
    t0 = time.perf_counter()
    frame = ablate(_STATE["reader"].frame(token, sweeps=engine.sweeps, skip_missing_sweeps=True,
                                          **engine.frame_options), _STATE.get("ablate"))
    t1 = time.perf_counter()
    inputs = engine.prepare(frame)
    return frame, (inputs, {"decode": (t1 - t0) * 1e3, "preprocess": (time.perf_counter() - t1) * 1e3})


def _work_prefetched(todo: list[str]):
    """``_work`` of every token, in order, with the next sample's reading and preprocessing
    (``_read``) running in a thread while this one's network runs: the decoders, numpy and
    both runtimes release the GIL, so on two cores a 1-thread engine hides most of a
    frame's decode and preprocess behind the previous frame's inference."""
    from concurrent.futures import ThreadPoolExecutor

    if not todo:
        return
    with ThreadPoolExecutor(1, thread_name_prefix="predict-read") as ex:
        nxt = ex.submit(_read, todo[0])
        try:
            for i, token in enumerate(todo):
                cur = nxt
                if i + 1 < len(todo):
                    nxt = ex.submit(_read, todo[i + 1])
                yield _work(token, cur.result)  # a broken sample's error comes out of result()
        finally:
            nxt.cancel()


def _work_one(token: str, read=None) -> tuple[dict, list[str]]:
    from superfusion.postprocess.formats import submission_results
    from superfusion.runtime.errors import DatasetError

    reader, pipeline, out = _STATE["reader"], _STATE["pipeline"], _STATE["out"]
    frame, prepared = read() if read is not None else _read(token)
    pred = pipeline.predict(frame, prepared=prepared)
    g = pipeline.grid
    pose = frame.ego_pose
    try:
        location = reader.location(token)
    except (DatasetError, KeyError):  # partial tables without a log: GeoJSON stays in map metres
        location = None
    record = {"token": token, "scene": frame.scene, "location": location,
              "ego_pose": None if pose is None else pose.round(6).tolist(),
              "grid": [g.resolution, g.xmin, g.xmax, g.ymin, g.ymax],
              "results": submission_results(pred)}
    if pred.warnings:
        record["warnings"] = pred.warnings
    if _STATE["render"]:
        import cv2

        from superfusion.postprocess.render import encode_png, render_bev, render_camera

        try:
            gt = reader.map_elements(token)
        except DatasetError:  # no map expansion (e.g. real sensor data without maps): no GT overlay
            gt = None
        cam = render_camera(frame, pred.elements, width=800)
        ahead_scale = int(cam.shape[0] / (pipeline.grid.xmax - pipeline.grid.xmin)) or 1  # px per metre
        bev = render_bev(pred.elements, pipeline.grid, scale=ahead_scale, frame=frame, gt=gt)
        h = max(cam.shape[0], bev.shape[0])
        pad = lambda im: cv2.copyMakeBorder(im, 0, h - im.shape[0], 0, 0, cv2.BORDER_CONSTANT)
        write_atomic(out / "render" / f"{safe_name(token)}.png", encode_png(cv2.hconcat([pad(cam), pad(bev)])))
    write_atomic(out / "samples" / f"{safe_name(token)}.json", _dumps(record))
    return pred.timings_ms, pred.warnings


def predict_dataset(dataroot: str | Path, model: str | Path, out: str | Path, version: str = "v1.0-mini",
                    split: str | None = None, scenes: list[str] | None = None, workers: int = 1, threads: int = 1,
                    render: bool = False, limit: int | None = None, stitch: bool = False,
                    stitch_resolution: float | None = None, stitch_min_share: float = 0.3,
                    ablate: str | None = None, crs: str = "wgs84", progress: bool = True, log=print,
                    engine: str = "local", address: str | None = None, backend: str = "auto",
                    backend_cache: str | Path | None = None) -> dict:
    """Map every sample of a nuScenes-format dataset (or a split / scenes of it) with an
    ONNX model and write the outputs of the module docstring under ``out``. Resumable:
    samples already written are skipped, and a rerun after a crash leaves the same files
    as an uninterrupted run. GeoJSON is WGS84 longitude / latitude (``crs="wgs84"``, where the
    map location is known) or map metres (``crs="local"``). ``engine`` "local" runs the frames in this
    process or ``workers`` processes, "ray" on ``workers`` Ray actors (one model each, ``threads``
    onnxruntime threads each) of a Ray started here and stopped afterwards, or of the running
    cluster at ``address`` (the module docstring says what its nodes must share). ``backend``
    "auto" keeps its choice in ``backend_cache`` (``runtime.engine.backend_cache_dir``: a
    folder, "off", or None for the user's cache folder); with several workers or Ray it is
    made once, here, and every worker runs the backend chosen (one backend per run). Returns
    {"samples", "done_before", "frames_per_s", "median_ms" (per stage), "scenes", "stitch_scores"
    (with ``stitch``)}."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.postprocess.formats import check_crs
    from superfusion.runtime.errors import InputError, ModelError
    from superfusion.runtime.preprocess import ABLATIONS

    if not os.path.isfile(model):
        raise ModelError(f"--model: no such file {str(model)!r}")
    if ablate is not None and ablate not in ABLATIONS:
        raise InputError("ablate", f"one of {ABLATIONS}", repr(ablate))
    check_engine(engine, address)
    check_crs(crs)
    out = Path(out)
    reader = NuScenesReader(dataroot, version)
    tokens = reader.sample_tokens(split=split, scenes=scenes)
    if limit is not None:
        tokens = tokens[:limit]
    todo = _resume(out, tokens, ablate, log)
    from superfusion.runtime.engine import backend_cache_dir

    cache = backend_cache_dir(backend_cache)
    trial_tokens = tuple(tokens[:AUTO_TRIAL_FRAMES])
    if todo and backend == "auto" and (engine == "ray" or workers > 1):
        # the workers must not each choose (by their own timings, against each other)
        chooser = _engine(reader, os.path.abspath(model), threads, backend, trial_tokens, cache)
        log(_backend_line(chooser))
        backend = registry.get(chooser.backend).cli  # the command line's name, what the workers are given
        del chooser
    # absolute paths: a Ray worker does not run in this process's working directory
    init = (os.path.abspath(dataroot), version, os.path.abspath(model), threads, render, os.path.abspath(out),
            ablate, backend, trial_tokens, None if cache is None else str(cache))
    timings, warned, failed, wall = _run_samples(engine, todo, init, workers, address, progress, log)
    done = [t for t in tokens if t not in failed]
    by_scene = write_outputs(out, done, str(dataroot), version, str(model), ablate, crs, failed)
    summary: dict = {"samples": len(tokens), "done_before": len(tokens) - len(todo), "scenes": sorted(by_scene),
                     "warnings": warned, "failed": failed}
    if stitch:
        summary["stitch_scores"] = write_stitched(out, by_scene, reader, stitch_resolution, stitch_min_share, log,
                                                  crs=crs)
    if timings:
        summary.update(_speed(timings, wall, log))
    log(f"wrote {out / 'predictions.json'} and {out / 'geojson'}/")
    return summary


def _resume(out: Path, tokens: list[str], ablate: str | None, log) -> list[str]:
    """The samples of ``tokens`` still to map into ``out``: what an interrupted run left
    half-written (temporary files, corrupt sample files) is removed first, and an ``out``
    written with another ``ablate`` refused."""
    check_ablation(out, ablate)
    stale = remove_stale_temporaries(out)
    if stale:
        log(f"predict: removed {stale} temporary file(s) an interrupted run left in {out}")
    for bad, why in remove_corrupt_samples(out, tokens):
        log(f"predict: {bad} is corrupt ({why}); that sample is done again")
    todo = [t for t in tokens if not (out / "samples" / f"{safe_name(t)}.json").is_file()]
    log(f"predict: {len(tokens)} samples, {len(tokens) - len(todo)} already done, {len(todo)} to go -> {out}")
    if ablate:
        log(f"predict: --ablate {ablate}: every frame without its {ablate} "
            f"({'an all-black image' if ablate == 'camera' else 'no LiDAR points'})")
    return todo


def _run_samples(engine: str, todo: list[str], init: tuple, workers: int, address: str | None, progress: bool,
                 log) -> tuple[list[dict], dict[str, int], dict[str, str], float]:
    """Map the samples of ``todo`` on the chosen engine (``_results``), with a progress bar;
    returns (the timings of each mapped sample, {warning: frames}, {failed token: why} in
    ``todo``'s order, wall seconds), having logged the warnings and the failures."""
    from tqdm import tqdm

    timings: list[dict] = []
    warned: dict[str, int] = {}
    failed: dict[str, str] = {}
    t0 = time.perf_counter()
    if todo:
        with _results(engine, todo, init, workers, address, log) as results:
            for tok, tm, warns, err in tqdm(results, total=len(todo), unit="frame", file=sys.stderr,
                                            disable=not progress):
                _collect(tok, tm, warns, err, timings, warned, failed)
        failed = {t: failed[t] for t in todo if t in failed}  # the Ray engine returns samples in any order
    wall = time.perf_counter() - t0
    for w, n in sorted(warned.items()):
        log(f"predict: warning on {n} of {len(todo)} frames: {w}")
    for tok, err in failed.items():
        log(f"predict: skipped sample {tok}: {err}")
    return timings, warned, failed, wall


def _speed(timings: list[dict], wall: float, log) -> dict:
    """{"median_ms" (per stage), "frames_per_s"} of the mapped samples, logged in two lines."""
    import numpy as np

    stages = sorted({k for t in timings for k in t})
    med = {k: float(np.median([t[k] for t in timings if k in t])) for k in stages}
    log("median ms per stage: " + ", ".join(f"{k} {v:.1f}" for k, v in med.items() if "." not in k))
    log(f"{len(timings)} frames in {wall:.1f} s ({len(timings) / wall:.2f} frames/s)")
    return {"median_ms": med, "frames_per_s": len(timings) / wall}


ENGINES = ("local", "ray")


def check_engine(engine: str, address: str | None) -> None:
    """Refuse an unknown engine, an ``address`` without the Ray engine, and the Ray engine
    where Ray Data is not installed (it is the optional ``ray`` extra)."""
    from superfusion.runtime.errors import InputError

    if engine not in ENGINES:
        raise InputError("--engine", f"one of {ENGINES}", repr(engine))
    if address is not None and engine != "ray":
        raise InputError("--address", "--engine ray alongside it (it names the Ray cluster to run on)",
                         f"{address!r} with --engine {engine}")
    if engine == "ray":
        try:
            import ray.data  # noqa: F401
        except ImportError:
            from superfusion.runtime.errors import MissingExtraError

            raise MissingExtraError("ray", "ray", "--engine ray") from None


@contextlib.contextmanager
def _results(engine: str, todo: list[str], init: tuple, workers: int, address: str | None, log):
    """An iterator of ``_work``'s (token, timings, warnings, error) for every sample of
    ``todo`` from the chosen engine; the workers are gone when the block ends, also on an
    error or KeyboardInterrupt."""
    if engine == "ray":
        with _ray_session(address, workers, log):
            rows = _ray_results(todo, init, workers)
            try:
                yield rows
            finally:
                rows.close()
    elif workers <= 1:
        _init(*init)
        log(_backend_line(_STATE["engine"]))
        rows = _work_prefetched(todo)
        try:
            yield rows
        finally:
            rows.close()
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"), initializer=_init,
                                 initargs=init) as ex:
            yield ex.map(_work, todo, chunksize=2)


@contextlib.contextmanager
def _ray_session(address: str | None, workers: int, log):
    """Ray for the block: the cluster at ``address``, else a local Ray with ``workers`` CPUs
    and no dashboard, started here and shut down (all its processes) when the block ends.
    A Ray the caller already initialised is used as it is and left running. Ray's own
    logging is kept off the console (worker output, Ray Data's progress and INFO lines)."""
    import ray

    from superfusion.runtime.errors import InputError

    started = not ray.is_initialized()
    data_log = logging.getLogger("ray.data")
    level = data_log.level
    try:
        if started:
            quiet = {"log_to_driver": False, "logging_level": logging.WARNING}
            if address is None:
                ray.init(address="local", num_cpus=max(1, workers), include_dashboard=False, **quiet)
            else:
                try:
                    ray.init(address=address, **quiet)
                except (ConnectionError, ValueError, RuntimeError) as e:
                    raise InputError("--address", "a running Ray cluster (host:port, ray://host:port or auto)",
                                     f"{address!r} ({e})") from None
        where = ("the Ray this process had initialised" if not started else
                 "a local Ray started for this run" if address is None else f"the Ray cluster at {address}")
        log(f"predict: --engine ray: {max(1, workers)} actor(s) on {where}")
        data_log.setLevel(logging.ERROR)
        yield
    finally:
        data_log.setLevel(level)
        if started:
            # let Ray Data's executor and prefetch ("iter_threaded") threads finish first:
            # one still running after ray.shutdown() touches the shut-down core worker,
            # which then ends this process (exit 1, the run's own error message lost; seen
            # after a worker's failure, when the driver stops reading mid-stream)
            import gc
            import threading

            gc.collect()  # dataset iterators left unreferenced close (and stop their threads) now
            deadline = time.monotonic() + 30
            for t in threading.enumerate():
                if t is not threading.current_thread() and (t.name.startswith("StreamingExecutor")
                                                             or t.name == "iter_threaded"):
                    t.join(timeout=max(0.0, deadline - time.monotonic()))
            ray.shutdown()


_RAY_COLUMNS = ("token", "timings", "warnings", "error", "fatal")


def _ray_results(todo: list[str], init: tuple, workers: int):
    """``_work``'s tuples of ``todo`` from a Ray Data actor pool (``_RayWorker``), in the
    order they finish. A worker's unexpected exception ends the run here, on the driver."""
    import ray.data

    # one block per sample, so that each actor takes samples one by one as it gets free
    ds = ray.data.from_items([{"token": t} for t in todo], override_num_blocks=min(len(todo), 4096))
    ds.context.enable_progress_bars = False  # predict_dataset shows its own progress bar
    ds = ds.map_batches(_RayWorker, fn_constructor_args=(init,), batch_size=1, batch_format="numpy", num_cpus=1,
                        compute=ray.data.ActorPoolStrategy(size=max(1, min(workers, len(todo)))))
    rows = iter(ds.iter_rows())
    try:
        for row in rows:
            if row["fatal"]:
                _raise_worker_error(str(row["token"]), str(row["fatal"]))
            yield (str(row["token"]), json.loads(row["timings"]), json.loads(row["warnings"]),
                   str(row["error"]) or None)
    finally:
        close = getattr(rows, "close", None)
        if close is not None:
            close()


class _RayWorker:
    """One actor of the Ray engine: ``_init`` once (one model), then ``_work`` per sample,
    exactly as a local worker process. Each result is a row of JSON text columns
    (``_RAY_COLUMNS``); an exception that is not a broken sample is handed to the driver
    in the ``fatal`` column (Ray would otherwise restart the actor and retry without end)."""

    def __init__(self, init: tuple):
        self.fatal = ""
        try:
            _init(*init)
        except Exception as e:
            self.fatal = _describe(e)

    def __call__(self, batch: dict) -> dict:
        import numpy as np

        rows = []
        for token in batch["token"]:
            tok, tm, warns, err, fatal = str(token), None, [], None, self.fatal
            if not fatal:
                try:
                    tok, tm, warns, err = _work(tok)
                except Exception as e:
                    fatal = _describe(e)
            rows.append((tok, json.dumps(tm), json.dumps(warns), err or "", fatal))
        return {k: np.array([r[i] for r in rows], dtype=object) for i, k in enumerate(_RAY_COLUMNS)}


def _describe(e: Exception) -> str:
    attrs = {k: v for k, v in vars(e).items() if isinstance(v, (str, int, float, type(None)))}
    return json.dumps({"module": type(e).__module__, "type": type(e).__name__, "message": str(e), "attrs": attrs,
                       "traceback": traceback.format_exc()})


def _raise_worker_error(token: str, fatal: str):
    """Raise on the driver what a Ray worker raised: the project's own errors as themselves
    (so the command reports them as it does for the local engine), anything else as a
    RuntimeError carrying the worker's traceback."""
    from superfusion.runtime import errors

    f = json.loads(fatal)
    cls = getattr(errors, f["type"], None)
    where = f"sample {token} in a Ray worker"
    if isinstance(cls, type) and issubclass(cls, errors.SuperfusionError) and cls.__module__ == f["module"]:
        e = cls.__new__(cls)
        Exception.__init__(e, f["message"])
        e.__dict__.update(f["attrs"])
        raise e from RuntimeError(f"{where}:\n{f['traceback']}")
    raise RuntimeError(f"{where} failed:\n{f['traceback']}")


def _collect(tok, tm, warns, err, timings, warned, failed) -> None:
    if err is not None:
        failed[tok] = err
        return
    timings.append(tm)
    for w in warns:
        warned[w] = warned.get(w, 0) + 1


def remove_corrupt_samples(out: Path, tokens: list[str]) -> list[tuple[Path, str]]:
    """Delete the sample files of ``tokens`` that do not parse as a sample record (so the
    run redoes them); returns (file, why) of each."""
    bad = []
    for t in tokens:
        p = out / "samples" / f"{safe_name(t)}.json"
        if not p.is_file():
            continue
        try:
            rec = json.loads(p.read_text())
            if not isinstance(rec, dict) or rec.get("token") != t or not isinstance(rec.get("results"), list):
                raise ValueError("not a sample record of this token")
        except (ValueError, UnicodeDecodeError) as e:
            bad.append((p, str(e)[:80]))
            p.unlink()
    return bad


def remove_stale_temporaries(out: Path) -> int:
    """Delete the ``.<name>.<pid>.tmp`` files that a killed run left between its write and
    its rename (a resumed run then leaves exactly the files of an uninterrupted one)."""
    if not out.is_dir():
        return 0
    n = 0
    for p in out.rglob(".*.tmp"):
        if p.is_file():
            p.unlink()
            n += 1
    return n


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


def write_outputs(out: Path, tokens: list[str], dataroot: str, version: str, model: str,
                  ablated: str | None = None, crs: str = "wgs84", failed: dict[str, str] | None = None
                  ) -> dict[str, list]:
    """The aggregate files, rebuilt from the per-sample files (so a resumed run equals
    an uninterrupted one). ``failed``: {token: why} of the samples that could not be
    mapped (summary.json lists them). Returns {scene: [(record, prediction with its ego pose)]}."""
    import numpy as np

    from superfusion.postprocess.formats import from_submission, submission_meta, to_geojson

    records = [json.loads((out / "samples" / f"{safe_name(t)}.json").read_text()) for t in tokens]
    extra = {"model": os.path.basename(model), **({"ablate": ablated} if ablated else {})}
    submission = {"meta": submission_meta(ablated != "camera", ablated != "lidar", **extra),
                  "results": {r["token"]: r["results"] for r in records}}
    write_atomic(out / "predictions.json", _dumps(submission))
    by_scene: dict[str, list] = {}
    for r in records:
        pred = from_submission({"results": {r["token"]: r["results"]}})[0]
        pred.ego_pose = np.asarray(r["ego_pose"])
        by_scene.setdefault(r["scene"], []).append((r, pred))
    for scene, frames in by_scene.items():
        features = []
        for r, pred in frames:
            for f in to_geojson(pred, frame="global", location=r.get("location"), crs=crs)["features"]:
                f["properties"]["sample_token"] = r["token"]
                features.append(f)
        write_atomic(out / "geojson" / f"{safe_name(scene)}.geojson",
                     _dumps({"type": "FeatureCollection", "features": features}))
    write_atomic(out / "summary.json", _dumps({"samples": len(tokens), "scenes": sorted(by_scene),
                                              "dataroot": os.path.abspath(dataroot), "version": version,
                                              "ablate": ablated, "failed": dict(sorted((failed or {}).items()))}))
    return by_scene


def write_stitched(out: Path, scenes: dict[str, list], reader, resolution: float | None = None,
                   min_share: float = 0.3, log=print, crs: str = "wgs84") -> dict:
    """Merge each scene's frames (``write_outputs``' result) into one map; GeoJSON and a
    picture per scene, and scores against the GT map where the dataset has one."""
    import numpy as np

    from superfusion.evaluation.stitched import agreement_table, map_agreement
    from superfusion.postprocess.render import encode_png, render_stitched
    from superfusion.postprocess.stitch import stitch
    from superfusion.runtime.errors import DatasetError
    from superfusion.runtime.grid import BEVGrid

    scores = {}
    for scene, frames in sorted(scenes.items()):
        first = frames[0][0]
        preds = [p for _, p in frames]
        grid = BEVGrid(*first["grid"])
        t0 = time.perf_counter()
        m = stitch(preds, grid, resolution=resolution, min_share=min_share)
        ms = (time.perf_counter() - t0) * 1e3
        write_atomic(out / "stitched" / f"{safe_name(scene)}.geojson",
                     _dumps(m.to_geojson(scene, location=first.get("location"), crs=crs)))
        gt = None
        try:
            o, g = m.origin, m.grid
            gt = reader.map_expansion(reader.location(first["token"])).elements_in_patch(
                np.eye(4), (o[0], o[0] + g.xmax, o[1], o[1] + g.ymax))
        except DatasetError as e:  # no map expansion for this location: picture without GT
            log(f"{scene}: no GT map ({e}); stitched map not scored")
        img = render_stitched(m, gt, title=f"{scene}: {len(preds)} frames merged")
        write_atomic(out / "stitched" / f"{safe_name(scene)}.png", encode_png(img))
        line = f"{scene}: {len(preds)} frames -> {len(m.elements)} polylines ({ms:.0f} ms)"
        if gt is not None:
            scores[scene] = map_agreement(m, gt)
            f1 = scores[scene]["mean"]["f1"]
            line += f", F1 @1 m vs GT {100 * f1:.1f} %" if f1 is not None else ""
        log(line)
    if scores:
        write_atomic(out / "stitched" / "scores.json", _dumps(scores))
        if len(scores) == 1:
            log(agreement_table(next(iter(scores.values()))))
    log(f"wrote {out / 'stitched'}/")
    return scores
