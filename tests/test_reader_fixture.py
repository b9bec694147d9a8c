"""A tiny hand-written nuScenes-format dataroot (13 tables, a map expansion with a straight
road of n lanes, .pcd.bin sweeps, JPEG images) and the checks that it is consistent.

Other reader / GT tests import ``write_dataset`` from here. The world: a straight road
through the global origin with heading ``heading``; lanes of ``lane_width`` side by side,
lane dividers between them and a road divider in the middle (even n); one pedestrian
crossing ``crossing_at`` metres ahead of the first sample; the ego drives along the lane
right of the middle at 10 m/s (its pose wobbles a little after t = 0).
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from superfusion.runtime.geometry import CAM_AXES, invert_transform, make_transform, rot_to_quat, transform_points

K_FRONT = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1]])
CAM_TO_EGO = make_transform(CAM_AXES, [1.7, 0.0, 1.5])
LIDAR_TO_EGO = make_transform(np.array([[0, 1, 0], [-1, 0, 0], [0, 0, 1]], float), [0.94, 0.0, 1.84])
SPEED = 10.0
CAMERA_LAG_S = 0.05  # the camera fires this much after the LiDAR (as on the real car, roughly)
MARKER_EGO = np.array([8.0, 2.0, 0.0])  # a ground point drawn red in the first camera image


class World:
    def __init__(self, n_lanes=4, lane_width=3.5, heading=0.6, origin=(300.0, 200.0), crossing_at=40.0):
        self.n, self.w, self.heading = n_lanes, lane_width, heading
        self.origin = np.asarray(origin, float)
        self.fwd = np.array([np.cos(heading), np.sin(heading)])
        self.left = np.array([-np.sin(heading), np.cos(heading)])
        self.ego_lateral = -lane_width / 2 if n_lanes % 2 == 0 else 0.0
        self.crossing_at = crossing_at
        self.half = n_lanes * lane_width / 2

    def to_global(self, s, l):
        """Road coordinates (along, left) -> global xy."""
        return (self.origin + np.multiply.outer(np.asarray(s, float), self.fwd)
                + np.multiply.outer(np.asarray(l, float), self.left))

    def divider_offsets(self):
        """Lateral offsets of all dividers (lane and road) in road coordinates."""
        return [-self.half + k * self.w for k in range(1, self.n)]

    def pose(self, t: float) -> np.ndarray:
        """ego -> global at time t (s) since the first sample."""
        s = SPEED * t
        lat = self.ego_lateral + 0.3 * np.sin(2 * t)
        yaw = self.heading + 0.03 * np.sin(3 * t)
        xy = self.to_global(s, lat)
        return make_transform(np.array([np.cos(yaw / 2), 0, 0, np.sin(yaw / 2)]), [xy[0], xy[1], 0.0])

    def ground_points(self) -> np.ndarray:
        """Static world points (N, 4) [x, y, z, intensity]: a ground grid on the road ahead
        of the first sample and a few pole points beside it."""
        s, l = np.meshgrid(np.arange(3.0, 40.0, 1.0), np.arange(-self.half + 0.25, self.half, 1.0))
        xy = self.to_global(s.ravel(), l.ravel())
        ground = np.c_[xy, np.zeros(len(xy)), np.ones(len(xy))]
        pole_xy = self.to_global(np.full(10, 25.0), np.full(10, self.half + 2.0))
        poles = np.c_[pole_xy, np.linspace(0.2, 3.0, 10), np.full(10, 5.0)]
        return np.vstack([ground, poles])


def _tok(kind: str, *idx) -> str:
    return f"{kind}_" + "_".join(str(i) for i in idx)


def _write(path: Path, obj) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _map_json(world: World, length=400.0) -> dict:
    nodes, lines, polys = [], [], []

    def node(xy):
        t = f"node_{len(nodes)}"
        nodes.append({"token": t, "x": float(xy[0]), "y": float(xy[1])})
        return t

    def line(pts):
        t = f"line_{len(lines)}"
        lines.append({"token": t, "node_tokens": [node(p) for p in pts]})
        return t

    def poly(pts):
        t = f"polygon_{len(polys)}"
        polys.append({"token": t, "exterior_node_tokens": [node(p) for p in pts], "holes": []})
        return t

    s0, s1 = -length / 2, length / 2
    h = world.half

    def rect(sa, sb, la, lb):
        return [world.to_global(sa, la), world.to_global(sb, la), world.to_global(sb, lb), world.to_global(sa, lb)]

    road_segment = [{"token": "road_segment_0", "polygon_token": poly(rect(s0, s1, -h, h)),
                     "is_intersection": False, "drivable_area_token": "drivable_area_0"}]
    lanes = []
    for k in range(world.n):
        la = -h + k * world.w
        lanes.append({"token": f"lane_{k}", "polygon_token": poly(rect(s0, s1, la, la + world.w)),
                      "lane_type": "CAR", "from_edge_line_token": None, "to_edge_line_token": None,
                      "left_lane_divider_segments": [], "right_lane_divider_segments": []})
    lane_div, road_div = [], []
    for k, off in enumerate(world.divider_offsets()):
        tok = line([world.to_global(s0, off), world.to_global(s1, off)])
        if world.n % 2 == 0 and k == world.n // 2 - 1:
            road_div.append({"token": f"road_divider_{k}", "line_token": tok, "road_segment_token": "road_segment_0"})
        else:
            lane_div.append({"token": f"lane_divider_{k}", "line_token": tok, "lane_divider_segments": []})
    c = world.crossing_at
    ped = [{"token": "ped_crossing_0", "polygon_token": poly(rect(c, c + 4.0, -h, h)), "road_segment_token": "road_segment_0"}]
    drivable = [{"token": "drivable_area_0", "polygon_tokens": [road_segment[0]["polygon_token"]]}]
    return {
        "version": "1.3", "canvas_edge": [2000.0, 2000.0],
        "node": nodes, "line": lines, "polygon": polys,
        "drivable_area": drivable, "road_segment": road_segment, "road_block": [], "lane": lanes,
        "ped_crossing": ped, "walkway": [], "stop_line": [], "carpark_area": [],
        "road_divider": road_div, "lane_divider": lane_div, "traffic_light": [],
        "lane_connector": [], "arcline_path_3": {}, "connectivity": {},
    }


def _image(world: World, cam_pose_global: np.ndarray, size=(1600, 900)) -> np.ndarray:
    """BGR picture: green grass, the grey road projected exactly, a red ground marker."""
    w, h = size
    img = np.zeros((h, w, 3), np.uint8)
    img[:] = (40, 140, 40)
    img[: h // 3] = (230, 200, 150)
    g2c = invert_transform(cam_pose_global)
    ego0 = cam_pose_global @ invert_transform(CAM_TO_EGO)  # the ego pose at the camera time
    e_xy = ego0[:2, 3]
    # road corners from 2 m to 150 m ahead of the camera position, in road coordinates
    s_e = float((e_xy - world.origin) @ world.fwd)
    corners = world.to_global(np.array([s_e + 3, s_e + 150, s_e + 150, s_e + 3]),
                              np.array([-world.half, -world.half, world.half, world.half]))
    cam = transform_points(g2c, np.c_[corners, np.zeros(4)])
    uv = cam @ K_FRONT.T
    uv = uv[:, :2] / uv[:, 2:]
    cv2.fillPoly(img, [np.round(uv).astype(np.int32)], (110, 110, 110))
    mk = transform_points(g2c, (ego0 @ np.r_[MARKER_EGO, 1.0])[None, :3])[0]
    muv = K_FRONT @ mk
    cv2.circle(img, (int(round(muv[0] / muv[2])), int(round(muv[1] / muv[2]))), 8, (0, 0, 255), -1)
    return img


def write_dataset(root: Path, version="v1.0-mini", n_lanes=4, lane_width=3.5, heading=0.6,
                  scenes=("scene-0061", "scene-0103"), samples_per_scene=3, sweeps_between=4,
                  location="singapore-onenorth", image_size=(1600, 900)) -> World:
    """Write the tiny dataset under ``root``; returns the World that made it."""
    world = World(n_lanes, lane_width, heading)
    root = Path(root)
    T = {name: [] for name in ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
                               "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")}
    T["sensor"] = [{"token": "sensor_cam", "channel": "CAM_FRONT", "modality": "camera"},
                   {"token": "sensor_lidar", "channel": "LIDAR_TOP", "modality": "lidar"}]
    T["calibrated_sensor"] = [
        {"token": "calib_cam", "sensor_token": "sensor_cam", "translation": CAM_TO_EGO[:3, 3].tolist(),
         "rotation": rot_to_quat(CAM_TO_EGO[:3, :3]).tolist(), "camera_intrinsic": K_FRONT.tolist()},
        {"token": "calib_lidar", "sensor_token": "sensor_lidar", "translation": LIDAR_TO_EGO[:3, 3].tolist(),
         "rotation": rot_to_quat(LIDAR_TO_EGO[:3, :3]).tolist(), "camera_intrinsic": []},
    ]
    T["visibility"] = [{"token": "1", "level": "v0-40", "description": "x"}]
    T["map"] = [{"token": "map_0", "log_tokens": [], "category": "semantic_prior", "filename": "maps/map_0.png"}]
    pts_world = world.ground_points()
    t0 = 1_600_000_000_000_000
    dt_sample = 500_000
    step = dt_sample // (sweeps_between + 1)
    for si, name in enumerate(scenes):
        log = _tok("log", si)
        T["log"].append({"token": log, "logfile": f"log{si}", "vehicle": "sim", "date_captured": "2026-01-01",
                         "location": location})
        T["map"][0]["log_tokens"].append(log)
        sample_toks = [_tok("sample", si, k) for k in range(samples_per_scene)]
        T["scene"].append({"token": _tok("scene", si), "log_token": log, "nbr_samples": samples_per_scene,
                           "first_sample_token": sample_toks[0], "last_sample_token": sample_toks[-1],
                           "name": name, "description": "fixture"})
        prev = {"CAM_FRONT": "", "LIDAR_TOP": ""}
        n_frames = (samples_per_scene - 1) * (sweeps_between + 1) + 1
        for f in range(n_frames):
            key = f % (sweeps_between + 1) == 0
            k = f // (sweeps_between + 1)
            ts = t0 + si * 100_000_000 + f * step
            t_rel = (ts - t0 - si * 100_000_000) * 1e-6
            if key:
                T["sample"].append({"token": sample_toks[k], "timestamp": ts, "scene_token": _tok("scene", si),
                                    "prev": sample_toks[k - 1] if k else "",
                                    "next": sample_toks[k + 1] if k + 1 < samples_per_scene else ""})
            for ch, lag in (("LIDAR_TOP", 0.0), ("CAM_FRONT", CAMERA_LAG_S)):
                if ch == "CAM_FRONT" and not key:
                    continue
                sd_tok = _tok("sd", ch, si, f)
                tsc = ts + int(lag * 1e6)
                pose = world.pose(t_rel + lag)
                T["ego_pose"].append({"token": sd_tok, "timestamp": tsc, "translation": pose[:3, 3].tolist(),
                                      "rotation": rot_to_quat(pose[:3, :3]).tolist()})
                folder = "samples" if key else "sweeps"
                if ch == "LIDAR_TOP":
                    fn = f"{folder}/LIDAR_TOP/log{si}__LIDAR_TOP__{tsc}.pcd.bin"
                    g2s = invert_transform(LIDAR_TO_EGO) @ invert_transform(pose)
                    p = np.zeros((len(pts_world), 5), np.float32)
                    p[:, :3] = transform_points(g2s, pts_world[:, :3])
                    p[:, 3] = pts_world[:, 3]
                    (root / fn).parent.mkdir(parents=True, exist_ok=True)
                    p.tofile(root / fn)
                    wh = (0, 0)
                else:
                    fn = f"{folder}/CAM_FRONT/log{si}__CAM_FRONT__{tsc}.jpg"
                    img = _image(world, pose @ CAM_TO_EGO, image_size)
                    (root / fn).parent.mkdir(parents=True, exist_ok=True)
                    cv2.imwrite(str(root / fn), img)
                    wh = image_size
                T["sample_data"].append({
                    "token": sd_tok, "sample_token": sample_toks[k if key else k + 1],
                    "ego_pose_token": sd_tok, "calibrated_sensor_token": "calib_lidar" if ch == "LIDAR_TOP" else "calib_cam",
                    "timestamp": tsc, "fileformat": "pcd" if ch == "LIDAR_TOP" else "jpg", "is_key_frame": key,
                    "height": wh[1], "width": wh[0], "filename": fn, "prev": prev[ch], "next": ""})
                if prev[ch]:
                    next(r for r in T["sample_data"] if r["token"] == prev[ch])["next"] = sd_tok
                prev[ch] = sd_tok
    for name, recs in T.items():
        _write(root / version / f"{name}.json", recs)
    _write(root / "maps" / "expansion" / f"{location}.json", _map_json(world))
    cv2.imwrite(str(root / "maps" / "map_0.png"), np.zeros((8, 8), np.uint8))
    return world


def test_fixture_is_consistent(tmp_path):
    from superfusion.datasets.nuscenes import NuScenesReader

    write_dataset(tmp_path, samples_per_scene=2, sweeps_between=1)
    r = NuScenesReader(tmp_path)
    assert r.check_integrity() == []
    assert r.scenes() == ["scene-0061", "scene-0103"]


def test_integrity_check_finds_dangling_tokens_and_missing_files(tmp_path):
    from superfusion.datasets.nuscenes import NuScenesReader

    write_dataset(tmp_path, samples_per_scene=2, sweeps_between=1)
    sd = json.loads((tmp_path / "v1.0-mini" / "sample_data.json").read_text())
    sd[0]["ego_pose_token"] = "nope"
    (tmp_path / "v1.0-mini" / "sample_data.json").write_text(json.dumps(sd))
    (tmp_path / sd[1]["filename"]).unlink()
    problems = NuScenesReader(tmp_path).check_integrity()
    assert any("ego_pose_token 'nope'" in p for p in problems)
    assert any(sd[1]["filename"] in p for p in problems)
