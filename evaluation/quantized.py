"""int8 against fp32 on the same frames: what quantisation costs in IoU, agreement and
latency (onnxruntime only, no torch); ``superfusion export --quantize int8`` prints it."""
from __future__ import annotations

import time

import numpy as np

from .iou import IoUAccumulator, gt_semantic


def split_tokens(tokens: list[str], calib: int, held_out: int) -> tuple[list[str], list[str]]:
    """First ``calib`` tokens calibrate; up to ``held_out`` of the rest evaluate (all of
    them again when nothing is left over, which the report then says)."""
    cal = tokens[:max(1, calib)]
    rest = tokens[len(cal):][:held_out]
    return cal, rest


def sim_feeds(engine, reader, tokens) -> list[dict]:
    return [engine.prepare(reader.frame(t, sweeps=engine.sweeps, **engine.frame_options)) for t in tokens]


def compare_int8(fp32_path, int8_path, reader, tokens: list[str], threads: int = 2, repeats: int = 3) -> dict:
    """fp32 vs int8 on the same frames: semantic IoU per class / interval of each vs the
    GT, their difference (int8 - fp32, IoU points in [0, 1]), the argmax agreement, the
    worst correlation and max abs difference (relative to max |fp32 logit|) of the
    semantic logits, and
    the median inference latency (ms, ``Engine.run`` only, runs interleaved)."""
    from superfusion.runtime.engine import Engine

    e32, e8 = Engine(fp32_path, threads=threads), Engine(int8_path, threads=threads)
    grid = e32.config.grid
    acc = {"fp32": IoUAccumulator(grid), "int8": IoUAccumulator(grid)}
    feeds = sim_feeds(e32, reader, tokens)
    agree, corr, err, t32, t8 = [], [], [], [], []
    for tok, feed in zip(tokens, feeds):
        la, lb = e32.run(feed)["semantic"][0], e8.run(feed)["semantic"][0]
        corr.append(float(np.corrcoef(la.ravel(), lb.ravel())[0, 1]))
        err.append(float(np.abs(la - lb).max() / max(float(np.abs(la).max()), 1e-12)))
        a, b = la.argmax(0), lb.argmax(0)
        g = gt_semantic(reader, tok, grid)
        acc["fp32"].add(a, g)
        acc["int8"].add(b, g)
        agree.append(float((a == b).mean()))
    for _ in range(repeats):
        for feed in feeds:
            t0 = time.perf_counter()
            e32.run(feed)
            t1 = time.perf_counter()
            e8.run(feed)
            t2 = time.perf_counter()
            t32.append((t1 - t0) * 1e3)
            t8.append((t2 - t1) * 1e3)
    res = {k: v.result() for k, v in acc.items()}
    delta = {c: {i: res["int8"][c][i] - res["fp32"][c][i] for i in res["fp32"][c]} for c in res["fp32"]}
    m32, m8 = float(np.median(t32)), float(np.median(t8))
    return {"frames": len(tokens), "threads": threads, "iou_fp32": res["fp32"], "iou_int8": res["int8"],
            "iou_delta": delta, "argmax_agreement_mean": float(np.mean(agree)),
            "argmax_agreement_min": float(np.min(agree)), "semantic_logit_corr_min": float(np.min(corr)),
            "semantic_max_rel_err": float(np.max(err)), "median_ms_fp32": m32, "median_ms_int8": m8,
            "speedup": m32 / m8 if m8 > 0 else float("nan")}


def iou_table(rep: dict) -> str:
    """Mean IoU per interval: fp32, int8 and the change, in percent (Markdown)."""
    names = list(rep["iou_fp32"]["mean"])
    rows = ["| model | " + " | ".join(f"{n} m" if n != "all" else "all" for n in names) + " |",
            "|---|" + "---:|" * len(names)]

    def cells(d):
        return " | ".join("n/a" if not np.isfinite(d[n]) else f"{100 * d[n]:+.2f}" if d is rep["iou_delta"]["mean"]
                          else f"{100 * d[n]:.2f}" for n in names)
    rows.append("| fp32 mean IoU | " + cells(rep["iou_fp32"]["mean"]) + " |")
    rows.append("| int8 mean IoU | " + cells(rep["iou_int8"]["mean"]) + " |")
    rows.append("| change (points) | " + cells(rep["iou_delta"]["mean"]) + " |")
    return "\n".join(rows)
