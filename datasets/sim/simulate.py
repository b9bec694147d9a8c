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
from dataclasses import dataclass, field, replace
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
from .world import add_open_lots, add_road_hatching, asphalt_tint, clutter_hedges, extra_traffic, generate_world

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


def _check_args(n_scenes: int, n_samples: int, sweeps_per_sample: int, calib_error_deg: float,
                calib_error_m: float, weather: str, workers: int, physics: int) -> None:
    """Raise ``InputError`` naming the first argument of ``simulate`` out of its range."""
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


def _base_world(scene_seed: int, n_samples: int, sweeps_per_sample: int, phys: Any):
    """A scene's world as its map is written and as its sensors see it, before the physics'
    additions that are no map element (``_scene_world``): one function for both, so the map and
    the rendered scene cannot disagree."""
    return generate_world(scene_seed, drive_length=_drive_length(n_samples, sweeps_per_sample),
                          bare_intersection_share=phys.bare_intersection_share)


def _place_worlds(plan: list, seed: int, n_samples: int, sweeps_per_sample: int,
                  job_args: dict) -> tuple[dict[str, MapBuilder], list[_SceneJob]]:
    """Each scene's world and its place in its location's map, in plan order (cheap and
    sequential: a scene's place in its map depends on the others). ``job_args`` are the
    ``_SceneJob`` fields common to all scenes."""
    maps: dict[str, MapBuilder] = {}
    cursors: dict[str, float] = {}
    jobs = []
    for si, (name, location, _split) in enumerate(plan):
        s_seed = _scene_seed(seed, si)
        world = _base_world(s_seed, n_samples, sweeps_per_sample, PHYSICS_MODELS[job_args["physics"]])
        x0, y0, x1, y1 = world.bounds
        cur = cursors.get(location, 0.0)
        world.origin = np.array([cur + 150.0 - x0, 150.0 - y0])
        cursors[location] = world.origin[0] + x1 + 150.0
        mb = maps.setdefault(location, MapBuilder(location))
        mb.add_world(world)
        mb.canvas = [cursors[location], max(mb.canvas[1], world.origin[1] + y1 + 150.0)]
        jobs.append(_SceneJob(si, name, location, s_seed, world.origin, **job_args))
    return maps, jobs


def _render_scenes(jobs: list[_SceneJob], workers: int, progress: bool, n_samples: int) -> list[Any]:
    """Every scene's ``_render_scene`` result, in job order: in this process, or in
    ``workers`` spawned processes."""
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=len(jobs) * n_samples, desc="simulate", unit="sample")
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
    return results


def _write_tables(dataroot: Path, version: str, seed: int, physics: int, channels: list,
                  jobs: list[_SceneJob], results: list[Any], maps: dict[str, MapBuilder]) -> None:
    """The scenes' records merged into the 13 tables, the maps, and ``truth.json``."""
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
    _check_args(n_scenes, n_samples, sweeps_per_sample, calib_error_deg, calib_error_m, weather, workers, physics)
    dataroot = Path(dataroot)
    channels = list(rig.CAMERAS) if all_cameras else ["CAM_FRONT"]
    t_start = time.perf_counter()
    plan = scene_plan(n_scenes, seed)  # scene names, and so every token, carry the seed
    t0_us = world_t0_us(seed)

    # worlds and maps first, then the sensors scene by scene
    t0 = time.perf_counter()
    maps, jobs = _place_worlds(plan, seed, n_samples, sweeps_per_sample, dict(
        dataroot=dataroot, version=version, n_samples=n_samples, sweeps_per_sample=sweeps_per_sample,
        calib_error_deg=calib_error_deg, calib_error_m=calib_error_m, channels=channels, weather=weather,
        image_size=tuple(image_size), true_depth=bool(true_depth), physics=int(physics), t0_us=t0_us))
    t_maps = time.perf_counter() - t0
    results = _render_scenes(jobs, workers, progress, n_samples)

    t1 = time.perf_counter()
    _write_tables(dataroot, version, seed, physics, channels, jobs, results, maps)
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


