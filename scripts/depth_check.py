"""Depth targets measured against the simulator's true depth (``datasets.sim.depth``).

A research helper of ``scripts/depth_targets.py`` (and tests/test_depth_truth.py), not
part of the library. For each sample the depth target is built as training builds it (``gt.sample_targets``)
and compared, feature cell by feature cell, with the true depth of the camera pixel at
the cell's centre (the pixel whose ray the lift uses). See ``depth.target_accuracy``
for the statistics. Only simulated dataroots have the true depth images.
"""
from __future__ import annotations

import numpy as np

from superfusion.datasets.depth import target_accuracy
from superfusion.datasets.sim.depth import depth_intrinsics, depth_path, read_depth
from superfusion.runtime.errors import DatasetError
from superfusion.runtime.frustum import centre_rays
from superfusion.runtime.grid import INTERVAL_PAIRS_M

#: bands of true depth (metres): the distance intervals the map is scored on
BANDS = INTERVAL_PAIRS_M


def truth_at_centres(reader, sample_token: str, K_input: np.ndarray, image_size: tuple[int, int],
                     feature_stride: int, channel: str = "CAM_FRONT") -> np.ndarray:
    """True depth (h_f, w_f) metres at the feature cells' centre rays (0 = sky / none)."""
    sd = reader.key_sample_data(sample_token, channel)
    path = depth_path(reader.dataroot, reader.version, sd["filename"])
    if not path.is_file():
        raise DatasetError(f"no true depth image for sample {sample_token} ({path}); only simulated "
                           "dataroots written with true depth have them (superfusion simulate)")
    truth = read_depth(path)
    calib = reader.calibration(sample_token)
    src = (int(sd["width"]), int(sd["height"]))
    Kt = depth_intrinsics(calib.intrinsics, src)
    rays = centre_rays(K_input, image_size, feature_stride)  # (h_f, w_f, 3), z = 1
    uvw = rays @ Kt.T
    u = np.floor(uvw[..., 0] / uvw[..., 2] + 0.5).astype(np.int64)
    v = np.floor(uvw[..., 1] / uvw[..., 2] + 0.5).astype(np.int64)
    H, W = truth.shape
    ok = (u >= 0) & (u < W) & (v >= 0) & (v < H)
    out = np.zeros(rays.shape[:2], np.float32)
    out[ok] = truth[v[ok], u[ok]]
    return out


def measure(reader, tokens: list[str], image_size: tuple[int, int], feature_stride: int,
            methods=("ipbasic", "lidar"), sweeps: int = 2, depth_sweeps: int = 9, dmin: float = 2.0,
            dmax: float = 90.0, step: float = 1.0, image_crop: tuple[float, float] = (0.0, 1.0),
            progress: bool = False) -> dict:
    """{method: {band: statistics}} over ``tokens`` (cells of all frames pooled)."""
    from tqdm import tqdm

    from superfusion.datasets.gt import sample_targets
    from superfusion.runtime.grid import BEVGrid

    targets = {m: [] for m in methods}
    truths = []
    for tok in tqdm(tokens, desc="depth targets", disable=not progress):
        K = None
        for m in methods:
            t = sample_targets(reader, tok, grid=BEVGrid(1.0), image_size=image_size, feature_stride=feature_stride,
                               sweeps=sweeps, depth_sweeps=depth_sweeps, dmin=dmin, dmax=dmax, step=step,
                               depth_method=m, image_crop=image_crop, complete=m == "ipbasic")
            targets[m].append(t["depth_target"].reshape(-1))
            K = t["intrinsics"]
        assert K is not None  # at least one method
        truths.append(truth_at_centres(reader, tok, K, image_size, feature_stride).reshape(-1))
    truth = np.concatenate(truths)
    return {m: target_accuracy(np.concatenate(targets[m]), truth, dmin, dmax, step, BANDS) for m in methods}


def markdown(results: dict) -> str:
    """The ``measure`` result as a Markdown table (one row per method and band)."""
    lines = ["| method | band | cells | supervised | within +-1 bin | labelled invalid | median error |",
             "|---|---|---:|---:|---:|---:|---:|"]
    for m, bands in results.items():
        for band, r in bands.items():
            med = "n/a" if not np.isfinite(r["median_error_m"]) else f"{r['median_error_m']:+.1f} m"
            lines.append(f"| {m} | {band} m | {r['cells']} | {100 * r['supervised']:.1f} % | "
                         f"{100 * r['within_1_bin']:.1f} % | {100 * r['invalid']:.1f} % | {med} |")
    return "\n".join(lines)
