"""Decoding and validation of what clients send: image bytes, LiDAR buffers, calibration.

Every failure raises ``InputError`` naming the field and what was expected; the service
turns it into a 4xx. Nothing here imports fastapi, so batch jobs can reuse it.
"""
from __future__ import annotations

import base64
import binascii
import io
import json
from collections.abc import Sequence

import cv2
import numpy as np

from superfusion.runtime.errors import CalibrationError, InputError, TooLargeError
from superfusion.runtime.geometry import invert_transform, make_transform, transform_points
from superfusion.runtime.images import MAX_JPEG_SCANS, check_image_data, image_header, image_warnings
from superfusion.runtime.types import Calibration, Frame

#: Default cap on the points of one request (key frame + sweeps).
MAX_POINTS = 1_000_000
_PCD_RECORD = 5 * 4  # nuScenes .pcd.bin: float32 x, y, z, intensity, ring


#: Default cap on an image's pixels: four times a 1600x900 CAM_FRONT frame.
MAX_IMAGE_PIXELS = 4 * 1600 * 900


def decode_image(data: bytes, field: str = "image", max_pixels: int = MAX_IMAGE_PIXELS,
                 max_scans: int = MAX_JPEG_SCANS, warnings: list[str] | None = None) -> np.ndarray:
    """JPEG/PNG bytes -> (H, W, 3) uint8 RGB. The size is checked from the header BEFORE
    decoding (an image bomb of a few hundred bytes can claim 16000^2 pixels), so are a
    JPEG's scan count (at most ``max_scans``: a progressive file repeating one scan
    thousands of times is a CPU bomb) and whether its data can cover its frame at all
    (``runtime.images.check_image_data``); other formats are refused, and grey / grey +
    alpha images become RGB like colour ones. Damage that still decodes (corrupt JPEG data,
    ``runtime.images.image_warnings``) is appended to ``warnings`` when a list is given; the
    pixels are OpenCV's either way."""
    if not data:
        raise InputError(field, "a JPEG or PNG image", "an empty body")
    _fmt, w, h = image_header(data, field)
    if w < 8 or h < 8:
        raise InputError(field, "at least 8x8 pixels", f"{w}x{h}")
    if w * h > max_pixels:
        raise TooLargeError(field, f"at most {max_pixels} pixels (e.g. {int((max_pixels * 16 / 9) ** 0.5)}x"
                                   f"{int((max_pixels * 9 / 16) ** 0.5)})", f"{w}x{h}")
    check_image_data(data, field, max_scans)
    buf = np.frombuffer(data, dtype=np.uint8)
    img = cv2.imdecode(buf, cv2.IMREAD_UNCHANGED)
    if img is None:
        raise InputError(field, "a JPEG or PNG image", "bytes that do not decode as one")
    if warnings is not None:
        warnings.extend(image_warnings(data, field))
    if img.dtype != np.uint8:
        raise InputError(field, "an 8-bit image", f"{img.dtype} pixels")
    ch = 1 if img.ndim == 2 else img.shape[2]
    if ch not in (1, 2, 3, 4):
        raise InputError(field, "a grey, grey + alpha, RGB or RGBA image", f"{ch} channel(s)")
    conv = {1: cv2.COLOR_GRAY2RGB, 3: cv2.COLOR_BGR2RGB, 4: cv2.COLOR_BGRA2RGB}
    if ch == 2:  # grey + alpha: the alpha channel carries no light
        return cv2.cvtColor(np.ascontiguousarray(img[..., 0]), cv2.COLOR_GRAY2RGB)
    return cv2.cvtColor(img, conv[ch])


