"""Core types exchanged between components (datasets, runtime, postprocess, service).

Frames and units follow docs/design.md: ego x forward, y left, z up, origin on the ground;
camera OpenCV axes; metres, seconds; transforms are 4x4 sensor -> ego matrices.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from .errors import CalibrationError, InputError


@dataclass(frozen=True)
class ClassSpec:
    """One row of the class table: what every part of the project needs to know of a class."""

    name: str  #: machine name: files, the REST API, HDMapNet's vector classes
    label: str  #: name for people (tables, legends)
    colour: tuple[int, int, int]  #: RGB in every picture (``class_colour_bgr`` for OpenCV)
    loss_weight: float  #: CE weight of the default training recipe (rare classes weigh more)


#: The one class table of the project: row i is class id i (0 is background); the map
#: element classes follow in raster draw order (a later class wins where lines overlap).
#: Ped crossings cover ~1.7 % of the simulated BEV pixels (dividers 11 %, boundaries 12 %):
#: unweighted, the small model never predicted one in 400 steps, hence their weight.
CLASS_TABLE = (
    ClassSpec("background", "Background", (0, 0, 0), 1.0),
    ClassSpec("divider", "Divider", (255, 190, 40), 2.0),
    ClassSpec("ped_crossing", "Ped crossing", (60, 170, 255), 4.0),
    ClassSpec("boundary", "Boundary", (255, 70, 70), 2.0),
)
#: Class names by id (0 is background).
CLASSES = tuple(c.name for c in CLASS_TABLE)
CLASS_IDS = {name: i for i, name in enumerate(CLASSES)}
#: the map element classes (every class but background), in id order = raster draw order
LINE_CLASSES = tuple(range(1, len(CLASSES)))
#: their names, in the same order (the REST API's element types, the tables' columns)
LINE_CLASS_NAMES = tuple(CLASSES[c] for c in LINE_CLASSES)
#: names for people (tables, legends)
CLASS_LABELS = {c: CLASS_TABLE[c].label for c in LINE_CLASSES}
#: one palette for every picture (RGB; ``class_colour_bgr`` for OpenCV drawing)
CLASS_COLOURS = {c: CLASS_TABLE[c].colour for c in LINE_CLASSES}
#: per-class CE weights (background first) of the default training recipe
CLASS_LOSS_WEIGHTS = tuple(c.loss_weight for c in CLASS_TABLE)
#: the ego car and its path in the same pictures (RGB): green, far from every class colour
EGO_COLOUR = (90, 220, 90)
NUM_DIRECTIONS = 36
EMBEDDING_DIM = 16

def class_colour_bgr(cls: int) -> tuple[int, int, int]:
    """The picture colour of a class as OpenCV's BGR (grey for an unknown id)."""
    r, g, b = CLASS_COLOURS.get(int(cls), (200, 200, 200))
    return (b, g, r)


#: Columns of ``Frame.points``.
POINT_COLUMNS = ("x", "y", "z", "intensity", "dt")


def _close(a: np.ndarray, b, atol: float = 1e-8) -> bool:
    """``np.allclose(a, b, atol=atol)`` for finite ``a`` (rtol 1e-5), without its ~60 us of
    generic machinery: checked on every frame, these small matrices cost more there than
    the arithmetic."""
    b = np.asarray(b, dtype=np.float64)
    return bool((np.abs(a - b) <= atol + 1e-5 * np.abs(b)).all())


_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


def _check_transform(name: str, T) -> np.ndarray:
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise CalibrationError(name, "a finite 4x4 matrix", f"shape {T.shape}")
    R = T[:3, :3]
    if not _close(R @ R.T, _EYE3, atol=1e-4) or abs(np.linalg.det(R) - 1) > 1e-4:
        raise CalibrationError(name, "a rigid transform (orthonormal rotation, det +1)")
    if not _close(T[3], _LAST_ROW):
        raise CalibrationError(name, "a last row of [0, 0, 0, 1]")
    return T


