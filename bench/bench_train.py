"""Training-step speed: float32 NCHW vs bf16 autocast + channels-last, side by side.

    .venv/bin/python bench/bench_train.py --dataroot D [--presets small long --steps 30]

For each preset: the first ``--samples`` key frames of D go through the training data
path (the cache, then mirror/photometric augmentation and ``Collate`` in this process,
timed: "data"); then the SAME batches, in the same order, train two copies of the
network from the same initial weights, one in float32 and one in bf16 + channels-last
(``export.train.Precision``), their steps interleaved so that machine load hits both
alike ("network" = forward + losses + backward + clip + Adam step). Reported: median
seconds per step, ratios, and how closely the bf16 loss curve follows the float32 one
(the same steps, the same data). JSON to ``bench/results/train.json``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path

import numpy as np


def _load() -> list[float]:
    return list(os.getloadavg())


def run_preset(name: str, dataroot: str, samples: int, steps: int, batch: int, cache: Path, log) -> dict:
    import torch

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.export.augment import AugmentConfig
    from superfusion.export.data import Collate, MapDataset, build_cache, epoch_order
    from superfusion.export.losses import SuperFusionLoss
    from superfusion.export.model import build_model
    from superfusion.export.train import Precision, _to, lr_factor, recipe
    from superfusion.runtime.config import preset

    cfg = preset(name)
    reader = NuScenesReader(dataroot)
    tokens = reader.sample_tokens()[:samples]
    ds = MapDataset(dataroot, "v1.0-mini", tokens, cfg, cache, AugmentConfig(enabled=True), seed=0)
    build_cache(ds, 0, progress=False)
    collate = Collate(cfg)
    order = np.concatenate([epoch_order(len(ds), 0, e) for e in range(-(-steps * batch // len(ds)) + 1)])
    batches, data_s = [], []
    for k in range(steps):
        idx = order[k * batch:(k + 1) * batch]
        t0 = time.perf_counter()
        items = [ds[int(i)] for i in idx]
        batches.append(collate(items))
        data_s.append(time.perf_counter() - t0)
    tc = recipe("default")
    device = torch.device("cpu")
    arms = {}
    for prec_name in ("fp32", "bf16"):
        torch.manual_seed(0)
        prec = Precision(prec_name, device)
        model = prec.prepare(build_model(cfg))
        opt = torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        arms[prec_name] = dict(prec=prec, model=model.train(), opt=opt, crit=SuperFusionLoss(tc.loss), times=[],
                               loss=[])
    for k, (inputs, targets, _) in enumerate(batches):
        for prec_name, a in arms.items():
            t0 = time.perf_counter()
            for g in a["opt"].param_groups:
                g["lr"] = tc.lr * lr_factor(tc.schedule, k, steps, tc.warmup_steps)
            with a["prec"]:
                out = a["model"](**a["prec"].inputs(inputs))
            total, _ = a["crit"](a["prec"].outputs(out), _to(targets, device))
            a["opt"].zero_grad(set_to_none=True)
            total.backward()
            torch.nn.utils.clip_grad_norm_(a["model"].parameters(), tc.grad_clip)
            a["opt"].step()
            a["times"].append(time.perf_counter() - t0)
            a["loss"].append(float(total.detach()))
        log(f"{name} step {k + 1}/{steps}: fp32 {arms['fp32']['times'][-1]:.2f} s loss {arms['fp32']['loss'][-1]:.3f}"
            f" | bf16 {arms['bf16']['times'][-1]:.2f} s loss {arms['bf16']['loss'][-1]:.3f}")
    skip = 2  # warm-up steps left out of the medians
    med = {p: float(np.median(a["times"][skip:])) for p, a in arms.items()}
    data = float(np.median(data_s))
    lf, lb = np.array(arms["fp32"]["loss"]), np.array(arms["bf16"]["loss"])
    w = 5
    smooth = lambda x: np.convolve(x, np.ones(w) / w, mode="valid")  # noqa: E731
    return {
        "preset": name, "image_size": list(cfg.image_size), "image_crop": list(cfg.image_crop),
        "batch_size": batch, "steps": steps, "samples": len(tokens),
        "data_s_median": data, "network_s_median": med,
        "whole_step_s": {p: data + m for p, m in med.items()},
        "network_speedup": med["fp32"] / med["bf16"],
        "whole_step_speedup": (data + med["fp32"]) / (data + med["bf16"]),
        "loss_fp32": lf.tolist(), "loss_bf16": lb.tolist(),
        "loss_first_last_fp32": [float(lf[:w].mean()), float(lf[-w:].mean())],
        "loss_first_last_bf16": [float(lb[:w].mean()), float(lb[-w:].mean())],
        "loss_max_rel_diff_smoothed": float(np.max(np.abs(smooth(lb) - smooth(lf)) / np.abs(smooth(lf)))),
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--presets", nargs="+", default=["small", "long"])
    ap.add_argument("--samples", type=int, default=40)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--batch-size", type=int, default=4)
    ap.add_argument("--threads", type=int, default=1)
    ap.add_argument("--cache", default="/tmp/superfusion-bench-train-cache")
    ap.add_argument("--json", default=str(Path(__file__).parent / "results" / "train.json"))
    args = ap.parse_args(argv)
    import torch

    from superfusion.export.train import bf16_supported

    torch.set_num_threads(args.threads)
    res = {"load_before": _load(), "threads": args.threads, "torch": torch.__version__,
           "bf16_units": bf16_supported(torch.device("cpu")), "presets": {}}
    for name in args.presets:
        res["presets"][name] = run_preset(name, args.dataroot, args.samples, args.steps, args.batch_size,
                                          Path(args.cache), lambda s: print(s, file=sys.stderr, flush=True))
    res["load_after"] = _load()
    Path(args.json).parent.mkdir(parents=True, exist_ok=True)
    Path(args.json).write_text(json.dumps(res, indent=1))
    print("| preset | data s | network fp32 s | network bf16 s | network x | whole step fp32 s | bf16 s | whole x |"
          " loss fp32 first->last | bf16 first->last |")
    print("|---|---:|---:|---:|---:|---:|---:|---:|---|---|")
    for name, r in res["presets"].items():
        n, wst = r["network_s_median"], r["whole_step_s"]
        a, b = r["loss_first_last_fp32"], r["loss_first_last_bf16"]
        print(f"| {name} | {r['data_s_median']:.2f} | {n['fp32']:.2f} | {n['bf16']:.2f} | x{r['network_speedup']:.2f} |"
              f" {wst['fp32']:.2f} | {wst['bf16']:.2f} | x{r['whole_step_speedup']:.2f} | {a[0]:.3f} -> {a[1]:.3f} |"
              f" {b[0]:.3f} -> {b[1]:.3f} |")
    print(f"load average {res['load_before'][0]:.1f} -> {res['load_after'][0]:.1f}; JSON: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
