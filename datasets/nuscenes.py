"""The nuScenes-format reader: every consumer reads real nuScenes and the simulator's
output through this one class (format: docs/design.md).

Only the format is assumed, not the devkit. Tables are loaded lazily from
``<dataroot>/<version>/<table>.json``; sensor files are read on demand.

Frames returned by ``NuScenesReader.frame``:
- image: CAM_FRONT key frame, RGB uint8 at its native size;
- points: LIDAR_TOP key frame plus up to ``sweeps`` previous sweeps, all moved into the
  KEY frame's ego frame (``points_frame="ego"``): sweep -> its ego -> global -> key ego.
  Columns x, y, z (metres), intensity, dt (seconds the sweep is older than the key frame);
- calibration: CAM_FRONT intrinsics; ``cam_to_ego`` maps the camera into the key LiDAR
  frame's ego frame (the ego motion between the camera and LiDAR timestamps folded in,
  as the devkit does when it projects points); ``lidar_to_ego`` from calibrated_sensor;
- ego_pose: 4x4 ego -> global of the LIDAR_TOP key frame; timestamp: the sample's (us).
Returns from the car itself (within 1 m of the LiDAR in x and y) are dropped, as the
devkit does; ``min_distance=0`` keeps every point.

``preprocessing="public"`` reads a frame as the authors' loader does (``frame_options``
gives a model's reader arguments): the close-point box is 2.2 m (``lidar_min_distance``)
in each sweep's own sensor frame, a sweep's dt is 1e-6 t_key - 1e-6 t_sweep (their
float64 steps), and ``cam_to_ego`` is the camera's calibrated_sensor alone, used as
camera -> LiDAR ego with no ego motion between the two timestamps.
"""
from __future__ import annotations

import json
import math
from functools import cached_property, reduce
from pathlib import Path

import cv2
import numpy as np

from superfusion.runtime.config import PREPROCESSINGS, ModelConfig
from superfusion.runtime.errors import DatasetError, InputError
from superfusion.runtime.geometry import invert_transform, make_transform, transform_points
from superfusion.runtime.images import check_image_data, image_header, image_warnings
from superfusion.runtime.public import reader_options
from superfusion.runtime.types import Calibration, Frame, MapElement

from .map_expansion import DEFAULT_PATCH, MapExpansion, map_path
from .splits import load_split_file, official_scene_name, split_scenes

TABLES = ("category", "attribute", "visibility", "instance", "sensor", "calibrated_sensor",
          "ego_pose", "log", "scene", "sample", "sample_data", "sample_annotation", "map")

#: (table, field) -> referenced table, for ``check_integrity``; "" means "no reference".
REFERENCES = {
    ("calibrated_sensor", "sensor_token"): "sensor",
    ("scene", "log_token"): "log",
    ("scene", "first_sample_token"): "sample",
    ("scene", "last_sample_token"): "sample",
    ("sample", "scene_token"): "scene",
    ("sample", "prev"): "sample",
    ("sample", "next"): "sample",
    ("sample_data", "sample_token"): "sample",
    ("sample_data", "ego_pose_token"): "ego_pose",
    ("sample_data", "calibrated_sensor_token"): "calibrated_sensor",
    ("sample_data", "prev"): "sample_data",
    ("sample_data", "next"): "sample_data",
    ("sample_annotation", "sample_token"): "sample",
    ("sample_annotation", "instance_token"): "instance",
    ("sample_annotation", "visibility_token"): "visibility",
    ("sample_annotation", "attribute_tokens"): "attribute",
    ("sample_annotation", "prev"): "sample_annotation",
    ("sample_annotation", "next"): "sample_annotation",
    ("instance", "category_token"): "category",
    ("instance", "first_annotation_token"): "sample_annotation",
    ("instance", "last_annotation_token"): "sample_annotation",
    ("map", "log_tokens"): "log",
}

CAMERA = "CAM_FRONT"
LIDAR = "LIDAR_TOP"
#: the close-point box (metres, |x| and |y| in the sensor frame) of the project's frames
DEFAULT_MIN_DISTANCE = 1.0