@dataclass
class _Scene:
    """One scene being rendered: its world and sensors, the one random stream the sweeps
    and images draw from (``rng``, in rendering order), the table records so far and the
    time spent per stage."""

    job: _SceneJob
    world: Any
    phys: Any
    rng: np.random.Generator
    ground: GroundMap
    tex: TextureMap
    look: Any
    tables: Tables
    true_rig: dict
    written: dict
    Ks: dict
    cs_tok: dict
    base_us: int
    logfile: str
    log_tok: str
    scene_tok: str
    ann: AnnotationBuilder
    t_world: float
    n_points: list = field(default_factory=list)
    far_share: list = field(default_factory=list)
    samples: list = field(default_factory=list)
    lidar_sd: list = field(default_factory=list)
    cam_sd: dict = field(default_factory=dict)
    t_lidar: float = 0.0
    t_cam: float = 0.0
    t_depth: float = 0.0


def _scene_world(job: _SceneJob) -> tuple[Any, Any, np.random.Generator, GroundMap, TextureMap, Any]:
    """(world, physics model, the scene's main random stream, ground map, texture, look):
    the world with its physics' terrain, clutter and extra traffic, each from its own stream,
    and the weather drawn first from the main stream."""
    phys = PHYSICS_MODELS[job.physics]
    world = _base_world(job.seed, job.n_samples, job.sweeps_per_sample, phys)
    world.origin = np.asarray(job.origin, dtype=np.float64)
    if phys.open_lot_share > 0:  # own stream, before the terrain and the clutter, which avoid the lots
        add_open_lots(world, np.random.default_rng(np.random.SeedSequence([job.seed, 10])), phys.open_lot_share)
    if phys.road_hatching_per_100m > 0:  # own stream, as the lots
        add_road_hatching(world, np.random.default_rng(np.random.SeedSequence([job.seed, 11])),
                          phys.road_hatching_per_100m)
    if phys.asphalt_tint > 0:
        world.asphalt_rgb = asphalt_tint(np.random.default_rng(np.random.SeedSequence([job.seed, 12])),
                                         phys.asphalt_tint)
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
    return world, phys, rng, ground, tex, look


def _scene_rig(job: _SceneJob, phys: Any, tables: Tables) -> tuple[dict, dict, dict, dict]:
    """(true sensor -> ego, written (perturbed) sensor -> ego, intrinsics, calibrated_sensor
    tokens): the truth renders, the perturbed calibration goes into the tables."""
    true_rig = {"LIDAR_TOP": rig.lidar_to_ego()}
    for ch in job.channels:
        true_rig[ch] = rig.camera_to_ego(ch)
    calib_rng = np.random.default_rng(job.seed + 2)
    written = {ch: rig.perturb(T, calib_rng, job.calib_error_deg, job.calib_error_m,
                               phys.lidar_calib_scale if ch == "LIDAR_TOP" else 1.0)
               for ch, T in true_rig.items()}
    sx, sy = job.image_size[0] / rig.IMAGE_SIZE[0], job.image_size[1] / rig.IMAGE_SIZE[1]
    Ks = {}
    for ch in job.channels:
        K = rig.intrinsics(ch).copy()
        K[0] *= sx
        K[1] *= sy
        Ks[ch] = K
    cs_tok = {ch: tables.calibrated_sensor(job.name, ch, written[ch], Ks.get(ch)) for ch in true_rig}
    return true_rig, written, Ks, cs_tok


