"""What more image rows for the far road cost: training steps and inference of the `long`
preset at several input sizes, side by side (issue 33's factor (c), "the far band's image
rows").

    .venv/bin/python bench/bench_far_rows.py --dataroot D [--sizes 352x224 352x448 704x448 \
        --variants camera_only superfusion --steps 12]

For each (variant, size) arm: the `long` preset with the EfficientNet-Lite0 camera trunk
(the sim-v4 setting; random weights, which cost the same as ImageNet's) at that input size,
its own sample cache of the first ``--samples`` key frames of D, fp32. The arms' training
steps (forward + losses + backward + clip + Adam) are interleaved, one step of each in turn,
so that machine load hits all alike; then one-frame inference (torch, eval mode, no grad),
interleaved the same way. Reported per arm: the 30-90 m road's image rows and feature rows
(flat ground, the CAM_FRONT of the data's first frame), median seconds per training step and
per inference, and both as a ratio to the same variant at the first size. JSON to
``bench/results/far_rows.json``.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from _results import write_results  # bench/_results.py (this folder is on the path)


def _size(text: str) -> tuple[int, int]:
    w, h = text.lower().split("x")
    return int(w), int(h)


def far_rows(cfg, K: np.ndarray, height_m: float) -> float:
    """Image rows of flat ground 30-90 m ahead in the network input of ``cfg``."""
    from superfusion.runtime.preprocess import network_image

    img = np.zeros((900, 1600, 3), np.uint8)
    _, Kn = network_image(img, K, cfg.image_size, cfg.image_crop)
    v = lambda d: Kn[1, 1] * height_m / d + Kn[1, 2]  # noqa: E731 - image row of flat ground d m ahead
    return float(v(30.0) - v(90.0))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--sizes", nargs="+", default=["352x224", "352x448", "704x448"])
    ap.add_argument("--variants", nargs="+", default=["camera_only", "superfusion"])
    ap.add_argument("--samples", type=int, default=16)
    ap.add_argument("--steps", type=int, default=12)
    ap.add_argument("--infer", type=int, default=8, help="inference frames per arm")
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", default="/tmp/superfusion-bench-far-rows-cache")
    ap.add_argument("--json", default=str(Path(__file__).parent / "results" / "far_rows.json"))
    args = ap.parse_args(argv)
    import torch

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.export.augment import AugmentConfig
    from superfusion.export.data import Collate, MapDataset, build_cache, epoch_order
    from superfusion.export.losses import SuperFusionLoss
    from superfusion.export.model import build_model
    from superfusion.export.train import _to, recipe
    from superfusion.runtime.config import preset
    from superfusion.runtime.engine import cpu_model

    torch.set_num_threads(args.threads)
    log = lambda s: print(s, file=sys.stderr, flush=True)  # noqa: E731
    reader = NuScenesReader(args.dataroot)
    tokens = reader.sample_tokens()[: args.samples]
    calib = reader.calibration(tokens[0])
    K, height = np.asarray(calib.intrinsics, float), float(calib.cam_to_ego[2, 3])
    tc = recipe("default")
    arms = {}
    for variant in args.variants:
        for size in args.sizes:
            cfg = preset("long", variant, camera_backbone="efficientnet-lite0", image_size=_size(size))
            ds = MapDataset(args.dataroot, "v1.0-mini", tokens, cfg, Path(args.cache), AugmentConfig(enabled=True), seed=0)
            build_cache(ds, 0, progress=False)
            collate = Collate(cfg)
            order = np.concatenate([epoch_order(len(ds), 0, e)
                                    for e in range(-(-args.steps * args.batch_size // len(ds)) + 1)])
            batches = [collate([ds[int(i)] for i in order[k * args.batch_size:(k + 1) * args.batch_size]])
                       for k in range(args.steps)]
            torch.manual_seed(0)
            model = build_model(cfg).train()
            arms[f"{variant} {size}"] = dict(
                variant=variant, size=size, cfg=cfg, batches=batches, model=model, crit=SuperFusionLoss(tc.loss),
                opt=torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay), train=[], infer=[],
                one=collate([ds[0]]))
            log(f"{variant} {size}: {len(tokens)} samples cached")
    load_before = list(os.getloadavg())
    for k in range(args.steps):
        for name, a in arms.items():
            inputs, targets, _ = a["batches"][k]
            t0 = time.perf_counter()
            out = a["model"](**inputs)
            total, _ = a["crit"](out, _to(targets, torch.device("cpu")))
            a["opt"].zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(a["model"].parameters(), tc.grad_clip)
            a["opt"].step()
            a["train"].append(time.perf_counter() - t0)
        log(f"step {k + 1}/{args.steps}: " + " | ".join(f"{n} {a['train'][-1]:.2f} s" for n, a in arms.items()))
    for a in arms.values():
        a["model"].eval()
    with torch.no_grad():
        for _ in range(args.infer):
            for a in arms.values():
                inputs = a["one"][0]
                t0 = time.perf_counter()
                a["model"](**inputs)
                a["infer"].append(time.perf_counter() - t0)
    skip = 2  # warm-up left out of the medians
    res = {"cpu": cpu_model(), "load_before": load_before, "load_after": list(os.getloadavg()), "threads": args.threads,
           "torch": torch.__version__, "batch_size": args.batch_size, "steps": args.steps, "arms": {}}
    first = {}
    for name, a in arms.items():
        cfg = a["cfg"]
        rows = far_rows(cfg, K, height)
        tr, inf = float(np.median(a["train"][skip:])), float(np.median(a["infer"][skip:]))
        first.setdefault(a["variant"], (tr, inf))
        res["arms"][name] = {"variant": a["variant"], "image_size": list(cfg.image_size), "far_image_rows": rows,
                             "far_feature_rows": rows / cfg.feature_stride, "train_s_median": tr, "infer_s_median": inf,
                             "train_x": tr / first[a["variant"]][0], "infer_x": inf / first[a["variant"]][1]}
    write_results(args.json, res)
    print("| arm | 30-90 m image rows | feature rows | train s/step | x | inference s/frame | x |")
    print("|---|---:|---:|---:|---:|---:|---:|")
    for name, r in res["arms"].items():
        print(f"| {name} | {r['far_image_rows']:.1f} | {r['far_feature_rows']:.1f} | {r['train_s_median']:.2f} | "
              f"x{r['train_x']:.2f} | {r['infer_s_median']:.3f} | x{r['infer_x']:.2f} |")
    print(f"load average {res['load_before'][0]:.1f} -> {res['load_after'][0]:.1f}; JSON: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
