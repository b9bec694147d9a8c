"""The authors' input conventions (haomo-ai/SuperFusion), as their code computes them, in numpy.

``ModelConfig.preprocessing == "public"`` selects these in ``runtime.preprocess``,
``runtime.frustum``, ``runtime.pillars`` and ``runtime.inputs``, so that a model imported
from the authors' checkpoint sees the arrays their own code gives it; the project's
conventions are untouched. Their code runs these steps in float32 torch; every step here
repeats the same float32 operations in the same order (torch's small matrix products as
sequential sums without fused multiply-adds, ``torch.inverse`` of an upper-triangular
matrix as reciprocal multiplications, ``torch.linspace`` as its CPU kernel computes it on
an x86-64 with AVX2 or AVX-512), so the results are the same bit for bit
(tests/test_public_preprocess.py). What they do, and where it departs from the project:

- image: the whole source image resized with Pillow's default filter (bicubic,
  antialiased) to the network size; intrinsics scaled by (w / W0, h / H0) with no
  half-pixel shift. Decoding: OpenCV and Pillow give the same RGB on nuScenes' JPEGs.
- depth channel (metres): every point projected through the scaled intrinsics, pixel by
  ``np.round``; where several points land on one pixel the LAST one in arrival order wins
  (not the nearest: their "keep closer points" reads the depth image before writing it);
  a point beyond 100 m gives 100 (not 0), a point behind the camera that projects into the
  image gives 0 (and erases an earlier point there). The camera's calibration is used as
  camera -> LiDAR ego, with no ego motion between the two timestamps (the reader's public
  mode gives that calibration).
- frustum: feature pixel (i, j) at image pixel (j (w - 1) / (w_f - 1), i (h - 1) / (h_f - 1)),
  depth bin k at its START depth_min + k step; cells by truncation toward zero, so the
  strip (-res, 0) in front of each grid edge falls into the first cell.
- LiDAR: the first ``max_points`` points in arrival order (key frame, then sweeps), padded
  with zero rows up to that count; voxels by truncation (z one bin); a padding row or a
  point outside the grid is "padded": kept in voxel (0, 0) with mask 0, where it counts in
  the pillar's mean (sum / rows) and in its centroid, but adds nothing to the sum. This is
  their defect, reproduced for parity only (the project's conventions drop such points).

Nothing here is their code: it is re-stated from what it computes.
"""
from __future__ import annotations

import numpy as np

from .config import ModelConfig
from .errors import CalibrationError, ConfigError, InputError

_F32 = np.float32
#: their depth channel's cut-off (metres): the value a return beyond it gives
MAX_DEPTH = 100.0
#: columns of the public ``point_features``: the 15 of ``runtime.config.POINT_FEATURES``, then the mask
POINT_COLUMNS = 16


def reader_options(config: ModelConfig) -> dict:
    """The reader arguments (``datasets.nuscenes.NuScenesReader.frame`` / ``points`` /
    ``calibration``) that give a model's frames: nothing for the project's preprocessing;
    for the authors' their loader's conventions, with the close-point box of
    ``config.lidar_min_distance`` (2.2 m) in each sweep's sensor frame."""
    if config.preprocessing != "public":
        return {}
    return {"preprocessing": "public", "min_distance": float(config.lidar_min_distance)}


# ---- float32 arithmetic as their torch calls compute it ----------------------------------
def _matvec(A: np.ndarray, x: np.ndarray) -> np.ndarray:
    """A (3, 3) float32 times x (3, ...) float32, each output a sequential float32 sum
    ((a0 x0 + a1 x1) + a2 x2) with separate roundings: what torch's CPU matmul gives for
    these small shapes (its naive batched kernel, and the (3, 3) x (3, N) product)."""
    shape = (3,) + (1,) * (x.ndim - 1)
    return (A[:, 0].reshape(shape) * x[0] + A[:, 1].reshape(shape) * x[1]) + A[:, 2].reshape(shape) * x[2]


