"""Inference latency: torch eager vs onnxruntime fp32 vs onnxruntime int8, side by side.

The same simulated frames (engine preprocessing, done once, not timed) go through the
three back ends in an interleaved loop (frame by frame: torch, fp32, int8), at 1 and 2
intra-op threads; reported per back end: median and p95 of the network call in ms, and
the ratios of the medians. Also:

- FLOPs: 2 x the multiply-accumulates of every Conv / ConvTranspose / MatMul / Gemm in
  the fp32 ONNX graph, with the shapes of their tensors taken from one onnxruntime run
  of that graph on a benchmark frame (all those tensors exposed as extra outputs); the
  elementwise ops, pooling and resizing are not counted. Cross-checked with torch's
  ``FlopCounterMode`` on the same inputs.
- the fraction of this CPU's FP32 peak: threads x clock (GHz, lscpu / /proc/cpuinfo) x
  FLOPs per cycle per core for the widest ISA lscpu lists (AVX-512 with 2 FMA units:
  64; AVX2 + FMA: 32; else 8).
- the int8 model's semantic IoU per distance interval vs the fp32 one on the same
  frames (GT rasters of the simulated maps).
- with ``--paper``: the `paper` preset exported once (random weights), its size and its
  onnxruntime fp32 latency over two runs.

Usage (random weights unless a checkpoint is given or runs/small-v1/best.pt exists):
``python bench/bench_inference.py [--checkpoint C] [--dataroot D] [--paper]``.
Writes bench/results/inference.json and prints a Markdown table. Measures only; asserts
nothing. Timings on a shared machine are noisy: compare the side-by-side ratios, and
see the load average recorded with them.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CKPT = ROOT / "runs" / "small-v1" / "best.pt"
MAC_OPS = ("Conv", "ConvTranspose", "MatMul", "Gemm")


# ---- CPU peak ------------------------------------------------------------------------
def cpu_peak(threads: int) -> dict:
    """Estimated FP32 peak (GFLOP/s) of ``threads`` cores: cores x GHz x FLOPs/cycle."""
    try:
        text = subprocess.run(["lscpu"], capture_output=True, text=True, timeout=10).stdout
    except (OSError, subprocess.SubprocessError):
        text = ""
    flags = set(re.search(r"Flags:\s*(.*)", text).group(1).split()) if "Flags:" in text else set()
    ghz = None
    m = re.search(r"CPU max MHz:\s*([\d.]+)", text)
    if m:
        ghz = float(m.group(1)) / 1e3
    else:
        try:
            mhz = re.search(r"cpu MHz\s*:\s*([\d.]+)", Path("/proc/cpuinfo").read_text())
            ghz = float(mhz.group(1)) / 1e3 if mhz else None
        except OSError:
            ghz = None
    if "avx512f" in flags:
        isa, per_cycle = "AVX-512 (2 FMA units: 2 x 16 lanes x 2)", 64
    elif "avx2" in flags and "fma" in flags:
        isa, per_cycle = "AVX2 + FMA (2 x 8 lanes x 2)", 32
    else:
        isa, per_cycle = "SSE (assumed 8)", 8
    model = re.search(r"Model name:\s*(.*)", text)
    ghz = ghz or 2.0
    return {"cpu": model.group(1).strip() if model else platform.processor(), "ghz": ghz, "isa": isa,
            "flops_per_cycle_per_core": per_cycle, "threads": threads,
            "peak_gflops": threads * ghz * per_cycle,
            "how": "threads x clock (lscpu 'CPU max MHz', else /proc/cpuinfo 'cpu MHz') x FLOPs/cycle/core "
                   "of the widest ISA in lscpu's flags"}


# ---- FLOPs ---------------------------------------------------------------------------
def onnx_flops(path: Path, feed: dict) -> dict:
    """2 x MACs of the MAC_OPS nodes, shapes from one ORT run exposing their tensors."""
    import onnx
    import onnxruntime as ort

    proto = onnx.load(str(path))
    inits = {i.name: list(i.dims) for i in proto.graph.initializer}
    nodes = [n for n in proto.graph.node if n.op_type in MAC_OPS]
    have = {o.name for o in proto.graph.output}
    wanted = sorted({t for n in nodes for t in list(n.input[:2]) + [n.output[0]]
                     if t and t not in inits and t not in have})
    for t in wanted:
        proto.graph.output.append(onnx.helper.make_empty_tensor_value_info(t))
    with tempfile.TemporaryDirectory() as tmp:
        p = Path(tmp) / "probe.onnx"
        onnx.save(proto, str(p))
        so = ort.SessionOptions()
        so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_DISABLE_ALL
        sess = ort.InferenceSession(str(p), so, providers=["CPUExecutionProvider"])
        names = [o.name for o in sess.get_outputs()]
        shapes = {n: list(v.shape) for n, v in zip(names, sess.run(None, feed))}
    shapes.update(inits)
    by_op: dict[str, int] = {}
    for n in nodes:
        out = shapes[n.output[0]]
        if n.op_type in ("Conv", "ConvTranspose"):
            w = shapes[n.input[1]]  # (Cout, Cin/g, kh, kw) / (Cin, Cout/g, kh, kw)
            if n.op_type == "Conv":
                macs = int(np.prod(out)) * int(np.prod(w[1:]))
            else:
                macs = int(np.prod(shapes[n.input[0]])) * int(np.prod(w[1:]))
        elif n.op_type == "MatMul":
            a = shapes[n.input[0]]
            macs = int(np.prod(out)) * int(a[-1])
        else:  # Gemm
            a = shapes[n.input[0]]
            trans_a = any(x.name == "transA" and x.i for x in n.attribute)
            macs = int(np.prod(out)) * int(a[0] if trans_a else a[-1])
        by_op[n.op_type] = by_op.get(n.op_type, 0) + 2 * macs
    return {"flops": int(sum(by_op.values())), "by_op": by_op, "nodes": len(nodes),
            "how": "2 x MACs of Conv/ConvTranspose/MatMul/Gemm in the ONNX graph, shapes from an ORT run"}


def torch_flops(model, feed: dict) -> int:
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model(**{k: torch.from_numpy(v) for k, v in feed.items()})
    return int(fc.get_total_flops())


# ---- data ----------------------------------------------------------------------------
def ensure_dataroot(dataroot: str | None, work: Path, samples: int) -> Path:
    if dataroot:
        return Path(dataroot)
    from superfusion.datasets.sim.simulate import simulate

    root = work / "sim"
    if not (root / "v1.0-mini" / "sample.json").is_file():
        simulate(root, "v1.0-mini", n_scenes=1, n_samples=samples, seed=11, sweeps_per_sample=2, progress=False)
    return root


def stats(ms: list[float]) -> dict:
    a = np.asarray(ms)
    return {"median_ms": float(np.median(a)), "p95_ms": float(np.percentile(a, 95)), "runs": int(a.size)}


def markdown(rows: list[dict]) -> str:
    u8 = "ort_u8s8" in rows[0]
    lines = ["| threads | torch eager ms (p95) | ORT fp32 ms (p95) | ORT int8 S8S8 ms (p95) | fp32 vs torch | "
             "int8 vs fp32 | fp32 % of peak |" + (" ORT U8S8 ms (p95) | U8S8 vs fp32 |" if u8 else ""),
             "|---:|---:|---:|---:|---:|---:|---:|" + ("---:|---:|" if u8 else "")]
    for r in rows:
        t, f, q = r["torch_eager"], r["ort_fp32"], r["ort_int8"]
        lines.append(f"| {r['threads']} | {t['median_ms']:.1f} ({t['p95_ms']:.1f}) | {f['median_ms']:.1f} "
                     f"({f['p95_ms']:.1f}) | {q['median_ms']:.1f} ({q['p95_ms']:.1f}) | "
                     f"x{r['speedup_fp32_vs_torch']:.2f} | x{r['speedup_int8_vs_fp32']:.2f} | "
                     f"{r['fp32_fraction_of_peak'] * 100:.1f} % |"
                     + (f" {r['ort_u8s8']['median_ms']:.1f} ({r['ort_u8s8']['p95_ms']:.1f}) | "
                        f"x{r['speedup_u8s8_vs_fp32']:.2f} |" if u8 else ""))
    return "\n".join(lines)


def bench_paper(work: Path, threads: int, runs: int) -> dict:
    import torch

    from superfusion.cli.export import toy_feeds
    from superfusion.export.model import build_model, count_parameters
    from superfusion.export.onnx_export import export_onnx
    from superfusion.runtime.config import preset
    from superfusion.runtime.engine import Engine

    torch.manual_seed(0)
    model = build_model(preset("paper")).eval()
    path = work / "paper.onnx"
    t0 = time.perf_counter()
    export_onnx(model, path)
    export_s = time.perf_counter() - t0
    eng = Engine(path, threads=threads)
    feed = toy_feeds(model.cfg, eng.frustums)[0][0]
    times = []
    for _ in range(runs):
        t1 = time.perf_counter()
        eng.run(feed)
        times.append((time.perf_counter() - t1) * 1e3)
    fl = onnx_flops(path, feed)
    return {"parameters": count_parameters(model), "onnx_bytes": path.stat().st_size, "export_s": export_s,
            "threads": threads, "ort_fp32_ms": times, "flops": fl["flops"],
            "fp32_fraction_of_peak": fl["flops"] / (min(times) * 1e-3) / (cpu_peak(threads)["peak_gflops"] * 1e9)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", default="small", choices=("tiny", "small", "paper"))
    ap.add_argument("--checkpoint", default=None, help=f"trained checkpoint (default {DEFAULT_CKPT} if present)")
    ap.add_argument("--dataroot", default=None, help="nuScenes-format frames (default: simulate 1 scene)")
    ap.add_argument("--version", default="v1.0-mini")
    ap.add_argument("--samples", type=int, default=10, help="key frames to simulate without --dataroot")
    ap.add_argument("--calib-frames", type=int, default=4, help="int8 calibration frames (not timed)")
    ap.add_argument("--frames", type=int, default=6, help="benchmark frames (after the calibration ones)")
    ap.add_argument("--repeats", type=int, default=4, help="passes over the benchmark frames")
    ap.add_argument("--threads", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--u8s8", action="store_true", help="also time a U8S8 (uint8 activations) int8 model")
    ap.add_argument("--paper", action="store_true", help="also export the paper preset and time it")
    ap.add_argument("--paper-runs", type=int, default=2)
    ap.add_argument("--work", default=None, help="folder for the ONNX files (default: a temp dir)")
    ap.add_argument("--out", default=str(ROOT / "bench" / "results" / "inference.json"))
    args = ap.parse_args(argv)

    import torch

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.evaluation.iou import IoUAccumulator, gt_semantic
    from superfusion.evaluation.quantized import iou_table
    from superfusion.export.metadata import export_metadata
    from superfusion.export.model import build_model
    from superfusion.export.onnx_export import export_onnx
    from superfusion.export.quantize import quantize_int8
    from superfusion.export.train import load_checkpoint
    from superfusion.runtime.config import ModelConfig, preset
    from superfusion.runtime.engine import Engine

    load_before = os.getloadavg()
    t_start = time.perf_counter()
    work = Path(args.work) if args.work else Path(tempfile.mkdtemp(prefix="bench_inference_"))
    work.mkdir(parents=True, exist_ok=True)
    ck_path = args.checkpoint or (str(DEFAULT_CKPT) if DEFAULT_CKPT.is_file() else None)
    ck = None
    if ck_path:
        ck = load_checkpoint(ck_path)
        model = build_model(ModelConfig.from_json(ck["config"]))
        model.load_state_dict(ck["model"])
    else:
        torch.manual_seed(0)
        model = build_model(preset(args.preset))
    model.eval()
    cfg = model.cfg
    fp32, int8 = work / f"{cfg.preset}.onnx", work / f"{cfg.preset}.int8.onnx"
    print(f"exporting {cfg.preset} ({'checkpoint ' + ck_path if ck_path else 'random weights'}) -> {fp32}",
          file=sys.stderr)
    export_onnx(model, fp32, metadata=export_metadata(ck, ck_path))
    root = ensure_dataroot(args.dataroot, work, args.samples)
    reader = NuScenesReader(root, args.version)
    tokens = reader.sample_tokens()
    cal_tok = tokens[:args.calib_frames]
    bench_tok = tokens[args.calib_frames:args.calib_frames + args.frames] or cal_tok
    e0 = Engine(fp32, threads=2)
    prep = lambda toks: [e0.prepare(reader.frame(t, sweeps=e0.sweeps)) for t in toks]  # noqa: E731
    print(f"quantising on {len(cal_tok)} frames -> {int8}", file=sys.stderr)
    qsum = quantize_int8(fp32, int8, prep(cal_tok))
    u8 = None
    if args.u8s8:
        u8 = work / f"{cfg.preset}.u8s8.onnx"
        quantize_int8(fp32, u8, prep(cal_tok), activations="uint8")
    feeds = prep(bench_tok)
    tfeeds = [{k: torch.from_numpy(v) for k, v in f.items()} for f in feeds]

    # IoU of fp32 / int8 vs GT on the benchmark frames
    acc = {"fp32": IoUAccumulator(cfg.grid), "int8": IoUAccumulator(cfg.grid)}
    e32, e8 = Engine(fp32, threads=2), Engine(int8, threads=2)
    agree = []
    for tok, f in zip(bench_tok, feeds):
        a, b = e32.run(f)["semantic"][0].argmax(0), e8.run(f)["semantic"][0].argmax(0)
        g = gt_semantic(reader, tok, cfg.grid)
        acc["fp32"].add(a, g)
        acc["int8"].add(b, g)
        agree.append(float((a == b).mean()))
    iou = {k: v.result() for k, v in acc.items()}
    delta = {c: {i: iou["int8"][c][i] - iou["fp32"][c][i] for i in iou["fp32"][c]} for c in iou["fp32"]}
    iou_rep = {"iou_fp32": iou["fp32"], "iou_int8": iou["int8"], "iou_delta": delta,
               "argmax_agreement_mean": float(np.mean(agree))}

    fl = onnx_flops(fp32, feeds[0])
    fl["torch_flop_counter"] = torch_flops(model, feeds[0])
    rows = []
    for t in args.threads:
        torch.set_num_threads(t)
        sess = {"ort_fp32": Engine(fp32, threads=t), "ort_int8": Engine(int8, threads=t)}
        if u8 is not None:
            sess["ort_u8s8"] = Engine(u8, threads=t)
        ms = {"torch_eager": [], **{k: [] for k in sess}}
        for rep in range(args.repeats + 1):  # the first pass warms up, not recorded
            for f, tf in zip(feeds, tfeeds):
                t0 = time.perf_counter()
                with torch.no_grad():
                    model(**tf)
                lap = {"torch_eager": time.perf_counter() - t0}
                for k, e in sess.items():
                    t1 = time.perf_counter()
                    e.run(f)
                    lap[k] = time.perf_counter() - t1
                if rep > 0:
                    for k, v in lap.items():
                        ms[k].append(v * 1e3)
        row = {"threads": t, **{k: stats(v) for k, v in ms.items()}}
        peak = cpu_peak(t)
        row["speedup_fp32_vs_torch"] = row["torch_eager"]["median_ms"] / row["ort_fp32"]["median_ms"]
        row["speedup_int8_vs_fp32"] = row["ort_fp32"]["median_ms"] / row["ort_int8"]["median_ms"]
        row["speedup_int8_vs_torch"] = row["torch_eager"]["median_ms"] / row["ort_int8"]["median_ms"]
        if "ort_u8s8" in row:
            row["speedup_u8s8_vs_fp32"] = row["ort_fp32"]["median_ms"] / row["ort_u8s8"]["median_ms"]
        for k, name in (("torch_eager", "torch"), ("ort_fp32", "fp32"), ("ort_int8", "int8")):
            # int8: the same FLOPs over the FP32 peak (an "effective" fraction)
            row[f"{name}_fraction_of_peak"] = fl["flops"] / (row[k]["median_ms"] * 1e-3) / (peak["peak_gflops"] * 1e9)
        row["peak_gflops"] = peak["peak_gflops"]
        rows.append(row)
        print(f"threads {t}: torch {row['torch_eager']['median_ms']:.1f} ms, fp32 {row['ort_fp32']['median_ms']:.1f} ms,"
              f" int8 {row['ort_int8']['median_ms']:.1f} ms", file=sys.stderr)
    result = {
        "preset": cfg.preset, "weights": ck_path or "random init (seed 0)", "dataroot": str(root),
        "frames": len(feeds), "calibration_frames": len(cal_tok), "repeats": args.repeats,
        "points_per_frame": [int(len(f["point_features"])) for f in feeds],
        "onnx_bytes": {"fp32": fp32.stat().st_size, "int8": int8.stat().st_size}, "quantization": qsum,
        "flops_per_frame": fl, "cpu": cpu_peak(1), "results": rows, "int8_iou": iou_rep,
        "python": platform.python_version(), "torch": torch.__version__,
        "onnxruntime": __import__("onnxruntime").__version__,
        "timed": "the network call only (inputs prepared beforehand), interleaved torch / fp32 / int8 per frame",
    }
    if args.paper:
        print("exporting the paper preset (random weights)", file=sys.stderr)
        result["paper"] = bench_paper(work, max(args.threads), args.paper_runs)
    result.update(load_avg_before=load_before, load_avg_after=os.getloadavg(),
                  wall_s=time.perf_counter() - t_start)
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    if "paper" not in result and out.is_file():  # keep an earlier run's (slow) paper measurement
        try:
            old = json.loads(out.read_text())
        except (OSError, json.JSONDecodeError):
            old = {}
        if "paper" in old:
            result["paper"] = {**old["paper"], "measured_in_an_earlier_run": True,
                               "load_avg_of_that_run": old.get("load_avg_after")}
    out.write_text(json.dumps(result, indent=2, default=lambda x: None if isinstance(x, float) else str(x)))
    gf = fl["flops"] / 1e9
    print(f"\n{cfg.preset}, {result['weights']}, {len(feeds)} frames x {args.repeats} passes; "
          f"{gf:.2f} GFLOP/frame (ONNX graph MACs x 2; torch counter {fl['torch_flop_counter'] / 1e9:.2f}); "
          f"peak {rows[0]['peak_gflops'] / rows[0]['threads']:.0f} GFLOP/s per core ({result['cpu']['isa']}, "
          f"{result['cpu']['ghz']:.2f} GHz); load avg {load_before[0]:.1f} -> {result['load_avg_after'][0]:.1f}\n")
    print(markdown(rows))
    print("\nint8 vs fp32 semantic IoU (%) on the same frames:\n" + iou_table(iou_rep))
    if "paper" in result:
        p = result["paper"]
        print(f"\npaper preset: {p['parameters'] / 1e6:.1f} M parameters, ONNX {p['onnx_bytes'] / 2 ** 20:.0f} MiB "
              f"(export {p['export_s']:.0f} s), ORT fp32 at {p['threads']} threads: "
              + ", ".join(f"{t:.0f}" for t in p["ort_fp32_ms"]) + f" ms; {p['flops'] / 1e9:.0f} GFLOP/frame, "
              f"{100 * p['fp32_fraction_of_peak']:.1f} % of peak")
    print(f"\nwrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