def frame_options(config: ModelConfig) -> dict:
    """The reader arguments (``NuScenesReader.frame`` / ``points`` / ``calibration``) that
    give a model's frames: nothing for the project's preprocessing; for the authors'
    (``preprocessing == "public"``) their loader's conventions, with the close-point box
    of ``config.lidar_min_distance`` (2.2 m) in each sweep's sensor frame."""
    return reader_options(config)


def devkit_rotation(q) -> np.ndarray:
    """The rotation matrix (3, 3) of a quaternion [w, x, y, z] in the float64 steps of the
    devkit's quaternion class (pyquaternion): normalised only when its squared norm is 1e-14
    or more off 1, then the lower-right block of the product of its left and right
    multiplication matrices (one 4 x 4 ``np.dot``). The authors' loader builds every
    transform this way; ``geometry.quat_to_rot`` differs from it in the last bits, which
    moved 2 of 300,000 points of real nuScenes frames by one float32 step."""
    q = np.array([float(e) for e in q])
    squared = np.dot(q, q)
    if not abs(1.0 - squared) < 1e-14:
        norm = math.sqrt(squared)
        if norm > 0:
            q = q / norm
    w, x, y, z = q
    left = np.array([[w, -x, -y, -z], [x, w, -z, y], [y, z, w, -x], [z, -y, x, w]])
    right = np.array([[w, -x, -y, -z], [x, w, z, -y], [y, -z, w, x], [z, y, -x, w]])
    return np.dot(left, right.conj().transpose())[1:][:, 1:]


def devkit_transform(record: dict, inverse: bool = False) -> np.ndarray:
    """4x4 transform of a calibrated_sensor / ego_pose record (or its inverse) in the
    devkit's float64 steps (``devkit_rotation``; the inverse's translation as R^T (-t))."""
    R = devkit_rotation(record["rotation"])
    T = np.eye(4)
    if inverse:
        R_inv = R.T
        T[:3, :3] = R_inv
        T[:3, 3] = R_inv.dot(np.transpose(-np.array(record["translation"])))
    else:
        T[:3, :3] = R
        T[:3, 3] = np.transpose(np.array(record["translation"]))
    return T


def _checked_preprocessing(preprocessing: str) -> bool:
    if preprocessing not in PREPROCESSINGS:
        raise DatasetError(f"preprocessing: expected one of {PREPROCESSINGS}, got {preprocessing!r}")
    return preprocessing == "public"


def pose_matrix(record: dict) -> np.ndarray:
    """4x4 transform of a calibrated_sensor (sensor -> ego) or ego_pose (ego -> global) record."""
    return make_transform(np.asarray(record["rotation"], dtype=np.float64), record["translation"])


def load_pcd_bin(path: str | Path, columns: int = 5) -> np.ndarray:
    """A nuScenes ``.pcd.bin``: float32 (N, 5) [x, y, z, intensity, ring], sensor frame."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"LiDAR file not found: {p}")
    size = p.stat().st_size
    if size % (4 * columns):
        raise DatasetError(f"LiDAR file {p}: {size} bytes is not whole float32 x{columns} records "
                           f"(a multiple of {4 * columns}): truncated?")
    raw = np.fromfile(p, dtype=np.float32)
    return raw.reshape(-1, columns)


def sweeps_in(points: np.ndarray) -> int:
    """How many EARLIER sweeps (besides the key frame) points (N, 5) hold, by their dt."""
    if len(points) == 0:
        return 0
    return max(0, int(len(np.unique(np.asarray(points)[:, 4]))) - 1)


def load_image(path: str | Path, warnings: list[str] | None = None) -> np.ndarray:
    """An image file as RGB uint8 (H, W, 3); a truncated or non-JPEG/PNG file is a
    ``DatasetError`` naming it (OpenCV would decode half a JPEG silently). Damage that
    still decodes (corrupt JPEG data, ``runtime.images.image_warnings``) is appended to
    ``warnings`` when a list is given; the pixels are OpenCV's either way."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"camera image not found: {p}")
    data = p.read_bytes()
    try:
        image_header(data, str(p))
        check_image_data(data, str(p))  # too many scans, or too little data for the frame
    except InputError as e:
        raise DatasetError(f"camera image {p}: {e.got}") from None
    bgr = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise DatasetError(f"camera image {p} could not be decoded")
    if warnings is not None:
        warnings.extend(image_warnings(data, "image"))
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