def _start_scene(job: _SceneJob) -> _Scene:
    """World, rig, log and scene tokens of one scene, before its first sample."""
    t0 = time.perf_counter()
    world, phys, rng, ground, tex, look = _scene_world(job)
    t_world = time.perf_counter() - t0
    tables = Tables(job.version)
    true_rig, written, Ks, cs_tok = _scene_rig(job, phys, tables)
    vehicle = "n008" if job.location.startswith("boston") else "n015"
    base_us = job.t0_us + job.index * SCENE_SPACING_US
    start = datetime.fromtimestamp(base_us / 1e6, LOG_TZ)
    date = start.strftime("%Y-%m-%d")
    logfile = f"{vehicle}-{start.strftime('%Y-%m-%d-%H-%M-%S')}+0800"
    log_tok = make_token("log", job.version, job.name)
    tables.log(log_tok, logfile, vehicle, date, job.location)
    scene_tok = make_token("scene", job.version, job.name)
    return _Scene(job, world, phys, rng, ground, tex, look, tables, true_rig, written, Ks, cs_tok, base_us,
                  logfile, log_tok, scene_tok, AnnotationBuilder(job.version, job.name, world), t_world,
                  cam_sd={ch: [] for ch in job.channels})


def _lidar_sweeps(sc: _Scene, s_tok: str, t_key: float) -> None:
    """A sample's LiDAR sweeps (those before the key frame, then it): the point files,
    ego poses and sample_data records; the key frame's points annotate the boxes."""
    job, world = sc.job, sc.world
    sps = job.sweeps_per_sample
    sweep_dt = SAMPLE_DT / sps
    for j in range(sps - 1, -1, -1):
        t = t_key - j * sweep_dt
        ts = sc.base_us + int(round(t * 1e6))
        key = j == 0
        sd_tok = make_token("sample_data", job.version, job.name, "LIDAR_TOP", ts)
        fname = f"{'samples' if key else 'sweeps'}/LIDAR_TOP/{sc.logfile}__LIDAR_TOP__{ts}.pcd.bin"
        T_ego = _ego_matrix(world, t)
        t1 = time.perf_counter()
        T_lidar = T_ego @ sc.true_rig["LIDAR_TOP"]
        pts, st = cast_sweep(world, sc.ground, T_lidar, t, sc.rng, physics=sc.phys)
        sc.t_lidar += time.perf_counter() - t1
        if key:
            p_world = pts[:, :3].astype(np.float64) @ T_lidar[:3, :3].T + T_lidar[:3, 3]
            sc.ann.add_key_frame(s_tok, t, T_ego[:2, 3].copy(), p_world)
        out = job.dataroot / fname
        out.parent.mkdir(parents=True, exist_ok=True)
        pts.astype(np.float32).tofile(out)
        sc.n_points.append(len(pts))
        g = st["ground"]
        if g.any():
            sc.far_share.append(float((np.hypot(pts[g, 0], pts[g, 1]) > 30.0).mean()))
        sc.tables.ego_pose(sd_tok, _global(T_ego, world.origin), ts)
        sc.lidar_sd.append({"token": sd_tok, "sample_token": s_tok, "ego_pose_token": sd_tok,
                            "calibrated_sensor_token": sc.cs_tok["LIDAR_TOP"], "timestamp": ts,
                            "fileformat": "pcd", "is_key_frame": key, "height": 0, "width": 0,
                            "filename": fname})


