"""``simulate``: write a synthetic driving world in nuScenes format.

Per scene: a procedural world (``world``), an ego drive along its lanes, LiDAR sweeps
at 20 Hz (``lidar``; key frames every ``sweeps_per_sample`` sweeps = 2 Hz samples),
CAM_FRONT (and optionally the other five cameras) at the key frames (``camera``) with
their true depth (``depth``), vehicle boxes (``annotations``), the 13 tables (``tables``)
and, per location, the map expansion and basemap (``map``). The calibration written differs from the
true rig used for rendering by a random error; the true rig, the intrinsics and each
scene's place in its map are kept in ``<dataroot>/sim/<version>/truth.json``.
"""
from __future__ import annotations

import json
import time
from dataclasses import dataclass, replace
from datetime import datetime, timedelta, timezone
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from superfusion.runtime.errors import InputError

from . import rig
from .annotations import AnnotationBuilder
from .camera import TextureMap, make_look, render_camera
from .depth import depth_intrinsics, depth_path, depth_size, render_depth, write_depth
from .ground import GroundMap
from .lidar import cast_sweep
from .map import MapBuilder, make_token
from .physics import PHYSICS, PHYSICS_MODELS, PHYSICS_VERSIONS  # PHYSICS_VERSIONS re-exported
from .scenes import scene_plan
from .tables import Tables, link_chain
from .terrain import Terrain
from .world import clutter_hedges, extra_traffic, generate_world

SAMPLE_DT = 0.5  # s between key frames (2 Hz)
WEATHERS = ("clear", "overcast", "dusk")
WEATHER_P = (0.5, 0.3, 0.2)  # how often "random" picks each (mostly daylight, as nuScenes)
CAMERA_LAG_S = 0.008  # camera key frame fires this long after the LiDAR key frame
_T0_US = 1532402927647951  # earliest first timestamp (microseconds; 2018-07-24 03:28:47 UTC)
_T0_SPAN_US = 365 * 86_400_000_000  # a world's first timestamp lies within a year after it
SCENE_SPACING_US = 3_600_000_000  # scene i of a world starts i hours after its first
LOG_TZ = timezone(timedelta(hours=8))  # logfile names in local time, as nuScenes (+0800)


def world_t0_us(seed: int) -> int:
    """The first timestamp (microseconds) of the world with ``seed``: ``_T0_US`` plus a
    seeded offset within a year, so that two seeds' timestamps (and the sensor file names
    built from them) do not coincide."""
    state = np.random.SeedSequence([int(seed), 0x7153]).generate_state(2, np.uint64)
    return _T0_US + int(state[0]) % _T0_SPAN_US


def _scene_seed(seed: int, i: int) -> int:
    return int(np.random.SeedSequence([int(seed), i]).generate_state(1)[0])


@dataclass
class _SceneJob:
    """Everything one worker needs to render a scene (picklable)."""

    index: int
    name: str
    location: str
    seed: int
    origin: np.ndarray
    dataroot: Path
    version: str
    n_samples: int
    sweeps_per_sample: int
    calib_error_deg: float
    calib_error_m: float
    channels: list
    weather: str
    image_size: tuple
    true_depth: bool = True
    physics: int = PHYSICS
    t0_us: int = _T0_US  # the world's first timestamp (world_t0_us)


def _drive_length(n_samples: int, sweeps_per_sample: int) -> float:
    duration = (n_samples - 1) * SAMPLE_DT + (sweeps_per_sample - 1) * SAMPLE_DT / sweeps_per_sample
    return 15.0 * duration + 5.0