def _matmul3(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """(3, 3) x (3, 3) in float32, each entry a sequential sum (torch's small bmm)."""
    return ((A[:, 0:1] * B[0:1, :] + A[:, 1:2] * B[1:2, :]) + A[:, 2:3] * B[2:3, :]).astype(_F32)


def _inverse_upper(K: np.ndarray) -> np.ndarray:
    """``torch.inverse`` of a float32 upper-triangular intrinsics matrix
    [[fx, s, cx], [0, fy, cy], [0, 0, 1]]: LAPACK's back substitution with the diagonal's
    reciprocals, as torch's CPU build computes it."""
    fx, s, cx, fy, cy = K[0, 0], K[0, 1], K[0, 2], K[1, 1], K[1, 2]
    ix, iy = _F32(1) / fx, _F32(1) / fy
    out = np.zeros((3, 3), _F32)
    for j in range(3):
        e = np.zeros(3, _F32)
        e[j] = 1
        x2 = e[2]
        x1 = (e[1] - cy * x2) * iy
        x0 = ((e[0] - s * x1) - cx * x2) * ix
        out[:, j] = (x0, x1, x2)
    return out


def linspace(start: float, end: float, steps: int) -> np.ndarray:
    """``torch.linspace(start, end, steps)`` in float32 as torch's CPU kernel computes it
    (torch >= 2 on an x86-64 with AVX2 / AVX-512, where the compiler fuses the multiply-add):
    the first half start + step i, the second half end - step (steps - 1 - i), the two ends
    exact. Each fused multiply-add is one rounding of an exact float64 value (a float32 times
    a small integer plus a float32 is exact in float64)."""
    if steps == 1:
        return np.array([start], _F32)
    s, e = _F32(start), _F32(end)
    step = _F32(e - s) / _F32(steps - 1)
    i = np.arange(steps, dtype=np.float64)
    lo = (np.float64(s) + np.float64(step) * i).astype(_F32)
    hi = (np.float64(e) - np.float64(step) * (steps - 1 - i)).astype(_F32)
    out = np.where(np.arange(steps) < steps // 2, lo, hi).astype(_F32)
    out[0], out[-1] = s, e
    return out


def _rigid32(cam_to_ego: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(R, t) of a 4 x 4 camera -> ego transform in float32 (their calibration tensors)."""
    T = np.asarray(cam_to_ego, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise CalibrationError("cam_to_ego", "a finite 4x4 matrix", f"shape {T.shape}")
    return T[:3, :3].astype(_F32), T[:3, 3].astype(_F32)


def _intrinsics32(K: np.ndarray) -> np.ndarray:
    K = np.asarray(K, dtype=np.float64)
    if K.shape != (3, 3) or not np.isfinite(K).all() or K[0, 0] == 0 or K[1, 1] == 0 \
            or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
        raise CalibrationError("intrinsics", "[[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy != 0",
                               f"{K.tolist() if K.size == 9 else K.shape}")
    return K.astype(_F32)


# ---- the camera image -------------------------------------------------------------------
def intrinsics_scale(src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """(sx, sy) float32 = (w / W0, h / H0): their ``post_rot`` of a whole-image resize."""
    return np.array([dst_size[0] / src_size[0], dst_size[1] / src_size[1]], dtype=np.float64).astype(_F32)


def scaled_intrinsics(K: np.ndarray, src_size: tuple[int, int], dst_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics (3, 3) float64 of the whole image resized from ``src_size`` to ``dst_size``
    (w, h): diag(sx, sy, 1) K with no half-pixel shift, each entry the exact product of the
    float32 scale and the float32 entry (their ``post_rot @ intrins``), so its float32
    rounding is their projection matrix bit for bit."""
    K32 = _intrinsics32(K)
    s = intrinsics_scale(src_size, dst_size)
    S = np.array([s[0], s[1], 1.0], dtype=np.float64)[:, None]
    return S * K32.astype(np.float64)


def resize_image(image: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """RGB uint8 (H, W, 3) resized to ``size`` = (w, h) with Pillow's ``Image.resize``
    default filter (bicubic, antialiased when shrinking), as their code resizes."""
    from PIL import Image

    image = np.asarray(image)
    if image.dtype != np.uint8 or image.ndim != 3 or image.shape[2] != 3:
        raise InputError("image", "an RGB uint8 array (H, W, 3)", f"{image.dtype} {image.shape}")
    if image.shape[1] == size[0] and image.shape[0] == size[1]:
        return image
    out = Image.fromarray(np.ascontiguousarray(image)).resize((int(size[0]), int(size[1])))
    return np.asarray(out, dtype=np.uint8)


def network_image(image: np.ndarray, K: np.ndarray, size: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """The whole image resized to ``size`` = (w, h) and its intrinsics (``scaled_intrinsics``)."""
    src = (int(image.shape[1]), int(image.shape[0]))
    return resize_image(image, size), scaled_intrinsics(K, src, size)


# ---- the depth channel ---------------------------------------------------------------------
def depth_image(points_ego: np.ndarray, K: np.ndarray, cam_to_ego: np.ndarray, size: tuple[int, int],
                max_depth: float = MAX_DEPTH) -> np.ndarray:
    """Their depth channel (h, w) float32 metres, 0 where no point: every point (N, >=3, ego
    frame; all of them, no cap) moved into the camera (float32: p - t, then R^T), projected
    with ``K`` (for the (w, h) image), pixel = round half to even, kept 0 <= u < w,
    0 <= v < h. Per pixel the LAST point landing there wins; its value is
    max_depth - max(0, max_depth - z) in their float32 / float64 steps, then negatives to 0:
    z itself up to max_depth, max_depth beyond it, 0 behind the camera."""
    w, h = int(size[0]), int(size[1])
    out = np.zeros((h, w), dtype=np.float64)
    pts = np.asarray(points_ego)
    if pts.ndim != 2 or pts.shape[1] < 3:
        raise InputError("points", "an (N, >=3) array in the ego frame", f"shape {pts.shape}")
    if len(pts) == 0:
        return out.astype(_F32)
    R, t = _rigid32(cam_to_ego)
    P = _intrinsics32(K)
    q = pts[:, :3].astype(_F32).T - t[:, None]  # (3, N) float32
    cam = _matvec(np.ascontiguousarray(R.T), q)
    proj = _matvec(P, cam)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        uv = proj[:2] / proj[2:3]
        pix = np.round(uv).astype(np.int32)  # NaN / inf / huge: the minimum int32, dropped below
    ok = (pix[0] >= 0) & (pix[0] < w) & (pix[1] >= 0) & (pix[1] < h)
    u, v = pix[0, ok], pix[1, ok]
    inverted = _F32(max_depth) - cam[2, ok]  # float32, as their tensor arithmetic
    kept = np.where(inverted > 0, inverted, _F32(0)).astype(np.float64)
    out[v, u] = kept  # repeated pixels: the last point's value stays
    out[v, u] = max_depth - out[v, u]
    out[out < 0] = 0
    return out.astype(_F32)


# ---- the frustum (lift-splat) ----------------------------------------------------------------
def frustum_grid(config: ModelConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The frustum's sample positions (their ``create_frustum``), float32: image columns u
    (w_f,) = linspace(0, w - 1, w_f), rows v (h_f,) = linspace(0, h - 1, h_f), depths
    d (D,) = depth_min + k depth_step (each bin's start). The authors' checkpoint stores
    this grid (``lss.frustum``, (D, h_f, w_f, 3) = (u, v, d)) as their torch computed it."""
    w, h = config.image_size
    h_f, w_f = config.feature_size
    k = np.arange(config.n_depth_bins, dtype=np.float64)
    d = (np.float64(config.depth_min) + np.float64(config.depth_step) * k).astype(_F32)
    return linspace(0, w - 1, w_f), linspace(0, h - 1, h_f), d


def _original_intrinsics(K: np.ndarray, source_size: tuple[int, int], size: tuple[int, int]) -> np.ndarray:
    """The float32 source intrinsics whose ``scaled_intrinsics`` is ``K`` (each entry of K is
    the exact float64 product of the scale and it, so the division is exact)."""
    K = np.asarray(K, dtype=np.float64)
    S = np.array([*intrinsics_scale(source_size, size).astype(np.float64), 1.0])[:, None]
    K32 = (K / S).astype(_F32)
    if not np.array_equal(S * K32.astype(np.float64), K):
        raise CalibrationError("intrinsics", f"the public intrinsics of a {source_size[0]}x{source_size[1]} image "
                               f"resized to {size[0]}x{size[1]} (runtime.public.scaled_intrinsics)")
    return K32


def frustum_points(K: np.ndarray, cam_to_ego: np.ndarray, config: ModelConfig,
                   source_size: tuple[int, int] | None = None) -> np.ndarray:
    """Ego-frame xyz (D, h_f, w_f, 3) float32 of every frustum point, as their
    ``get_geometry`` computes it: the grid point (u, v, d) through the inverse image
    transform, (u d, v d, d), then (R K^-1) times that plus t, all float32.

    ``K``: the network image's intrinsics. With ``source_size`` (W0, H0), the source
    image's, this is their pipeline bit for bit: K^-1 of the SOURCE intrinsics and the
    inverse of their resize diag(w / W0, h / H0, 1) (``K`` must then be
    ``scaled_intrinsics``' output). Without it, the scaled ``K`` and no image transform:
    mathematically the same points, ~1e-7 relative apart in float32, which moved 3 of the
    ~507,000 kept points of a real nuScenes frame (5 of a simulated one) into a
    neighbouring cell."""
    u, v, d = frustum_grid(config)
    R, t = _rigid32(cam_to_ego)
    post = np.eye(3, dtype=_F32)
    if source_size is None:
        K32 = _intrinsics32(K)
    else:
        K32 = _original_intrinsics(K, source_size, config.image_size)
        post[0, 0], post[1, 1] = intrinsics_scale(source_size, config.image_size)
    combine = _matmul3(R, _inverse_upper(K32))
    D, h_f, w_f = len(d), len(v), len(u)
    grid = np.stack([np.broadcast_to(u[None, None, :], (D, h_f, w_f)), np.broadcast_to(v[None, :, None], (D, h_f, w_f)),
                     np.broadcast_to(d[:, None, None], (D, h_f, w_f))])
    lifted = _matvec(_inverse_upper(post), grid)  # the identity leaves the grid as it is
    ray = np.stack([lifted[0] * lifted[2], lifted[1] * lifted[2], lifted[2]])
    p = _matvec(combine, ray) + t.reshape(3, 1, 1, 1)
    return np.ascontiguousarray(np.moveaxis(p, 0, -1))


def _cell_extent(lo: float, hi: float, res: float) -> tuple[np.float32, np.float32, int]:
    """(lower edge, cell size, cell count) of one axis as their code forms them: the
    lower edge as float32 (lo + res / 2) - float32 res / 2, the count by truncation."""
    size = _F32(res)
    return _F32(_F32(lo + res / 2.0) - size / _F32(2)), size, int((hi - lo) / res)


def frustum_cells(K: np.ndarray, cam_to_ego: np.ndarray, config: ModelConfig,
                  source_size: tuple[int, int] | None = None) -> np.ndarray:
    """Each frustum point's BEV cell (row * W + col, int64; -1 where their voxel pooling
    drops it), flat over (D, h_f, w_f), of ``frustum_points`` (``source_size``: see there):
    cell = truncation toward zero of (p - lower) / res in float32 for x, y and z (one z bin
    over ``z_range``), kept where 0 <= index < count on every axis."""
    p = frustum_points(K, cam_to_ego, config, source_size)
    grid = config.grid
    H, W = grid.shape
    z0, z1 = config.z_range
    keep = np.ones(p.shape[:3], dtype=bool)
    idx = []
    for axis, (lo, hi, res) in enumerate(((grid.xmin, grid.xmax, grid.resolution),
                                          (grid.ymin, grid.ymax, grid.resolution), (z0, z1, z1 - z0))):
        lower, size, n = _cell_extent(lo, hi, res)
        with np.errstate(invalid="ignore", over="ignore"):
            c = ((p[..., axis] - lower) / size).astype(np.int64)  # truncation toward zero (.long())
        keep &= (c >= 0) & (c < n)
        idx.append(c)
    keep &= (idx[0] < W) & (idx[1] < H)
    return np.where(keep, idx[1] * W + idx[0], -1).ravel()


# ---- the LiDAR input -----------------------------------------------------------------------
def cap_points(points: np.ndarray, max_points: int) -> tuple[np.ndarray, np.ndarray]:
    """(rows (M, 5) float32, mask (M,) float32): the first ``max_points`` points in
    arrival order, zero rows after them up to ``max_points``, mask 1 on the points' rows
    (their pad-or-trim and ``lidar_mask``); ``max_points`` 0 keeps every point, unpadded."""
    pts = np.asarray(points)
    if pts.ndim != 2 or pts.shape[1] != 5:
        raise InputError("points", "an (N, 5) array [x, y, z, intensity, dt] in the ego frame", f"shape {pts.shape}")
    if max_points < 0:
        raise ConfigError(f"max_points: expected >= 0 (0 = no cap), got {max_points}")
    m = int(max_points) or len(pts)
    n = min(len(pts), m)
    rows = np.zeros((m, 5), dtype=_F32)
    rows[:n] = pts[:n]
    mask = np.zeros(m, dtype=_F32)
    mask[:n] = 1
    return rows, mask


def voxel_features(points: np.ndarray, config: ModelConfig) -> tuple[np.ndarray, np.ndarray]:
    """Their per-point pillar features, in row order: (features (M, 16) float32, cell (M,)
    int64 = row * W + col, 0 for padded rows).

    Columns: x, y, z, intensity, dt; the pillar's count of valid points; xyz minus the
    pillar's centroid; the centroid; xyz minus the voxel centre; the mask (1 valid, 0 padded).
    Rows as ``cap_points`` gives them. Voxel coordinates = truncation toward zero of
    (xyz - lower) / size in float32 (z one bin over ``z_range``); a padding row or a point
    outside the grid is padded: cell 0 (their ravel of (0, 0, 0)). The centroid is the
    float32 sum of the xyz of ALL rows with that cell, in row order (padding rows' zeros and
    out-of-grid points' real xyz included), divided by their number; the voxel centre
    comes from the unclamped coordinates. Padded rows get these values too (finite for
    finite input); the network multiplies them out with the mask."""
    rows, mask = cap_points(points, config.max_points)
    grid = config.grid
    H, W = grid.shape
    z0, z1 = config.z_range
    xyz = rows[:, :3]
    offset = np.array([grid.xmin, grid.ymin, z0], dtype=np.float64).astype(_F32)
    size = np.array([grid.resolution, grid.resolution, z1 - z0], dtype=np.float64).astype(_F32)
    counts_axis = np.array([(grid.xmax - grid.xmin) / grid.resolution, (grid.ymax - grid.ymin) / grid.resolution,
                            1.0]).astype(np.int32)
    with np.errstate(invalid="ignore", over="ignore"):
        coords = ((xyz - offset) / size).astype(np.int32)  # truncation toward zero (.int())
    padded = (mask < 1) | ((coords >= counts_axis) | (coords < 0)).any(axis=1)
    padded |= (coords[:, 0] >= W) | (coords[:, 1] >= H)
    cell = np.where(padded, 0, coords[:, 1].astype(np.int64) * W + coords[:, 0].astype(np.int64))
    centre = (_F32(0.5) + coords.astype(_F32)) * size + offset
    valid = (~padded).astype(_F32)
    n_cells = H * W
    count = np.bincount(cell, weights=valid, minlength=n_cells).astype(_F32)  # exact small integers
    rows_per_cell = np.maximum(np.bincount(cell, minlength=n_cells), 1).astype(_F32)
    centroid = np.empty((len(rows), 3), dtype=_F32)
    for k in range(3):
        s = np.zeros(n_cells, dtype=_F32)
        np.add.at(s, cell, xyz[:, k])  # float32, one row after the other (their scatter sum)
        centroid[:, k] = (s / rows_per_cell)[cell]
    feats = np.empty((len(rows), POINT_COLUMNS), dtype=_F32)
    feats[:, :5] = rows
    feats[:, 5] = count[cell]
    feats[:, 6:9] = xyz - centroid
    feats[:, 9:12] = centroid
    feats[:, 12:15] = xyz - centre
    feats[:, 15] = _F32(1) - padded.astype(_F32)
    return feats, cell


def sorted_segments(cell: np.ndarray, n_cells: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(order, bounds, cell_map) of entries with a cell id (int64, -1 = dropped): the kept
    entries' indices sorted by cell (stable), the segment bounds and each cell's segment
    (U where empty), as ``runtime.kernels.segments`` and the project's numpy paths give."""
    cell = np.asarray(cell, dtype=np.int64)
    kept = np.flatnonzero(cell >= 0)
    order = kept[np.argsort(cell[kept], kind="stable")]
    c = cell[order]
    starts = np.flatnonzero(np.r_[True, c[1:] != c[:-1]]) if len(c) else np.zeros(0, np.int64)
    bounds = np.r_[starts, len(c)].astype(np.int64)
    cell_map = np.full(n_cells, len(starts), dtype=np.int64)
    cell_map[c[starts]] = np.arange(len(starts), dtype=np.int64)
    return order.astype(np.int64), bounds, cell_map