@dataclass
class Calibration:
    """Camera + LiDAR calibration of one frame.

    intrinsics: (3, 3) pinhole matrix for an image of ``image_size`` = (width, height) pixels.
    cam_to_ego: (4, 4) camera (OpenCV axes) -> ego.   lidar_to_ego: (4, 4) LiDAR -> ego.
    """

    intrinsics: np.ndarray
    cam_to_ego: np.ndarray
    lidar_to_ego: np.ndarray
    image_size: tuple[int, int]

    def __post_init__(self):
        self.intrinsics = np.asarray(self.intrinsics, dtype=np.float64)
        self.cam_to_ego = np.asarray(self.cam_to_ego, dtype=np.float64)
        self.lidar_to_ego = np.asarray(self.lidar_to_ego, dtype=np.float64)
        self.image_size = (int(self.image_size[0]), int(self.image_size[1]))

    def validate(self) -> "Calibration":
        """Raise ``CalibrationError`` naming the field that is malformed or singular."""
        K = self.intrinsics
        if K.shape != (3, 3) or not np.isfinite(K).all():
            raise CalibrationError("intrinsics", "a finite 3x3 matrix", f"shape {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or not _close(K[2], _LAST_ROW[1:]) or K[1, 0] != 0:
            raise CalibrationError("intrinsics", "[[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0")
        _check_transform("cam_to_ego", self.cam_to_ego)
        _check_transform("lidar_to_ego", self.lidar_to_ego)
        w, h = self.image_size
        if w <= 0 or h <= 0:
            raise CalibrationError("image_size", "positive (width, height)", str(self.image_size))
        return self

    def to_dict(self) -> dict:
        return {
            "intrinsics": self.intrinsics.tolist(),
            "cam_to_ego": self.cam_to_ego.tolist(),
            "lidar_to_ego": self.lidar_to_ego.tolist(),
            "image_size": list(self.image_size),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Calibration":
        for key in ("intrinsics", "cam_to_ego", "lidar_to_ego", "image_size"):
            if key not in d:
                raise CalibrationError(key, "a field of the calibration", "nothing")
        try:
            return cls(d["intrinsics"], d["cam_to_ego"], d["lidar_to_ego"], tuple(d["image_size"])).validate()
        except (TypeError, ValueError) as e:
            if isinstance(e, InputError):
                raise
            raise CalibrationError("calibration", "numeric matrices", str(e)) from None


@dataclass
class Frame:
    """One key frame's sensor data.

    image: (H, W, 3) uint8 RGB, CAM_FRONT at its native size.
    points: (N, 5) float32 [x, y, z, intensity, dt]; dt >= 0 is the time lag in seconds
        of the sweep the point came from (0 for the key frame). Coordinates are in the
        frame named by ``points_frame``: "lidar" (the sensor) or "ego" (the key frame's ego).
    ego_pose: (4, 4) ego -> global, when known.
    """

    image: np.ndarray
    points: np.ndarray
    calibration: Calibration
    points_frame: Literal["lidar", "ego"] = "lidar"
    ego_pose: np.ndarray | None = None
    token: str = ""
    timestamp: int | None = None
    scene: str | None = None
    sweeps: int | None = None  # earlier LiDAR sweeps in ``points`` (None: not known)
    # what reading the inputs noticed (e.g. corrupt JPEG data); the prediction's warnings repeat them
    warnings: list[str] = field(default_factory=list)

    def validate(self) -> "Frame":
        img = self.image
        if not isinstance(img, np.ndarray) or img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            got = f"{getattr(img, 'dtype', type(img).__name__)} {getattr(img, 'shape', '')}"
            raise InputError("image", "a (H, W, 3) uint8 RGB array", got)
        if img.shape[0] < 8 or img.shape[1] < 8:
            raise InputError("image", "at least 8x8 pixels", f"{img.shape[1]}x{img.shape[0]}")
        pts = self.points
        if not isinstance(pts, np.ndarray) or pts.ndim != 2 or pts.shape[1] != 5:
            raise InputError("points", "an (N, 5) array [x, y, z, intensity, dt]", f"shape {getattr(pts, 'shape', None)}")
        if not np.isfinite(pts).all():
            raise InputError("points", "finite values", "NaN or inf")
        if self.points_frame not in ("lidar", "ego"):
            raise InputError("points_frame", '"lidar" or "ego"', repr(self.points_frame))
        self.calibration.validate()
        return self


@dataclass
class MapElement:
    """One vector map element: ``cls`` (a class id of ``CLASS_TABLE``, not 0), a polyline
    ``points`` (K, 2) in ego metres ordered along the line, and a confidence in [0, 1]."""

    cls: int
    points: np.ndarray
    confidence: float = 1.0
    instance_id: int | None = None

    def __post_init__(self):
        self.points = np.asarray(self.points, dtype=np.float64).reshape(-1, 2)
        self.cls = int(self.cls)

    @property
    def class_name(self) -> str:
        return CLASSES[self.cls]


@dataclass
class MapPrediction:
    """The vector map of one frame, in the ego frame (``ego_pose`` maps it to global)."""

    token: str
    elements: list[MapElement] = field(default_factory=list)
    ego_pose: np.ndarray | None = None
    timings_ms: dict[str, float] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)  # what degraded this prediction (e.g. fewer sweeps)