def simulate(dataroot: str | Path, version: str = "v1.0-mini", n_scenes: int = 10, n_samples: int = 40,
             seed: int = 0, sweeps_per_sample: int = 10, calib_error_deg: float = 0.5,
             calib_error_m: float = 0.05, all_cameras: bool = False, weather: str = "random",
             progress: bool = True, image_size: tuple[int, int] = rig.IMAGE_SIZE, workers: int = 1,
             true_depth: bool = True, physics: int = PHYSICS) -> dict:
    """Write ``n_scenes`` scenes of ``n_samples`` key frames under ``dataroot`` in nuScenes
    format (tables in ``dataroot/version``). Deterministic for ``seed`` (whatever ``workers``).
    Returns a summary: counts, points per sweep, share of ground returns beyond 30 m,
    timings in seconds (summed over workers). ``image_size`` (width, height) other than
    1600x900 scales the intrinsics (tests only); ``workers`` > 1 renders scenes in that
    many processes. ``true_depth`` also writes each camera image's true depth beside the
    dataset (``sim.depth``: ``sim/<version>/depth/``), for checking depth targets.
    ``physics`` selects the sensor and terrain model (``PHYSICS_VERSIONS``), so that a
    benchmark defined on one model can be rebuilt bit for bit after the simulator grows."""
    if physics not in PHYSICS_VERSIONS:
        raise InputError("physics", f"one of {PHYSICS_VERSIONS}", repr(physics))
    if n_scenes < 1:
        raise InputError("n_scenes", "at least 1", str(n_scenes))
    if n_samples < 1:
        raise InputError("n_samples", "at least 1", str(n_samples))
    if sweeps_per_sample < 1:
        raise InputError("sweeps_per_sample", "at least 1 (10 gives 20 Hz sweeps at 2 Hz samples)",
                         str(sweeps_per_sample))
    if weather not in WEATHERS + ("random",):
        raise InputError("weather", f"one of {WEATHERS + ('random',)}", repr(weather))
    if calib_error_deg < 0 or calib_error_m < 0:
        raise InputError("calib_error", "non-negative degrees and metres", f"{calib_error_deg}, {calib_error_m}")
    if workers < 1:
        raise InputError("workers", "at least 1", str(workers))
    dataroot = Path(dataroot)
    channels = list(rig.CAMERAS) if all_cameras else ["CAM_FRONT"]
    t_start = time.perf_counter()
    plan = scene_plan(n_scenes, seed)  # scene names, and so every token, carry the seed
    t0_us = world_t0_us(seed)

    # worlds and maps first (cheap, sequential: a scene's place in its map depends on the others)
    maps: dict[str, MapBuilder] = {}
    cursors: dict[str, float] = {}
    jobs = []
    t0 = time.perf_counter()
    for si, (name, location, _split) in enumerate(plan):
        s_seed = _scene_seed(seed, si)
        world = generate_world(s_seed, drive_length=_drive_length(n_samples, sweeps_per_sample))
        x0, y0, x1, y1 = world.bounds
        cur = cursors.get(location, 0.0)
        world.origin = np.array([cur + 150.0 - x0, 150.0 - y0])
        cursors[location] = world.origin[0] + x1 + 150.0
        mb = maps.setdefault(location, MapBuilder(location))
        mb.add_world(world)
        mb.canvas = [cursors[location], max(mb.canvas[1], world.origin[1] + y1 + 150.0)]
        jobs.append(_SceneJob(si, name, location, s_seed, world.origin, dataroot, version, n_samples,
                              sweeps_per_sample, calib_error_deg, calib_error_m, channels, weather,
                              tuple(image_size), bool(true_depth), int(physics), t0_us))
    t_maps = time.perf_counter() - t0

    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=n_scenes * n_samples, desc="simulate", unit="sample")
    results: list[Any] = [None] * len(jobs)
    if workers == 1:
        for job in jobs:
            results[job.index] = _render_scene(job, bar)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor, as_completed

        with ProcessPoolExecutor(max_workers=workers, mp_context=mp.get_context("spawn")) as pool:
            futs = {pool.submit(_render_scene, job): job.index for job in jobs}
            for fut in as_completed(futs):
                results[futs[fut]] = fut.result()
                if bar is not None:
                    bar.update(n_samples)
    if bar is not None:
        bar.close()

    t1 = time.perf_counter()
    tables = Tables(version)
    for ch in ["LIDAR_TOP"] + channels:
        tables.sensor(ch)
    loc_logs: dict[str, list[str]] = {}
    truth = {"version": version, "seed": seed, "physics": physics, "scenes": {}}
    for job, res in zip(jobs, results):
        for name in ("calibrated_sensor", "ego_pose", "log", "scene", "sample", "sample_data", "instance",
                     "sample_annotation"):
            tables.t[name] += res["tables"][name]
        loc_logs.setdefault(job.location, []).append(res["tables"]["log"][0]["token"])
        truth["scenes"][job.name] = res["truth"]
    for location, mb in maps.items():
        png = f"{make_token('map', location)}.png"
        mb.write(dataroot, png)
        tables.map(location, loc_logs[location], f"maps/{png}")
    tables.write(dataroot)
    tdir = dataroot / "sim" / version
    tdir.mkdir(parents=True, exist_ok=True)
    (tdir / "truth.json").write_text(json.dumps(truth, indent=1))
    t_write = time.perf_counter() - t1
    n_points = [n for r in results for n in r["n_points"]]
    far_share = [f for r in results for f in r["far_share"]]
    return {
        "dataroot": str(dataroot), "version": version, "scenes": n_scenes, "samples": n_scenes * n_samples,
        "sweeps": len(n_points), "images": n_scenes * n_samples * len(channels),
        "locations": sorted(maps), "points_per_sweep": float(np.mean(n_points)),
        "ground_share_beyond_30m": float(np.mean(far_share)) if far_share else 0.0,
        "seconds": {"total": time.perf_counter() - t_start,
                    "world": t_maps + sum(r["t_world"] for r in results),
                    "lidar": sum(r["t_lidar"] for r in results), "camera": sum(r["t_cam"] for r in results),
                    "true_depth": sum(r["t_depth"] for r in results),
                    "write_maps_tables": t_write},
    }


