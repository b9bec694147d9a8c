"""The 13 nuScenes tables of a simulated dataset (the format: docs/design.md).

``Tables`` accumulates records and writes ``<dataroot>/<version>/<table>.json``. Tokens
are deterministic (md5 of their parts). Sensor files follow the nuScenes layout:
``samples/<CHANNEL>/<logfile>__<CHANNEL>__<timestamp>.<ext>`` for key frames and
``sweeps/<CHANNEL>/...`` for the others.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from superfusion.runtime.geometry import rot_to_quat

from .map import make_token

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor", "ego_pose", "log",
          "scene", "sample", "sample_data", "sample_annotation", "map")

_CATEGORIES = (
    ("vehicle.car", "Vehicle designed primarily for personal use."),
    ("vehicle.truck", "Vehicles primarily designed to haul cargo."),
    ("human.pedestrian.adult", "Adult subcategory."),
    ("movable_object.barrier", "Temporary road barrier."),
)
_ATTRIBUTES = (("vehicle.moving", "Vehicle is moving."), ("vehicle.parked", "Vehicle is stationary, parked."),
               ("vehicle.stopped", "Vehicle, with a driver inside, is stationary."))
_VISIBILITY = (("1", "v0-40"), ("2", "v40-60"), ("3", "v60-80"), ("4", "v80-100"))


class Tables:
    """Records of all 13 tables; ``add_*`` helpers keep the references consistent."""

    def __init__(self, version: str):
        self.version = version
        self.t: dict[str, list] = {k: [] for k in TABLES}
        for name, desc in _CATEGORIES:
            self.t["category"].append({"token": make_token("category", name), "name": name, "description": desc})
        for name, desc in _ATTRIBUTES:
            self.t["attribute"].append({"token": make_token("attribute", name), "name": name, "description": desc})
        for tok, level in _VISIBILITY:
            self.t["visibility"].append({"token": tok, "level": level, "description": f"visibility {level}"})
        self.sensor_tokens: dict[str, str] = {}

    def sensor(self, channel: str) -> str:
        if channel not in self.sensor_tokens:
            tok = make_token("sensor", channel)
            self.sensor_tokens[channel] = tok
            self.t["sensor"].append({"token": tok, "channel": channel,
                                     "modality": "lidar" if channel.startswith("LIDAR") else "camera"})
        return self.sensor_tokens[channel]

    def calibrated_sensor(self, key: str, channel: str, T: np.ndarray, K: np.ndarray | None) -> str:
        """A sensor -> ego calibration record (T 4x4; K 3x3 for cameras)."""
        tok = make_token("calibrated_sensor", key, channel)
        self.t["calibrated_sensor"].append({
            "token": tok, "sensor_token": self.sensor(channel),
            "translation": [float(v) for v in T[:3, 3]], "rotation": [float(v) for v in rot_to_quat(T[:3, :3])],
            "camera_intrinsic": [] if K is None else np.asarray(K, float).tolist(),
        })
        return tok

    def ego_pose(self, token: str, T: np.ndarray, timestamp: int) -> str:
        self.t["ego_pose"].append({"token": token, "timestamp": int(timestamp),
                                   "rotation": [float(v) for v in rot_to_quat(T[:3, :3])],
                                   "translation": [float(v) for v in T[:3, 3]]})
        return token

    def log(self, token: str, logfile: str, vehicle: str, date: str, location: str) -> None:
        self.t["log"].append({"token": token, "logfile": logfile, "vehicle": vehicle, "date_captured": date,
                              "location": location})

    def map(self, location: str, log_tokens: list[str], filename: str) -> None:
        self.t["map"].append({"token": make_token("map", location), "log_tokens": list(log_tokens),
                              "category": "semantic_prior", "filename": filename})

    def write(self, dataroot: Path) -> Path:
        root = Path(dataroot) / self.version
        root.mkdir(parents=True, exist_ok=True)
        for name in TABLES:
            (root / f"{name}.json").write_text(json.dumps(self.t[name], indent=0))
        return root


def link_chain(records: list[dict]) -> None:
    """Fill ``prev`` / ``next`` of records in order ("" at the ends)."""
    for i, r in enumerate(records):
        r["prev"] = records[i - 1]["token"] if i > 0 else ""
        r["next"] = records[i + 1]["token"] if i + 1 < len(records) else ""