def decode_points(data: bytes, filename: str | None = None, field: str = "points",
                  max_points: int = MAX_POINTS) -> np.ndarray:
    """A LiDAR buffer -> (N, 5) float32 [x, y, z, intensity, dt] with dt = 0.

    ``.npy`` (N, 4) or (N, 5) float arrays: column 5, when present, is the time lag dt (s).
    Anything else is read as nuScenes ``.pcd.bin``: whole float32 x5 records, the fifth
    (ring index) dropped."""
    if data[:6] == b"\x93NUMPY" or (filename or "").lower().endswith(".npy"):
        try:
            arr = np.load(io.BytesIO(data), allow_pickle=False)
        except Exception:
            raise InputError(field, "a .npy array of shape (N, 4) or (N, 5)", "an unreadable .npy file") from None
        if not isinstance(arr, np.ndarray):  # e.g. an .npz archive
            raise InputError(field, "a .npy array of shape (N, 4) or (N, 5)", f"a {type(arr).__name__}")
        if arr.ndim != 2 or arr.shape[1] not in (4, 5) or arr.dtype.kind not in "fiu":
            raise InputError(field, "a numeric .npy array of shape (N, 4) or (N, 5)", f"{arr.dtype} {arr.shape}")
        arr = arr.astype(np.float32)
        if arr.shape[1] == 4:
            arr = np.concatenate([arr, np.zeros((len(arr), 1), np.float32)], axis=1)
    else:
        if len(data) % _PCD_RECORD:
            raise InputError(field, "whole float32 x5 records (a multiple of 20 bytes, nuScenes .pcd.bin)",
                             f"{len(data)} bytes")
        arr = np.frombuffer(data, dtype="<f4").reshape(-1, 5).copy()
        arr[:, 4] = 0.0
    if len(arr) > max_points:
        raise InputError(field, f"at most {max_points} points", f"{len(arr)}")
    if not np.all(np.isfinite(arr)):
        raise InputError(field, "finite values", "NaN or inf")
    return arr


#: translations beyond this (metres) are not a pose on Earth
MAX_TRANSLATION_M = 1e7


def _finite_array(value, field: str, expected: str) -> np.ndarray:
    """``value`` as a float64 array; non-numbers, numbers too large for a float (a
    400-digit integer), NaN and infinities are a ``CalibrationError`` naming ``field``."""
    try:
        a = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):
        raise CalibrationError(field, expected, "non-numeric or out-of-range values") from None
    if not np.all(np.isfinite(a)):
        raise CalibrationError(field, expected, "NaN or infinite values")
    return a


