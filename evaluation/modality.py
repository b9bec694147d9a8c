"""Modality checks: how much a model relies on each sensor.

The same frames go through the model three times - with both sensors, with an all-black
camera image, without LiDAR points (``runtime.preprocess.ablate``) - and the network's
raster IoU (argmax on its own grid, against the GT map rasterised there, ``iou``) is
accumulated per interval for each. A fusion model that loses (almost) nothing without
its camera is not using it, whatever its architecture says; ``verdict`` says so (only when
removing the sensor changes the mean IoU by under ``UNUSED_SHARE`` in every range: a
sensor that matters at 60-90 m alone is used, however little the pooled 0-90 m number moves).
"""
from __future__ import annotations

import math

from superfusion.runtime.preprocess import ablate

from .iou import ALL_NOTE, IoUAccumulator, gt_semantic

__all__ = ["ALL_NOTE", "MODES", "UNUSED_SHARE", "markdown", "modality_check", "verdict"]

MODES = {"both": None, "no_camera": "camera", "no_lidar": "lidar"}
#: a sensor whose removal changes the mean IoU by less than this share in every distance
#: range counts as unused
UNUSED_SHARE = 0.05


def modality_check(engine, reader, tokens: list[str], progress: bool = False) -> dict:
    """{mode: IoU result ({class: {interval: IoU}})} for ``MODES`` over ``tokens``, plus
    "drop" {sensor: {interval: relative drop of the mean IoU}} and "frames"."""
    from tqdm import tqdm

    grid = engine.grid
    width = getattr(getattr(engine, "config", None), "line_width_m", None)
    acc = {m: IoUAccumulator(grid) for m in MODES}
    for tok in tqdm(tokens, desc="modality check", unit="frame", disable=not progress):
        frame = reader.frame(tok, sweeps=engine.sweeps, **engine.frame_options)
        gt = gt_semantic(reader, tok, grid, width)
        for mode, sensor in MODES.items():
            out, _ = engine.infer(ablate(frame, sensor))
            acc[mode].add(out["semantic"].argmax(0), gt)
    res: dict = {m: a.result() for m, a in acc.items()}
    both = res["both"]["mean"]
    res["drop"] = {}
    for sensor, mode in (("camera", "no_camera"), ("lidar", "no_lidar")):
        res["drop"][sensor] = {k: (float((both[k] - res[mode]["mean"][k]) / both[k])
                                   if both[k] and math.isfinite(both[k]) and both[k] > 0 else float("nan"))
                               for k in both}
    res["frames"] = len(tokens)
    return res


def verdict(res: dict, uses_camera: bool = True, uses_lidar: bool = True) -> list[str]:
    """One line per sensor the model is built to use: what removing it does to the mean IoU
    over 0-90 m and in each range, and a warning where it changes it by under
    ``UNUSED_SHARE`` in every range that has data."""
    lines = []
    for sensor, used in (("camera", uses_camera), ("lidar", uses_lidar)):
        if not used:
            continue
        d = res["drop"][sensor]
        ranges = [k for k in d if k != "all"]
        parts = [f"{_change(d.get('all', float('nan')))} over 0-90 m (pooled)"]
        parts += [f"{_change(d[k])} at {k} m" for k in ranges]
        line = f"without {sensor}: mean IoU " + ", ".join(parts)
        finite = [abs(d[k]) for k in ranges if math.isfinite(d[k])]
        if finite and max(finite) < UNUSED_SHARE:
            line += (f"  WARNING: this model does not use its {sensor}: removing it changes the mean IoU by at most "
                     f"{100 * max(finite):.1f} % in any range (under {100 * UNUSED_SHARE:.0f} % in every range)")
        lines.append(line)
    return lines


def _change(drop: float) -> str:
    """A relative drop as the change it is: 0.6 -> '-60 %'."""
    return "n/a" if not math.isfinite(drop) else f"{-100 * drop:+.0f} %"


def markdown(res: dict) -> str:
    """The mean IoU per interval with both sensors, without camera, without LiDAR (%), and
    the note on what its "all" column is."""
    names = list(res["both"]["mean"].keys())
    head = "| mean IoU | " + " | ".join(f"{n} m" if n != "all" else "all" for n in names) + " |"
    lines = [head, "|---|" + "---:|" * len(names)]
    for mode, label in (("both", "camera + LiDAR"), ("no_camera", "without camera (black image)"),
                        ("no_lidar", "without LiDAR (no points)")):
        row = res[mode]["mean"]
        cells = ["n/a" if not math.isfinite(row[n]) else f"{100 * row[n]:.1f}" for n in names]
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for sensor in ("camera", "lidar"):
        d = res["drop"][sensor]
        lines.append(f"| change without {sensor} | " + " | ".join(_change(d[n]) for n in names) + " |")
    if "all" in names:
        lines += ["", ALL_NOTE]
    return "\n".join(lines)