class NuScenesReader:
    """Reads a nuScenes-format ``dataroot`` (with ``<dataroot>/<version>/*.json``)."""

    def __init__(self, dataroot: str | Path, version: str = "v1.0-mini"):
        self.dataroot = Path(dataroot)
        self.version = version
        if not self.dataroot.is_dir():
            raise DatasetError(f"dataroot not found: {self.dataroot}")
        self.table_dir = self.dataroot / version
        if not self.table_dir.is_dir():
            found = sorted(p.name for p in self.dataroot.iterdir() if p.is_dir() and p.name.startswith("v1.0"))
            raise DatasetError(f"version folder not found: {self.table_dir} (versions here: {found or 'none'})")
        self._tables: dict[str, list[dict]] = {}
        self._index: dict[str, dict[str, dict]] = {}
        self._maps: dict[str, MapExpansion] = {}

    # -- tables ---------------------------------------------------------------------
    def table(self, name: str) -> list[dict]:
        """All records of a table (loaded once)."""
        if name not in self._tables:
            path = self.table_dir / f"{name}.json"
            if not path.is_file():
                raise DatasetError(f"table file not found: {path}")
            try:
                with open(path) as f:
                    recs = json.load(f)
            except (OSError, json.JSONDecodeError) as e:
                raise DatasetError(f"table file {path} is not readable JSON: {e}") from None
            if not isinstance(recs, list):
                raise DatasetError(f"table file {path}: expected a JSON list of records")
            self._tables[name] = recs
        return self._tables[name]

    def get(self, name: str, token: str) -> dict:
        """The record of ``token`` in table ``name``; DatasetError naming the token if unknown."""
        if name not in self._index:
            self._index[name] = {r["token"]: r for r in self.table(name)}
        rec = self._index[name].get(token)
        if rec is None:
            raise DatasetError(f"unknown {name} token '{token}' in {self.table_dir / (name + '.json')}")
        return rec

    @cached_property
    def _channel_of_calib(self) -> dict[str, str]:
        sensors = {s["token"]: s["channel"] for s in self.table("sensor")}
        return {c["token"]: sensors.get(c["sensor_token"], "") for c in self.table("calibrated_sensor")}

    @cached_property
    def _key_data(self) -> dict[str, dict[str, str]]:
        """sample token -> {channel: key-frame sample_data token}."""
        out: dict[str, dict[str, str]] = {}
        chan = self._channel_of_calib
        for sd in self.table("sample_data"):
            if sd.get("is_key_frame", False):
                out.setdefault(sd["sample_token"], {})[chan.get(sd["calibrated_sensor_token"], "")] = sd["token"]
        return out

    def channel(self, sample_data_token: str) -> str:
        """Sensor channel (e.g. LIDAR_TOP) of a sample_data record."""
        sd = self.get("sample_data", sample_data_token)
        return self._channel_of_calib.get(sd["calibrated_sensor_token"], "")

    def key_sample_data(self, sample_token: str, channel: str) -> dict:
        """The key-frame sample_data record of ``channel`` in a sample."""
        self.get("sample", sample_token)
        token = self._key_data.get(sample_token, {}).get(channel)
        if token is None:
            raise DatasetError(f"sample '{sample_token}' has no key-frame {channel} sample_data")
        return self.get("sample_data", token)

    def path(self, sample_data: dict) -> Path:
        """Absolute path of a sample_data record's file."""
        return self.dataroot / sample_data["filename"]

    # -- scenes and samples ----------------------------------------------------------------
    def scenes(self) -> list[str]:
        """Scene names in table order."""
        return [s["name"] for s in self.table("scene")]

    @cached_property
    def _scene_by_name(self) -> dict[str, dict]:
        return {s["name"]: s for s in self.table("scene")}

    @cached_property
    def _scenes_by_official_name(self) -> dict[str, list[str]]:
        out: dict[str, list[str]] = {}
        for n in self.scenes():
            out.setdefault(official_scene_name(n), []).append(n)
        return out

    def resolve_scene(self, name: str) -> str | None:
        """The name of the dataset's scene ``name``, or None when there is none. A simulated
        scene (``scene-0061-s5``: the official name it carries, then its world's seed) also
        answers to its official name ``scene-0061`` when it is the only one that carries it,
        so lists of official names (benchmark definitions, split files) select it;
        DatasetError when several scenes carry it."""
        if name in self._scene_by_name:
            return name
        carrying = self._scenes_by_official_name.get(name, [])
        if len(carrying) > 1:
            raise DatasetError(f"scene '{name}' is ambiguous in {self.table_dir}: {', '.join(carrying)} carry it "
                               "(name one of them)")
        return carrying[0] if carrying else None

    def scene_samples(self, scene: str) -> list[str]:
        """Sample tokens of a scene, in time order (following ``first_sample_token``/``next``)."""
        resolved = self.resolve_scene(scene)
        rec = self._scene_by_name.get(resolved) if resolved is not None else None
        if rec is None:
            raise DatasetError(f"unknown scene '{scene}' in {self.table_dir} (scenes: {', '.join(self.scenes()[:10])}...)")
        out, tok = [], rec["first_sample_token"]
        seen = set()
        while tok and tok not in seen:
            seen.add(tok)
            out.append(tok)
            tok = self.get("sample", tok).get("next", "")
        return out

    def sample_tokens(self, scene: str | None = None, split: str | None = None,
                      scenes: list[str] | None = None) -> list[str]:
        """Sample tokens in scene order, then time order.

        ``scene``: one scene name; ``split``: an official split name (see datasets.splits)
        or a path to a text file of scene names; ``scenes``: a custom list of scene names.
        With none of them, every sample of every scene. Split scenes absent from this
        dataset are skipped (a split with none of its scenes here is an error)."""
        if sum(x is not None for x in (scene, split, scenes)) > 1:
            raise DatasetError("sample_tokens: give at most one of scene, split, scenes")
        if scene is not None:
            names = [scene]
        elif scenes is not None:
            names = list(scenes)
        elif split is not None:
            wanted = (load_split_file(split) if Path(split).suffix in (".txt", ".lst")
                      else split_scenes(split, self.scenes()))
            names = [n for n in wanted if self.resolve_scene(n) is not None]
            if not names:
                raise DatasetError(f"split '{split}': none of its {len(wanted)} scenes is in {self.table_dir}")
        else:
            names = self.scenes()
        return [t for n in names for t in self.scene_samples(n)]

    def scene_of(self, sample_token: str) -> dict:
        return self.get("scene", self.get("sample", sample_token)["scene_token"])

    def location(self, sample_token: str) -> str:
        """Map location (e.g. 'boston-seaport') of a sample's log."""
        return self.get("log", self.scene_of(sample_token)["log_token"])["location"]

    # -- sensors ------------------------------------------------------------------------
    def ego_pose(self, sample_data: dict) -> np.ndarray:
        """4x4 ego -> global at a sample_data record's timestamp."""
        return pose_matrix(self.get("ego_pose", sample_data["ego_pose_token"]))

    def sensor_to_ego(self, sample_data: dict) -> np.ndarray:
        """4x4 sensor -> ego of a sample_data record (its calibrated_sensor)."""
        return pose_matrix(self.get("calibrated_sensor", sample_data["calibrated_sensor_token"]))

    def lidar_sweeps(self, sample_token: str, sweeps: int = 0) -> list[dict]:
        """The key LIDAR_TOP sample_data and up to ``sweeps`` previous ones, newest first."""
        if sweeps < 0:
            raise DatasetError(f"sweeps: expected >= 0, got {sweeps}")
        sd = self.key_sample_data(sample_token, LIDAR)
        out = [sd]
        while len(out) <= sweeps and out[-1].get("prev"):
            out.append(self.get("sample_data", out[-1]["prev"]))
        return out

    def points(self, sample_token: str, sweeps: int = 0, min_distance: float = DEFAULT_MIN_DISTANCE,
               skip_missing: bool = False, preprocessing: str = "project") -> np.ndarray:
        """LiDAR points (N, 5) float32 [x, y, z, intensity, dt] in the KEY frame's ego frame.

        Points with |x| and |y| both under ``min_distance`` metres in their own sensor frame
        (returns from the car itself, and the no-return firings real files store at the
        origin) are dropped, as the devkit does (its default 1 m). With ``skip_missing``
        an earlier sweep whose file is absent is left out (the key frame's never is);
        ``sweeps_found`` says how many were used. ``preprocessing="public"``: dt as the
        authors compute it, 1e-6 t_key - 1e-6 t_sweep in float64, and the transforms in the
        devkit's float64 steps (``devkit_transform``, one homogeneous 4 x N product), so
        the float32 points are theirs bit for bit (module docstring)."""
        public = _checked_preprocessing(preprocessing)
        records = self.lidar_sweeps(sample_token, sweeps)
        key = records[0]
        global_to_key = invert_transform(self.ego_pose(key))
        chunks = []
        for k, sd in enumerate(records):
            path = self.path(sd)
            if k > 0 and skip_missing and not path.is_file():
                continue
            raw = load_pcd_bin(path)
            if min_distance > 0:
                raw = raw[~((np.abs(raw[:, 0]) < min_distance) & (np.abs(raw[:, 1]) < min_distance))]
            pts = np.empty((len(raw), 5), np.float32)
            if public:
                T = reduce(np.dot, [devkit_transform(self.get("ego_pose", key["ego_pose_token"]), inverse=True),
                                    devkit_transform(self.get("ego_pose", sd["ego_pose_token"])),
                                    devkit_transform(self.get("calibrated_sensor", sd["calibrated_sensor_token"]))])
                pts[:, :3] = T.dot(np.vstack((raw[:, :3].T, np.ones(len(raw)))))[:3, :].T
                pts[:, 4] = 1e-6 * key["timestamp"] - 1e-6 * sd["timestamp"]
            else:
                T = global_to_key @ self.ego_pose(sd) @ self.sensor_to_ego(sd)
                pts[:, :3] = transform_points(T, raw[:, :3].astype(np.float64))
                pts[:, 4] = (key["timestamp"] - sd["timestamp"]) * 1e-6
            pts[:, 3] = raw[:, 3]
            chunks.append(pts)
        return np.concatenate(chunks, axis=0)

    def calibration(self, sample_token: str, preprocessing: str = "project") -> Calibration:
        """CAM_FRONT intrinsics and camera/LiDAR -> key-LiDAR-ego transforms of a sample.
        ``preprocessing="public"``: ``cam_to_ego`` is the camera's calibrated_sensor alone
        (camera -> ego at the camera's timestamp, taken as the LiDAR's ego), as the
        authors' loader uses it."""
        public = _checked_preprocessing(preprocessing)
        cam = self.key_sample_data(sample_token, CAMERA)
        lidar = self.key_sample_data(sample_token, LIDAR)
        calib = self.get("calibrated_sensor", cam["calibrated_sensor_token"])
        K = np.asarray(calib.get("camera_intrinsic") or [], dtype=np.float64)
        if K.shape != (3, 3):
            raise DatasetError(f"calibrated_sensor '{calib['token']}' ({CAMERA}) has no 3x3 camera_intrinsic")
        if public:
            cam_to_ego = devkit_transform(calib)
        else:
            cam_to_ego = invert_transform(self.ego_pose(lidar)) @ self.ego_pose(cam) @ pose_matrix(calib)
        size = (int(cam.get("width") or 0), int(cam.get("height") or 0))
        return Calibration(K, cam_to_ego, self.sensor_to_ego(lidar), size)

    def frame(self, sample_token: str, sweeps: int = 0, min_distance: float = DEFAULT_MIN_DISTANCE,
              skip_missing_sweeps: bool = False, preprocessing: str = "project") -> Frame:
        """One sample as a ``Frame`` (see the module docstring for frames and units);
        ``sweeps`` earlier LiDAR sweeps are added, ``min_distance`` and
        ``skip_missing_sweeps``: see ``points``. The frame's ``sweeps`` holds how many
        earlier sweeps its points really contain, its ``warnings`` what reading the files
        noticed (corrupt JPEG data: ``load_image``). ``preprocessing="public"``: the
        authors' conventions (module docstring; ``frame_options`` gives a model's)."""
        _checked_preprocessing(preprocessing)
        sample = self.get("sample", sample_token)
        cam = self.key_sample_data(sample_token, CAMERA)
        warnings: list[str] = []
        image = load_image(self.path(cam), warnings)
        calib = self.calibration(sample_token, preprocessing)
        calib.image_size = (image.shape[1], image.shape[0])
        lidar = self.key_sample_data(sample_token, LIDAR)
        points = self.points(sample_token, sweeps, min_distance, skip_missing=skip_missing_sweeps,
                             preprocessing=preprocessing)
        return Frame(
            image=image,
            points=points,
            sweeps=sweeps_in(points),
            calibration=calib,
            points_frame="ego",
            ego_pose=self.ego_pose(lidar),
            token=sample_token,
            timestamp=int(sample["timestamp"]),
            scene=self.scene_of(sample_token)["name"],
            warnings=warnings,
        )

    # -- map ----------------------------------------------------------------------------
    def map_expansion(self, location: str) -> MapExpansion:
        """The map expansion of a location (loaded once)."""
        if location not in self._maps:
            self._maps[location] = MapExpansion(map_path(self.dataroot, location))
        return self._maps[location]

    def map_elements(self, sample_token: str, patch=DEFAULT_PATCH) -> list[MapElement]:
        """Vector map elements in EGO metres around the sample's LIDAR_TOP ego pose."""
        lidar = self.key_sample_data(sample_token, LIDAR)
        return self.map_expansion(self.location(sample_token)).elements_in_patch(self.ego_pose(lidar), patch)

    def map_elements_public(self, sample_token: str) -> list[MapElement]:
        """Ground truth as the authors' released evaluation builds it around the sample's
        LIDAR_TOP ego pose (``MapExpansion.elements_public``: 180 m patch centred on the
        ego, ego metres); the ``superfusion-public`` AP protocol scores against it."""
        lidar = self.key_sample_data(sample_token, LIDAR)
        pose = self.get("ego_pose", lidar["ego_pose_token"])
        return self.map_expansion(self.location(sample_token)).elements_public(pose["translation"], pose["rotation"])

    # -- checks ---------------------------------------------------------------------------
    def check_integrity(self, files: bool = True) -> list[str]:
        """Problems found (empty list = consistent): missing tables, dangling tokens, logs
        in no map record, missing map PNGs and (``files``) missing sensor files."""
        problems = []
        for name in TABLES:
            try:
                self.table(name)
            except DatasetError as e:
                problems.append(str(e))
        if problems:
            return problems
        tokens = {name: {r["token"] for r in self.table(name)} for name in TABLES}
        for (name, fld), target in REFERENCES.items():
            for r in self.table(name):
                v = r.get(fld, "")
                for t in (v if isinstance(v, list) else [v]):
                    if t and t not in tokens[target]:
                        problems.append(f"{name} '{r['token']}': {fld} '{t}' is not in {target}")
        if not self.table("map"):
            problems.append("map table is empty")
        mapped = {t for m in self.table("map") for t in m.get("log_tokens", [])}
        for lg in self.table("log"):
            if lg["token"] not in mapped:
                problems.append(f"log '{lg['token']}' is in no map record's log_tokens")
        for m in self.table("map"):
            if not (self.dataroot / m.get("filename", "")).is_file():
                problems.append(f"map '{m['token']}': file {self.dataroot / m.get('filename', '')} not found")
        for s in self.table("sample"):
            if s["token"] in self._key_data and LIDAR in self._key_data[s["token"]]:
                sd = self.get("sample_data", self._key_data[s["token"]][LIDAR])
                if sd["timestamp"] != s["timestamp"]:
                    problems.append(f"sample '{s['token']}': timestamp differs from its LIDAR_TOP key frame")
        if files:
            for sd in self.table("sample_data"):
                if not self.path(sd).is_file():
                    problems.append(f"sample_data '{sd['token']}': file {self.path(sd)} not found")
        return problems