def _camera_images(sc: _Scene, s_tok: str, t_key: float) -> None:
    """A sample's camera images (``CAMERA_LAG_S`` after the LiDAR key frame), their true
    depth when asked, ego poses and sample_data records."""
    job, world, image_size = sc.job, sc.world, sc.job.image_size
    for ch in job.channels:
        t = t_key + CAMERA_LAG_S
        ts = sc.base_us + int(round(t * 1e6))
        sd_tok = make_token("sample_data", job.version, job.name, ch, ts)
        fname = f"samples/{ch}/{sc.logfile}__{ch}__{ts}.jpg"
        T_ego = _ego_matrix(world, t)
        t1 = time.perf_counter()
        img = render_camera(world, sc.look, sc.Ks[ch], T_ego @ sc.true_rig[ch], t, sc.rng, sc.tex, image_size,
                            physics=sc.phys)
        sc.t_cam += time.perf_counter() - t1
        if job.true_depth:
            t1 = time.perf_counter()
            dsize = depth_size(image_size)
            depth = render_depth(world, sc.ground, depth_intrinsics(sc.Ks[ch], image_size), T_ego @ sc.true_rig[ch],
                                 t, dsize)
            write_depth(depth_path(job.dataroot, job.version, fname), depth)
            sc.t_depth += time.perf_counter() - t1
        out = job.dataroot / fname
        out.parent.mkdir(parents=True, exist_ok=True)
        _, buf = cv2.imencode(".jpg", img[..., ::-1], [cv2.IMWRITE_JPEG_QUALITY, sc.phys.jpeg_quality])
        out.write_bytes(buf.tobytes())
        sc.tables.ego_pose(sd_tok, _global(T_ego, world.origin), ts)
        sc.cam_sd[ch].append({"token": sd_tok, "sample_token": s_tok, "ego_pose_token": sd_tok,
                              "calibrated_sensor_token": sc.cs_tok[ch], "timestamp": ts, "fileformat": "jpg",
                              "is_key_frame": True, "height": image_size[1], "width": image_size[0],
                              "filename": fname})


def _finish_scene(sc: _Scene) -> dict:
    """The scene's records chained and gathered into its tables, its truth, and its counts
    and timings (``_render_scene``'s result)."""
    job, tables, channels, samples = sc.job, sc.tables, sc.job.channels, sc.samples
    link_chain(samples)
    link_chain(sc.lidar_sd)
    for ch in channels:
        link_chain(sc.cam_sd[ch])
    tables.t["instance"], tables.t["sample_annotation"] = sc.ann.records()
    tables.t["sample"] += samples
    tables.t["sample_data"] += sc.lidar_sd + [r for ch in channels for r in sc.cam_sd[ch]]
    tables.t["scene"].append({"token": sc.scene_tok, "log_token": sc.log_tok, "nbr_samples": job.n_samples,
                              "first_sample_token": samples[0]["token"], "last_sample_token": samples[-1]["token"],
                              "name": job.name, "description": f"simulated, {sc.look.name}, seed {job.seed}"})
    truth = {
        "seed": job.seed, "location": job.location, "origin": sc.world.origin.tolist(), "weather": sc.look.name,
        "true_sensor_to_ego": {ch: T.tolist() for ch, T in sc.true_rig.items()},
        "written_sensor_to_ego": {ch: T.tolist() for ch, T in sc.written.items()},
        "intrinsics": {ch: K.tolist() for ch, K in sc.Ks.items()},
    }
    return {"tables": tables.t, "truth": truth, "n_points": sc.n_points, "far_share": sc.far_share,
            "t_world": sc.t_world, "t_lidar": sc.t_lidar, "t_cam": sc.t_cam, "t_depth": sc.t_depth}


def _render_scene(job: _SceneJob, bar=None) -> dict:
    """Render one scene's sensor files and build its table records (runs in a worker).
    Per sample the LiDAR sweeps, then the cameras, all drawing from the scene's one stream
    in that order."""
    sc = _start_scene(job)
    sps = job.sweeps_per_sample
    for k in range(job.n_samples):
        t_key = (sps - 1) * (SAMPLE_DT / sps) + k * SAMPLE_DT
        ts_key = sc.base_us + int(round(t_key * 1e6))
        s_tok = make_token("sample", job.version, job.name, k)
        sc.samples.append({"token": s_tok, "timestamp": ts_key, "scene_token": sc.scene_tok})
        _lidar_sweeps(sc, s_tok, t_key)
        _camera_images(sc, s_tok, t_key)
        if bar is not None:
            bar.update(1)
    return _finish_scene(sc)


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
