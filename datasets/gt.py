"""A sample's training targets in one call (a thin convenience over the reader, the shared
preprocessing in runtime/, the rasteriser and the depth completion).

SuperFusion's recipe: the network sees the key frame plus 2 earlier sweeps (3 in all) as
LiDAR input and as the sparse-depth 4th image channel; the depth head is supervised with
the key frame plus 9 earlier sweeps (10 in all). The target is built per feature cell
from those points in 3D (``depth_method="lidar"``, the default: ``depth.lidar_depth_target``)
or, as the paper, projected into the resized image, completed IP-Basic style and
down-sampled by the block minimum (``depth_method="ipbasic"``: wrong beyond ~30 m).
"""
from __future__ import annotations

from superfusion.runtime.errors import InputError
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.preprocess import camera_inputs, sparse_depth_image

from .depth import DEPTH_METHODS, complete_depth, depth_bin_target, lidar_depth_target
from .rasterize import DEFAULT_LINE_WIDTH_M, rasterize


def sample_targets(reader, sample_token: str, grid: BEVGrid = BEVGrid(0.15),
                   image_size: tuple[int, int] = (704, 256), feature_stride: int = 4,
                   sweeps: int = 2, depth_sweeps: int = 9, complete: bool = True,
                   dmin: float = 2.0, dmax: float = 90.0, step: float = 1.0,
                   line_width_m: float = DEFAULT_LINE_WIDTH_M, depth_method: str = "lidar",
                   image_crop: tuple[float, float] = (0.0, 1.0), preprocessing: str = "project",
                   reader_options: dict | None = None) -> dict:
    """Inputs and targets of one sample.

    ``reader``: a ``NuScenesReader``; ``image_size`` = (w, h) network input pixels of the
    source rows ``image_crop`` (``runtime.preprocess.network_image``);
    ``sweeps`` / ``depth_sweeps``: earlier LiDAR sweeps added for the input / the depth target;
    ``preprocessing`` / ``reader_options``: a model's conventions (``runtime.public``: the
    authors' image resize, depth channel and reader; the depth TARGET stays this project's).
    Returns a dict:
      frame         runtime.types.Frame (points in the key ego frame, ``sweeps`` sweeps)
      elements      list[MapElement] in ego metres inside the grid
      gt            GTRasters on ``grid`` (semantic, instance, direction)
      image         (h, w, 3) uint8 resized RGB;  intrinsics  (3, 3) for that size
      sparse_depth  (h, w) float32 metres from the input points (the 4th channel)
      dense_depth   (h, w) float32 metres, completed from ``depth_sweeps`` sweeps (0 = none);
                    with ``complete=False`` the sparse depth (callers that only need the
                    "lidar" target skip the IP-Basic completion)
      depth_target  (h / stride, w / stride) int64 bins, n_bins = invalid, -1 = ignored
    """
    if depth_method not in DEPTH_METHODS:
        raise InputError("depth_method", f"one of {DEPTH_METHODS}", repr(depth_method))
    frame = reader.frame(sample_token, sweeps=max(sweeps, depth_sweeps), **(reader_options or {}))
    all_points = frame.points
    if depth_sweeps > sweeps:  # read once; the input keeps the newest ``sweeps`` sweeps
        recs = reader.lidar_sweeps(sample_token, sweeps)
        oldest = (recs[0]["timestamp"] - recs[-1]["timestamp"]) * 1e-6
        frame.points = all_points[all_points[:, 4] <= oldest + 1e-6]
    elements = reader.map_elements(sample_token, patch=(grid.xmin, grid.xmax, grid.ymin, grid.ymax))
    gt = rasterize(elements, grid, line_width_m)
    image, K, sparse = camera_inputs(frame, image_size, image_crop, preprocessing)
    if depth_sweeps == sweeps and preprocessing == "project":
        target_sparse = sparse
    else:
        pts = all_points if depth_sweeps > sweeps else reader.points(sample_token, depth_sweeps, **(reader_options or {}))
        target_sparse = sparse_depth_image(pts, K, frame.calibration.cam_to_ego, image_size)
    dense = complete_depth(target_sparse) if complete else target_sparse
    w, h = image_size
    out_size = (w // feature_stride, h // feature_stride)
    if depth_method == "lidar":
        pts = all_points if depth_sweeps > sweeps else reader.points(sample_token, depth_sweeps, **(reader_options or {}))
        target = lidar_depth_target(pts, K, frame.calibration.cam_to_ego, image_size, feature_stride, dmin, dmax, step)
    else:
        target = depth_bin_target(dense, out_size, dmin, dmax, step)
    return {
        "frame": frame,
        "elements": elements,
        "gt": gt,
        "image": image,
        "intrinsics": K,
        "sparse_depth": sparse,
        "dense_depth": dense,
        "depth_target": target,
    }
