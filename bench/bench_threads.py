"""Which parts of the network gain from a second intra-op thread, per operator type.

    python bench/bench_threads.py --model long-fp32.onnx --int8-model models/superfusion-long.onnx \
        --dataroot /work/data/bench2/test [--frames 4 --rounds 3 --json bench/results/threads.json]

For each runtime and file (onnxruntime on both files, OpenVINO bf16 on the fp32 file and
its int8 kernels on the int8 file) it runs the same prepared frames at 1 and at 2 threads
with the runtime's own profiler on (onnxruntime ``enable_profiling``, OpenVINO
``PERF_COUNT``) and sums the kernel time per operator type: the speed-up of each type and
its share of the 1-thread time say where a second thread helps and where it cannot
(sequential kernels). Wall time per run is the median over ``--rounds`` x ``--frames``
runs after one warm-up pass. The profiles add a little time of their own; compare the
ratios. Needs the openvino extra for the OpenVINO rows.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
from _results import write_results  # bench/_results.py (this folder is on the path)


def ort_profile(path: str, feeds: list[dict], threads: int, rounds: int) -> tuple[float, dict[str, float]]:
    import onnxruntime as ort

    so = ort.SessionOptions()
    so.intra_op_num_threads = threads
    so.inter_op_num_threads = 1
    so.enable_mem_pattern = False
    so.enable_profiling = True
    so.profile_file_prefix = os.path.join(tempfile.mkdtemp(prefix="sf-threads-"), f"ort_t{threads}")
    s = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
    names = [o.name for o in s.get_outputs()]
    for f in feeds:  # warm-up, left out below
        s.run(names, f)
    for _ in range(rounds):
        for f in feeds:
            s.run(names, f)
    prof = s.end_profiling()
    events = json.loads(Path(prof).read_text())
    Path(prof).unlink()
    runs = [e["dur"] / 1e3 for e in events if e.get("name") == "model_run"][len(feeds):]
    by: collections.Counter = collections.Counter()
    for e in events:
        if e.get("cat") == "Node" and e["name"].endswith("_kernel_time"):
            by[e["args"]["op_name"]] += e["dur"] / 1e3
    n = len(runs) + len(feeds)
    return float(np.median(runs)), {k: v / n for k, v in by.items()}


def openvino_profile(path: str, feeds: list[dict], threads: int, rounds: int,
                     hint: str) -> tuple[float, dict[str, float]]:
    from superfusion.runtime.backends import read_openvino_model

    core, model, _ = read_openvino_model(path)  # with the pooling rewrite the engine uses
    cm = core.compile_model(model, "CPU", {"INFERENCE_NUM_THREADS": threads, "PERFORMANCE_HINT": "LATENCY",
                                           "NUM_STREAMS": 1, "PERF_COUNT": True, "INFERENCE_PRECISION_HINT": hint})
    req = cm.create_infer_request()
    for f in feeds:
        req.infer(f)
    by: collections.Counter = collections.Counter()
    walls = []
    for _ in range(rounds):
        for f in feeds:
            t = time.perf_counter()
            req.infer(f)
            walls.append((time.perf_counter() - t) * 1e3)
            for p in req.profiling_info:
                by[p.node_type] += p.real_time.total_seconds() * 1e3
    return float(np.median(walls)), {k: v / len(walls) for k, v in by.items()}


def table(name: str, r: dict, top: int = 10) -> str:
    t1, t2 = r["ops_ms"]["1"], r["ops_ms"]["2"]
    total = sum(t1.values())
    lines = [f"{name}: {r['median_ms']['1']:.1f} ms at 1 thread, {r['median_ms']['2']:.1f} ms at 2 "
             f"(x{r['speedup']:.2f})", "", "| operator | 1 thread ms | 2 threads ms | speed-up | share of 1-thread time |",
             "|---|---:|---:|---:|---:|"]
    for k in sorted(t1, key=lambda k: -t1[k])[:top]:
        two = t2.get(k, float("nan"))
        lines.append(f"| {k} | {t1[k]:.1f} | {two:.1f} | x{t1[k] / two:.2f} | {100 * t1[k] / total:.0f} % |")
    return "\n".join(lines)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--model", required=True, help="the fp32 export")
    ap.add_argument("--int8-model", default=None, help="the int8 export of the same network")
    ap.add_argument("--dataroot", required=True)
    ap.add_argument("--frames", type=int, default=4)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--json", default="bench/results/threads.json")
    args = ap.parse_args()
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime.engine import Engine

    eng = Engine(args.model, threads=1)
    reader = NuScenesReader(args.dataroot)
    feeds = [eng.prepare(reader.frame(t, sweeps=eng.sweeps, skip_missing_sweeps=True))
             for t in reader.sample_tokens()[:args.frames]]
    runs = [("onnxruntime fp32", lambda th: ort_profile(args.model, feeds, th, args.rounds))]
    if args.int8_model:
        runs.append(("onnxruntime int8", lambda th: ort_profile(args.int8_model, feeds, th, args.rounds)))
    try:
        import openvino  # noqa: F401

        runs.append(("OpenVINO bf16", lambda th: openvino_profile(args.model, feeds, th, args.rounds, "bf16")))
        if args.int8_model:
            runs.append(("OpenVINO int8", lambda th: openvino_profile(args.int8_model, feeds, th, args.rounds, "f32")))
    except ImportError:
        print("openvino not installed: its rows are skipped", file=sys.stderr)
    out: dict = {"model": args.model, "int8_model": args.int8_model, "frames": len(feeds), "rounds": args.rounds,
                 "loadavg_start": os.getloadavg(), "runs": {}}
    for name, fn in runs:
        res = {th: fn(th) for th in (1, 2)}
        r = {"median_ms": {str(th): res[th][0] for th in res}, "ops_ms": {str(th): res[th][1] for th in res},
             "speedup": res[1][0] / res[2][0]}
        out["runs"][name] = r
        print(table(name, r) + "\n")
    write_results(args.json, out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
