"""Training-step speed: the landed float32 step, float32 with the new pooling sums, and
bf16 autocast + channels-last, side by side.

    .venv/bin/python bench/bench_train.py --dataroot D [--presets small long --steps 30]

For each preset: the first ``--samples`` key frames of D go through the training data
path (the cache, then mirror/photometric augmentation and ``Collate`` in this process,
timed: "data"); then the SAME batches, in the same order, train three copies of the
network from the same initial weights, their steps interleaved so that machine load hits
all alike ("network" = forward + losses + backward + clip + Adam step):
- ``landed``: float32 NCHW with the prefix-sum pooling under autograd (the training step
  before bf16: ``export.pooling.AUTOGRAD_INDEX_ADD = False``);
- ``fp32``: float32 NCHW with the index_add pooling sums;
- ``bf16``: bf16 autocast + channels-last (``export.train.Precision``), index_add sums.
Reported: median seconds per step, ratios against ``landed``, and how closely the loss
curves follow each other (the same steps, the same data). JSON to ``bench/results/train.json``.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

import numpy as np
from _results import write_results  # bench/_results.py (this folder is on the path)


def _load() -> list[float]:
    return list(os.getloadavg())


def run_preset(name: str, dataroot: str, samples: int, steps: int, batch: int, cache: Path, log) -> dict:
    import torch

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.export import pooling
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
    for arm in ("landed", "fp32", "bf16"):
        torch.manual_seed(0)
        prec = Precision("bf16" if arm == "bf16" else "fp32", device)
        model = prec.prepare(build_model(cfg))
        opt = torch.optim.Adam(model.parameters(), lr=tc.lr, weight_decay=tc.weight_decay)
        arms[arm] = dict(prec=prec, model=model.train(), opt=opt, crit=SuperFusionLoss(tc.loss), times=[],
                         loss=[])
    for k, (inputs, targets, _) in enumerate(batches):
        for arm, a in arms.items():
            pooling.AUTOGRAD_INDEX_ADD = arm != "landed"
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
        log(f"{name} step {k + 1}/{steps}: " + " | ".join(
            f"{arm} {a['times'][-1]:.2f} s loss {a['loss'][-1]:.3f}" for arm, a in arms.items()))
    pooling.AUTOGRAD_INDEX_ADD = True
    skip = 2  # warm-up steps left out of the medians
    med = {p: float(np.median(a["times"][skip:])) for p, a in arms.items()}
    data = float(np.median(data_s))
    losses = {p: np.array(a["loss"]) for p, a in arms.items()}
    w = 5
    smooth = lambda x: np.convolve(x, np.ones(w) / w, mode="valid")  # noqa: E731
    ref = smooth(losses["landed"])
    return {
        "preset": name, "image_size": list(cfg.image_size), "image_crop": list(cfg.image_crop),
        "batch_size": batch, "steps": steps, "samples": len(tokens),
        "data_s_median": data, "network_s_median": med,
        "whole_step_s": {p: data + m for p, m in med.items()},
        "network_speedup_vs_landed": {p: med["landed"] / m for p, m in med.items()},
        "whole_step_speedup_vs_landed": {p: (data + med["landed"]) / (data + m) for p, m in med.items()},
        "loss": {p: v.tolist() for p, v in losses.items()},
        "loss_first_last": {p: [float(v[:w].mean()), float(v[-w:].mean())] for p, v in losses.items()},
        "loss_max_rel_diff_vs_landed_smoothed": {p: float(np.max(np.abs(smooth(v) - ref) / np.abs(ref)))
                                                 for p, v in losses.items()},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=(__doc__ or "").split("\n")[0])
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
    write_results(args.json, res)
    print("| preset | arm | network s/step | x vs landed | whole step s | x vs landed | loss first -> last 5 |")
    print("|---|---|---:|---:|---:|---:|---|")
    for name, r in res["presets"].items():
        for arm in ("landed", "fp32", "bf16"):
            a = r["loss_first_last"][arm]
            print(f"| {name} | {arm} | {r['network_s_median'][arm]:.2f} | x{r['network_speedup_vs_landed'][arm]:.2f} |"
                  f" {r['whole_step_s'][arm]:.2f} | x{r['whole_step_speedup_vs_landed'][arm]:.2f} |"
                  f" {a[0]:.3f} -> {a[1]:.3f} |")
        print(f"(data {r['data_s_median']:.2f} s a batch, in the step's own process)")
    print(f"load average {res['load_before'][0]:.1f} -> {res['load_after'][0]:.1f}; JSON: {args.json}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
