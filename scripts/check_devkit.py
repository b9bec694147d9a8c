"""Load a simulated dataset with the official nuscenes-devkit (run it in a venv that has
nuscenes-devkit 1.2.0 and numpy < 2; the project itself does not depend on the devkit).

    python scripts/check_devkit.py DATAROOT [VERSION]

Checks NuScenes(version, dataroot), LidarPointCloud.from_file, get_sample_data and
get_boxes on every key frame of the first scene, NuScenesMap per location, and that the map explorer's get_records_in_patch
around each ego pose finds the lines and polygons written in the map expansion.
Exits non-zero on the first failure.
"""
import sys

import numpy as np
from nuscenes.map_expansion.map_api import NuScenesMap
from nuscenes.nuscenes import NuScenes
from nuscenes.utils.data_classes import LidarPointCloud
from nuscenes.utils.splits import create_splits_scenes


def main(dataroot: str, version: str = "v1.0-mini") -> int:
    nusc = NuScenes(version=version, dataroot=dataroot, verbose=True)
    names = {s["name"] for s in nusc.scene}
    splits = create_splits_scenes()
    for split in ("mini_train", "mini_val", "train", "val"):
        print(f"split {split}: {len(names & set(splits[split]))} scenes")
    scene = nusc.scene[0]
    tok = scene["first_sample_token"]
    n = 0
    while tok:
        sample = nusc.get("sample", tok)
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pc = LidarPointCloud.from_file(nusc.get_sample_data_path(sd["token"]))
        assert pc.points.shape[0] == 4 and pc.points.shape[1] > 1000, pc.points.shape
        _, boxes, K = nusc.get_sample_data(sample["data"]["CAM_FRONT"])
        assert K.shape == (3, 3)
        n_boxes = len(nusc.get_boxes(sample["data"]["LIDAR_TOP"]))
        n += 1
        tok = sample["next"]
    print(f"scene {scene['name']}: {n} key frames, LidarPointCloud ok ({pc.points.shape[1]} points in the last), "
          f"{len(nusc.sample_annotation)} annotations / {len(nusc.instance)} instances, {n_boxes} boxes in the last")
    maps = {}
    layers = ["road_divider", "lane_divider", "ped_crossing", "road_segment", "lane", "drivable_area", "walkway"]
    total = {k: 0 for k in layers}
    for s in nusc.scene:
        loc = nusc.get("log", s["log_token"])["location"]
        if loc not in maps:
            maps[loc] = NuScenesMap(dataroot=dataroot, map_name=loc)
        nmap = maps[loc]
        sample = nusc.get("sample", s["first_sample_token"])
        sd = nusc.get("sample_data", sample["data"]["LIDAR_TOP"])
        pose = nusc.get("ego_pose", sd["ego_pose_token"])
        x, y = pose["translation"][:2]
        recs = nmap.get_records_in_patch((x - 60, y - 60, x + 60, y + 60), layers, mode="intersect")
        for k in layers:
            total[k] += len(recs[k])
        assert recs["road_segment"] and recs["lane"] and recs["drivable_area"], (s["name"], recs)
        assert recs["lane_divider"] or recs["road_divider"], s["name"]
        # the explorer's geometry: lines come back as shapely LineStrings in global metres
        lines = nmap.explorer._get_layer_line((x - 60, y - 60, x + 60, y + 60), 0.0, "lane_divider") \
            if hasattr(nmap.explorer, "_get_layer_line") else []
        lane = nmap.get_closest_lane(x, y, radius=5)
        assert lane, f"no lane near the ego in {s['name']}"
        path = nmap.discretize_lanes([lane], 0.5)[lane]
        d = np.min(np.hypot(np.array(path)[:, 0] - x, np.array(path)[:, 1] - y))
        assert d < 2.5, f"ego {d:.2f} m from its lane centre in {s['name']}"
        mask = nmap.get_map_mask((x, y, 60, 60), 0.0, ["drivable_area", "ped_crossing", "lane_divider"], (300, 300))
        assert mask[0].sum() > 0, "empty drivable mask"
        print(f"{s['name']} @ {loc}: " + ", ".join(f"{k} {len(recs[k])}" for k in layers)
              + f"; closest lane {d:.2f} m; {len(lines)} divider lines via explorer")
    print("records in patches:", total)
    print("DEVKIT CHECK OK")
    return 0


if __name__ == "__main__":
    sys.exit(main(*sys.argv[1:]))