def _render_scene(job: _SceneJob, bar=None) -> dict:
    """Render one scene's sensor files and build its table records (runs in a worker)."""
    t0 = time.perf_counter()
    name, version, n_samples, sps = job.name, job.version, job.n_samples, job.sweeps_per_sample
    sweep_dt = SAMPLE_DT / sps
    world = generate_world(job.seed, drive_length=_drive_length(n_samples, sps))
    world.origin = np.asarray(job.origin, dtype=np.float64)
    phys = PHYSICS_MODELS[job.physics]
    if phys.terrain:  # own streams: the terrain and the clutter leave the rest of the world as it was
        world.terrain = Terrain.for_physics(world, np.random.default_rng(np.random.SeedSequence([job.seed, 7])), phys)
    if phys.clutter:
        world.hedges = clutter_hedges(world, np.random.default_rng(np.random.SeedSequence([job.seed, 8])))
    if phys.extra_traffic_per_100m > 0:
        world.vehicles += extra_traffic(world, np.random.default_rng(np.random.SeedSequence([job.seed, 9])),
                                        phys.extra_traffic_per_100m)
    rng = np.random.default_rng(job.seed + 1)
    ground = GroundMap(world, res=0.1)
    tex = TextureMap(world, np.random.default_rng(job.seed + 3))  # own stream: texture changes leave the rest
    look = make_look(str(rng.choice(WEATHERS, p=WEATHER_P)) if job.weather == "random" else job.weather, rng)
    look = replace(look, visibility=look.visibility / phys.haze_scale)
    t_world = time.perf_counter() - t0
    t_lidar = t_cam = t_depth = 0.0
    tables = Tables(version)
    dataroot, channels, image_size = job.dataroot, job.channels, job.image_size

    # rig: truth for rendering, perturbed for the tables
    true_rig = {"LIDAR_TOP": rig.lidar_to_ego()}
    for ch in channels:
        true_rig[ch] = rig.camera_to_ego(ch)
    calib_rng = np.random.default_rng(job.seed + 2)
    written = {ch: rig.perturb(T, calib_rng, job.calib_error_deg, job.calib_error_m,
                               phys.lidar_calib_scale if ch == "LIDAR_TOP" else 1.0)
               for ch, T in true_rig.items()}
    sx, sy = image_size[0] / rig.IMAGE_SIZE[0], image_size[1] / rig.IMAGE_SIZE[1]
    Ks = {}
    for ch in channels:
        K = rig.intrinsics(ch).copy()
        K[0] *= sx
        K[1] *= sy
        Ks[ch] = K
    cs_tok = {ch: tables.calibrated_sensor(name, ch, written[ch], Ks.get(ch)) for ch in true_rig}

    si, location = job.index, job.location
    vehicle = "n008" if location.startswith("boston") else "n015"
    base_us = job.t0_us + si * SCENE_SPACING_US
    start = datetime.fromtimestamp(base_us / 1e6, LOG_TZ)
    date = start.strftime("%Y-%m-%d")
    logfile = f"{vehicle}-{start.strftime('%Y-%m-%d-%H-%M-%S')}+0800"
    log_tok = make_token("log", version, name)
    tables.log(log_tok, logfile, vehicle, date, location)
    scene_tok = make_token("scene", version, name)

    n_points, far_share = [], []
    samples, lidar_sd, cam_sd = [], [], {ch: [] for ch in channels}
    ann = AnnotationBuilder(version, name, world)
    for k in range(n_samples):
        t_key = (sps - 1) * sweep_dt + k * SAMPLE_DT
        ts_key = base_us + int(round(t_key * 1e6))
        s_tok = make_token("sample", version, name, k)
        samples.append({"token": s_tok, "timestamp": ts_key, "scene_token": scene_tok})
        for j in range(sps - 1, -1, -1):  # the sweeps before the key frame, then it
            t = t_key - j * sweep_dt
            ts = base_us + int(round(t * 1e6))
            key = j == 0
            sd_tok = make_token("sample_data", version, name, "LIDAR_TOP", ts)
            fname = f"{'samples' if key else 'sweeps'}/LIDAR_TOP/{logfile}__LIDAR_TOP__{ts}.pcd.bin"
            T_ego = _ego_matrix(world, t)
            t1 = time.perf_counter()
            T_lidar = T_ego @ true_rig["LIDAR_TOP"]
            pts, st = cast_sweep(world, ground, T_lidar, t, rng, physics=phys)
            t_lidar += time.perf_counter() - t1
            if key:
                p_world = pts[:, :3].astype(np.float64) @ T_lidar[:3, :3].T + T_lidar[:3, 3]
                ann.add_key_frame(s_tok, t, T_ego[:2, 3].copy(), p_world)
            out = dataroot / fname
            out.parent.mkdir(parents=True, exist_ok=True)
            pts.astype(np.float32).tofile(out)
            n_points.append(len(pts))
            g = st["ground"]
            if g.any():
                far_share.append(float((np.hypot(pts[g, 0], pts[g, 1]) > 30.0).mean()))
            tables.ego_pose(sd_tok, _global(T_ego, world.origin), ts)
            lidar_sd.append({"token": sd_tok, "sample_token": s_tok, "ego_pose_token": sd_tok,
                             "calibrated_sensor_token": cs_tok["LIDAR_TOP"], "timestamp": ts,
                             "fileformat": "pcd", "is_key_frame": key, "height": 0, "width": 0,
                             "filename": fname})
        for ch in channels:
            t = t_key + CAMERA_LAG_S
            ts = base_us + int(round(t * 1e6))
            sd_tok = make_token("sample_data", version, name, ch, ts)
            fname = f"samples/{ch}/{logfile}__{ch}__{ts}.jpg"
            T_ego = _ego_matrix(world, t)
            t1 = time.perf_counter()
            img = render_camera(world, look, Ks[ch], T_ego @ true_rig[ch], t, rng, tex, image_size, physics=phys)
            t_cam += time.perf_counter() - t1
            if job.true_depth:
                t1 = time.perf_counter()
                dsize = depth_size(image_size)
                depth = render_depth(world, ground, depth_intrinsics(Ks[ch], image_size), T_ego @ true_rig[ch], t,
                                     dsize)
                write_depth(depth_path(dataroot, version, fname), depth)
                t_depth += time.perf_counter() - t1
            out = dataroot / fname
            out.parent.mkdir(parents=True, exist_ok=True)
            _, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, phys.jpeg_quality])
            out.write_bytes(buf.tobytes())
            tables.ego_pose(sd_tok, _global(T_ego, world.origin), ts)
            cam_sd[ch].append({"token": sd_tok, "sample_token": s_tok, "ego_pose_token": sd_tok,
                               "calibrated_sensor_token": cs_tok[ch], "timestamp": ts, "fileformat": "jpg",
                               "is_key_frame": True, "height": image_size[1], "width": image_size[0],
                               "filename": fname})
        if bar is not None:
            bar.update(1)
    link_chain(samples)
    link_chain(lidar_sd)
    for ch in channels:
        link_chain(cam_sd[ch])
    tables.t["instance"], tables.t["sample_annotation"] = ann.records()
    tables.t["sample"] += samples
    tables.t["sample_data"] += lidar_sd + [r for ch in channels for r in cam_sd[ch]]
    tables.t["scene"].append({"token": scene_tok, "log_token": log_tok, "nbr_samples": n_samples,
                              "first_sample_token": samples[0]["token"], "last_sample_token": samples[-1]["token"],
                              "name": name, "description": f"simulated, {look.name}, seed {job.seed}"})
    truth = {
        "seed": job.seed, "location": location, "origin": world.origin.tolist(), "weather": look.name,
        "true_sensor_to_ego": {ch: T.tolist() for ch, T in true_rig.items()},
        "written_sensor_to_ego": {ch: T.tolist() for ch, T in written.items()},
        "intrinsics": {ch: K.tolist() for ch, K in Ks.items()},
    }
    return {"tables": tables.t, "truth": truth, "n_points": n_points, "far_share": far_share,
            "t_world": t_world, "t_lidar": t_lidar, "t_cam": t_cam, "t_depth": t_depth}


def _ego_matrix(world, t: float) -> np.ndarray:
    """Ego -> scene-local pose at time ``t``: planar on the flat world, on the terrain (height,
    pitch, roll) otherwise."""
    x, y, yaw = world.ego_pose(t)
    if world.terrain is None:
        return rig.ego_pose_matrix(x, y, yaw)
    return world.terrain.ego_matrix(float(x), float(y), float(yaw), t)


def _global(T_ego_local: np.ndarray, origin: np.ndarray) -> np.ndarray:
    """Scene-local ego pose -> the location's global frame."""
    T = T_ego_local.copy()
    T[:2, 3] += origin
    return T