def _finite_number(value, field: str, expected: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise InputError(field, expected, type(value).__name__)
    try:
        v = float(value)
    except OverflowError:
        raise InputError(field, expected, "a number too large") from None
    if not np.isfinite(v):
        raise InputError(field, expected, "NaN or infinity")
    return v


def _check_rigid(T: np.ndarray, field: str) -> np.ndarray:
    R = T[:3, :3]
    if not np.allclose(T[3], [0, 0, 0, 1]) or not np.allclose(R @ R.T, np.eye(3), atol=1e-4) \
            or np.linalg.det(R) < 0:
        raise CalibrationError(field, "a rigid transform (orthonormal rotation, last row 0 0 0 1)")
    if np.abs(T[:3, 3]).max() > MAX_TRANSLATION_M:
        raise CalibrationError(field, f"a translation under {MAX_TRANSLATION_M:g} m", str(np.abs(T[:3, 3]).max()))
    return T


def parse_pose(value, field: str) -> np.ndarray:
    """A 4x4 matrix (nested lists) or {"rotation": [w, x, y, z], "translation": [x, y, z]};
    finite and rigid, or a ``CalibrationError`` naming ``field``."""
    try:
        if isinstance(value, dict):
            if "rotation" not in value or "translation" not in value:
                raise CalibrationError(field, '{"rotation": [w, x, y, z], "translation": [x, y, z]} or a 4x4 matrix')
            q = _finite_array(value["rotation"], f"{field}.rotation", "4 finite numbers [w, x, y, z]")
            t = _finite_array(value["translation"], f"{field}.translation", "3 finite numbers [x, y, z]")
            if q.shape != (4,) or t.shape != (3,):
                raise CalibrationError(field, "rotation of 4 and translation of 3 finite numbers")
            if np.linalg.norm(q) < 1e-6:
                raise CalibrationError(field, "a non-zero rotation quaternion")
            return _check_rigid(make_transform(q, t), field)
        T = _finite_array(value, field, "a finite 4x4 matrix or a rotation/translation pair")
    except (TypeError, ValueError) as e:
        if isinstance(e, InputError):
            raise
        raise CalibrationError(field, "a 4x4 matrix or a rotation/translation pair", "non-numeric values") from None
    if T.shape != (4, 4):
        raise CalibrationError(field, "a 4x4 matrix or a rotation/translation pair", f"shape {T.shape}")
    return _check_rigid(T, field)


def parse_calibration(text: str | bytes | dict, image_size: tuple[int, int]) -> dict:
    """The request's calibration JSON -> {calibration, ego_pose, points_frame, token, sweeps}.

    Fields: intrinsics (3x3, for the uploaded image), cam_to_ego, lidar_to_ego (4x4 or
    rotation+translation), optional image_size [w, h] the intrinsics refer to (default: the
    uploaded image's), ego_pose (ego -> global), points_frame ("lidar" | "ego"), token,
    sweeps: [{"dt": seconds, "sensor_to_key_ego": pose} | {"dt", "ego_pose": pose}]."""
    if isinstance(text, (str, bytes)):
        try:
            d = json.loads(text)
        except (ValueError, UnicodeDecodeError):
            raise InputError("calibration", "a JSON object", "text that is not JSON") from None
        except RecursionError:
            raise InputError("calibration", "a JSON object of reasonable depth", "nesting too deep") from None
    else:
        d = text
    if not isinstance(d, dict):
        raise InputError("calibration", "a JSON object", type(d).__name__)
    for key in ("intrinsics", "cam_to_ego", "lidar_to_ego"):
        if key not in d:
            raise CalibrationError(f"calibration.{key}", "a required field", "nothing")
    K = _finite_array(d["intrinsics"], "calibration.intrinsics", "a finite 3x3 numeric matrix")
    size = d.get("image_size", list(image_size))
    if not (isinstance(size, (list, tuple)) and len(size) == 2):
        raise CalibrationError("calibration.image_size", "[width, height]", repr(size)[:80])
    size = [_finite_number(v, "calibration.image_size", "[width, height] in pixels") for v in size]
    if any(v <= 0 or v > 100_000 or v != int(v) for v in size):
        raise CalibrationError("calibration.image_size", "[width, height]: whole pixels, 1..100000", repr(size))
    size = [int(v) for v in size]
    calib = Calibration(K, parse_pose(d["cam_to_ego"], "calibration.cam_to_ego"),
                        parse_pose(d["lidar_to_ego"], "calibration.lidar_to_ego"), (size[0], size[1]))
    try:
        calib.validate()
    except CalibrationError as e:
        raise CalibrationError(f"calibration.{e.field}", e.expected, e.got) from None
    if tuple(calib.image_size) != tuple(image_size):
        # intrinsics given for another resolution of the same camera: rescale them
        from superfusion.runtime.preprocess import resize_intrinsics

        calib = Calibration(resize_intrinsics(K, calib.image_size, image_size), calib.cam_to_ego,
                            calib.lidar_to_ego, image_size)
    ego_pose = parse_pose(d["ego_pose"], "calibration.ego_pose") if d.get("ego_pose") is not None else None
    frame = d.get("points_frame", "lidar")
    if frame not in ("lidar", "ego"):
        raise InputError("calibration.points_frame", '"lidar" or "ego"', repr(frame))
    sweeps = d.get("sweeps", [])
    if not isinstance(sweeps, list):
        raise InputError("calibration.sweeps", "a list of {dt, sensor_to_key_ego | ego_pose}", type(sweeps).__name__)
    parsed = []
    for i, s in enumerate(sweeps):
        f = f"calibration.sweeps[{i}]"
        if not isinstance(s, dict):
            raise InputError(f, "an object {dt, sensor_to_key_ego | ego_pose}", type(s).__name__)
        dt = _finite_number(s.get("dt"), f"{f}.dt", "a time lag in seconds, 0..10")
        if not 0 <= dt <= 10:
            raise InputError(f"{f}.dt", "a time lag in seconds, 0..10", repr(dt))
        if "sensor_to_key_ego" in s:
            T = parse_pose(s["sensor_to_key_ego"], f"{f}.sensor_to_key_ego")
        elif "ego_pose" in s:
            if ego_pose is None:
                raise InputError("calibration.ego_pose", "the key frame's ego pose when sweeps give ego poses")
            T = invert_transform(ego_pose) @ parse_pose(s["ego_pose"], f"{f}.ego_pose") @ calib.lidar_to_ego
        else:
            raise InputError(f, "a sensor_to_key_ego or ego_pose field")
        parsed.append((dt, T))
    token = d.get("token", "")
    if not isinstance(token, str):
        raise InputError("calibration.token", "a string", type(token).__name__)
    return {"calibration": calib, "ego_pose": ego_pose, "points_frame": frame, "token": token, "sweeps": parsed}


def build_frame(image: np.ndarray, points: np.ndarray, meta: dict, sweep_points: Sequence[np.ndarray] = (),
                max_points: int = MAX_POINTS, warnings: Sequence[str] = ()) -> Frame:
    """A ``Frame`` from decoded parts; sweeps are moved into the key frame's ego frame.
    ``warnings``: what decoding the parts noticed (``decode_image``'s), kept in the frame."""
    calib: Calibration = meta["calibration"]
    if len(sweep_points) != len(meta["sweeps"]):
        raise InputError("sweeps", f"{len(meta['sweeps'])} sweep file(s) as listed in calibration.sweeps",
                         f"{len(sweep_points)}")
    frame_name = meta["points_frame"]
    if meta["sweeps"]:
        key = points if frame_name == "ego" else transform_points(calib.lidar_to_ego, points)
        parts = [key]
        for (dt, T), pts in zip(meta["sweeps"], sweep_points):
            moved = transform_points(T, pts)
            moved[:, 4] = dt
            parts.append(moved)
        points, frame_name = np.concatenate(parts).astype(np.float32), "ego"
        if len(points) > max_points:
            raise InputError("points", f"at most {max_points} points with sweeps", f"{len(points)}")
    return Frame(image=image, points=np.ascontiguousarray(points, dtype=np.float32), calibration=calib,
                 points_frame=frame_name, ego_pose=meta["ego_pose"], token=meta["token"],
                 sweeps=len(meta["sweeps"]), warnings=list(warnings)).validate()


class MultipartFrame:
    """A frame's multipart parts, read (``await MultipartFrame.read(...)``) in the event loop
    and decoded (``decode``) in a worker thread: the parts of ``POST /v1/map`` and
    ``POST /v1/drives/{id}/frames`` (image, points, calibration as text or file, sweeps)."""

    def __init__(self, image: bytes, points: bytes, points_name: str | None, calibration: str | bytes,
                 sweeps: list[tuple[bytes, str | None]]):
        self.image, self.points, self.points_name = image, points, points_name
        self.calibration, self.sweeps = calibration, sweeps

    @classmethod
    async def read(cls, image, points, calibration, sweeps) -> "MultipartFrame":
        """From starlette UploadFiles (``calibration`` may be the form's text)."""
        calib = calibration if isinstance(calibration, str) else await calibration.read()
        return cls(await image.read(), await points.read(), points.filename, calib,
                   [(await s.read(), s.filename) for s in sweeps])

    def decode(self, max_image_pixels: int, max_points: int, check_meta=None) -> Frame:
        """The ``Frame``, with its warnings; ``check_meta(meta)`` may refuse the parsed
        calibration (an InputError) before the sweeps are decoded."""
        warns: list[str] = []
        img = decode_image(self.image, max_pixels=max_image_pixels, warnings=warns)
        pts = decode_points(self.points, self.points_name, max_points=max_points)
        meta = parse_calibration(self.calibration, (img.shape[1], img.shape[0]))
        if check_meta is not None:
            check_meta(meta)
        sw = [decode_points(data, name, field=f"sweeps[{i}]", max_points=max_points)
              for i, (data, name) in enumerate(self.sweeps)]
        return build_frame(img, pts, meta, sw, max_points=max_points, warnings=warns)


def json_frame(req, max_image_pixels: int = MAX_IMAGE_PIXELS, max_points: int = MAX_POINTS) -> Frame:
    """The frame of a ``POST /v1/map/json`` body (``service.schemas.MapJSONRequest``: base64
    image, points and sweeps, the calibration as JSON); each bad buffer an ``InputError``
    naming its field."""
    warns: list[str] = []
    img = decode_image(_b64(req.image_b64, "image_b64"), "image_b64", max_image_pixels, warnings=warns)
    name = "points.npy" if req.points_format == "npy" else "points.pcd.bin"
    pts = decode_points(_b64(req.points_b64, "points_b64"), name, "points_b64", max_points)
    meta = parse_calibration(req.calibration, (img.shape[1], img.shape[0]))
    sw = [decode_points(_b64(s, f"sweeps_b64[{i}]"), name, f"sweeps_b64[{i}]", max_points)
          for i, s in enumerate(req.sweeps_b64)]
    return build_frame(img, pts, meta, sw, max_points=max_points, warnings=warns)


def _b64(s: str, field: str) -> bytes:
    try:
        return base64.b64decode(s, validate=True)
    except (binascii.Error, ValueError):
        raise InputError(field, "base64 text", "characters outside the base64 alphabet") from None
