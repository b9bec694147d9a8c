"""``superfusion bench`` on a small simulated drive and the exported tiny model: it times
every stage and the backends side by side and writes the JSON a reader relies on; bad
flags are named with what was expected."""
import json
from pathlib import Path

import pytest

from superfusion.cli.main import main

KEYS = {"median_ms", "p95_ms", "max_abs_err_vs_ort_fp32", "argmax_agreement"}


def test_bench_writes_stage_and_backend_timings(tiny_onnx, sim_small, tmp_path, capsys):
    _, model = tiny_onnx
    out = tmp_path / "res" / "backends.json"
    rc = main(["bench", "--model", str(model), "--dataroot", str(sim_small), "--frames", "2", "--warmup", "1",
               "--backends", "openvino-fp32,openvino-bf16,ort-int8", "--int8-model", str(model),
               "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    # the default is what --backend auto takes for the --int8-model (no openvino-int8 row here)
    assert r["default_backend"] == "ort-int8" and r["frames"] == 2 and r["backends"]["ort-int8"]["default"]
    assert set(r["stages_ms"]) == {"decode", "preprocess", "inference", "vectorize", "serialize"}
    assert all(v > 0 for v in r["stages_ms"].values())
    assert list(r["backends"]) == ["ort", "openvino-fp32", "openvino-bf16", "ort-int8"]  # ort: the reference
    for name, b in r["backends"].items():
        assert KEYS <= set(b), name
        assert b["median_ms"] > 0 and b["p95_ms"] >= b["median_ms"] and b["runs"] == 2
    assert r["backends"]["ort"]["max_abs_err_vs_ort_fp32"] == 0 and r["backends"]["ort"]["argmax_agreement"] == 1
    assert r["backends"]["ort-int8"]["max_abs_err_vs_ort_fp32"] == 0  # (the same file here: plumbing only)
    assert r["backends"]["openvino-fp32"]["max_abs_err_vs_ort_fp32"] <= 1e-4
    assert r["speedup_default_vs_ort_fp32"] > 0 and r["auto_choice_int8"] == "ort-int8"
    # auto's rule: the fastest row that agrees with onnxruntime (a bf16 hint this CPU runs as fp32 is out)
    b = r["backends"]
    agreeing = [n for n in ("ort", "openvino-fp32", "openvino-bf16")
                if b[n]["argmax_agreement"] >= r["auto_min_agreement"]
                and (n == "ort" or b[n]["precision_in_effect"] == b[n]["precision"])]
    assert r["auto_choice"] == min(agreeing, key=lambda n: b[n]["median_ms"])
    assert r["flops_per_frame"]["flops"] > 0 and r["flops_per_frame"]["nodes_without_shapes"] == 0
    assert 0 < r["backends"]["ort"]["fraction_of_peak"] < 1
    assert "GHz" in r["cpu"]["assumption"]
    text = capsys.readouterr().out
    assert "| backend | median ms |" in text and "| decode |" in text and "openvino-bf16" in text
    assert r["preprocess_kernels"].startswith("numba ") and f"preprocessing kernels: {r['preprocess_kernels']}" in text


def test_bench_adds_torch_eager_from_the_checkpoint(tiny_onnx, sim_small, tmp_path, capsys):
    import torch

    model, path = tiny_onnx
    ck = tmp_path / "tiny.pt"
    torch.save({"config": model.cfg.to_json(), "model": model.state_dict()}, ck)
    out = tmp_path / "b.json"
    assert main(["bench", "--model", str(path), "--dataroot", str(sim_small), "--frames", "2", "--warmup", "1",
                 "--backends", "ort,openvino-bf16", "--torch-checkpoint", str(ck), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert list(r["backends"]) == ["ort", "openvino-bf16", "torch-eager"]
    assert r["backends"]["torch-eager"]["max_abs_err_vs_ort_fp32"] <= 1e-4  # the same network, eager
    assert r["default_backend"] in ("ort", "openvino-bf16") and r["speedup_default_vs_torch_eager"] > 0
    assert "vs torch eager" in capsys.readouterr().out


@pytest.mark.parametrize("flags, message", [
    (["--backends", "ort,tensorrt"], "--backends: expected a comma-separated list of ort, openvino-fp32"),
    (["--backends", "openvino-int8"], "--int8-model: expected an int8 .onnx path"),
    (["--frames", "0"], "--frames: expected an integer >= 1, got 0"),
    (["--dataroot", "/nonexistent/data"], "--dataroot: expected a nuScenes-format dataset"),
    (["--model", "/nonexistent/m.onnx"], "--model: no such file"),
])
def test_bench_names_the_bad_flag(flags, message, tiny_onnx, sim_small, capsys):
    _, model = tiny_onnx
    base = {"--model": str(model), "--dataroot": str(sim_small)}
    for k, v in zip(flags[::2], flags[1::2]):
        base[k] = v
    argv = ["bench"] + [x for kv in base.items() for x in kv]
    assert main(argv) == 1
    assert message in capsys.readouterr().err


def test_bench_times_a_compare_model_on_every_backend(tiny_onnx, sim_small, tmp_path, capsys):
    """``--compare-model``: the scatter-add export of the same weights beside the default one,
    on each fp32 / bf16 backend, rows labelled by pooling (by file name when not unique)."""
    from superfusion.export.onnx_export import export_onnx
    model, path = tiny_onnx
    scatter = tmp_path / "tiny-scatter.onnx"
    export_onnx(model, scatter, pooling="scatter-add")
    out = tmp_path / "pooling.json"
    rc = main(["bench", "--model", str(path), "--dataroot", str(sim_small), "--frames", "2", "--warmup", "1",
               "--backends", "ort,openvino-fp32,ort-int8", "--int8-model", str(path),
               "--compare-model", str(scatter), "--compare-model", str(path), "--json", str(out)])
    assert rc == 0
    r = json.loads(out.read_text())
    assert r["compare_models"] == [str(scatter), str(path)]
    assert list(r["backends"]) == ["ort", "openvino-fp32", "ort-int8", "ort[scatter-add]",
                                   "openvino-fp32[scatter-add]", "ort[tiny.onnx]", "openvino-fp32[tiny.onnx]"]
    b = r["backends"]
    for name in ("ort[scatter-add]", "openvino-fp32[scatter-add]"):
        assert b[name]["pooling"] == "scatter-add" and b[name]["model"] == str(scatter)
        assert b[name]["runs"] == 2 and b[name]["max_abs_err_vs_ort_fp32"] <= 1e-4
        assert b[name]["argmax_agreement"] >= 0.999
    assert b["ort"]["pooling"] == b["ort[tiny.onnx]"]["pooling"] == "segment-sum"
    assert b["ort[tiny.onnx]"]["max_abs_err_vs_ort_fp32"] == 0  # the same file: the same bits
    assert r["auto_choice"] in ("ort", "openvino-fp32")  # auto weighs --model's backends only
    text = capsys.readouterr().out
    assert "| ort[scatter-add] |" in text and "| scatter-add |" in text


def test_bench_refuses_a_compare_model_of_another_network(tiny_onnx, sim_small, capsys):
    _, model = tiny_onnx
    other = Path(__file__).resolve().parents[1] / "models" / "superfusion-long.onnx"
    assert main(["bench", "--model", str(model), "--dataroot", str(sim_small), "--frames", "1",
                 "--backends", "ort", "--compare-model", str(other)]) == 1
    assert "--compare-model: expected an export of the same network as --model" in capsys.readouterr().err
    assert main(["bench", "--model", str(model), "--dataroot", str(sim_small), "--compare-model", "/no/m.onnx"]) == 1
    assert "--compare-model: no such file" in capsys.readouterr().err


# ---- a plain install, the peak model, the fp32 baseline (issue 30) ----------------------

@pytest.fixture(scope="module")
def tiny_int8(tiny_onnx, sim_small, tmp_path_factory):
    """The tiny model's int8 (QDQ) export, calibrated on three frames of the small drive."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.export.quantize import engine_feeds, quantize_int8
    from superfusion.runtime.engine import Engine

    _, path = tiny_onnx
    eng = Engine(path, threads=2)
    reader = NuScenesReader(sim_small, "v1.0-mini")
    frames = [reader.frame(t, sweeps=eng.sweeps) for t in reader.sample_tokens()[:3]]
    out = tmp_path_factory.mktemp("bench_int8") / "tiny.int8.onnx"
    quantize_int8(path, out, engine_feeds(eng, frames))
    return out


def _fractions_capped(r: dict) -> None:
    for name, b in r["backends"].items():
        assert 0 < b["fraction_of_peak"] <= 1, name
        assert b["fraction_of_peak"] == min(1.0, b["fraction_of_peak_raw"]), name
        assert b["peak_exceeded"] == (b["fraction_of_peak_raw"] > 1), name


def test_bench_defaults_on_a_plain_install_skip_openvino_with_a_note(tiny_onnx, sim_small, tmp_path, capsys,
                                                                      monkeypatch):
    """Without the openvino and train extras (imports of openvino / torch fail) the default
    backends run: the OpenVINO ones and torch eager are skipped, each named with the extra
    to install, in the printed output (one line per missing extra) and in the JSON."""
    import sys

    _, model = tiny_onnx
    ck = tmp_path / "never-read.pt"
    ck.write_bytes(b"")
    monkeypatch.setitem(sys.modules, "openvino", None)  # `import openvino` raises ImportError
    monkeypatch.setitem(sys.modules, "torch", None)
    out = tmp_path / "plain.json"
    assert main(["bench", "--model", str(model), "--dataroot", str(sim_small), "--frames", "2", "--warmup", "1",
                 "--torch-checkpoint", str(ck), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert list(r["backends"]) == ["ort"] and r["default_backend"] == "ort" and r["openvino"] is None
    assert set(r["skipped_backends"]) == {"openvino-fp32", "openvino-bf16", "torch-eager"}
    for name in ("openvino-fp32", "openvino-bf16"):
        assert "the openvino extra is not installed" in r["skipped_backends"][name]
        assert "pip install 'superfusion[openvino]'" in r["skipped_backends"][name]
    assert "the train extra is not installed" in r["skipped_backends"]["torch-eager"]
    assert r["speedup_default_vs_ort_fp32"] == 1.0 and r["ort_fp32_baseline"] == {"row": "ort", "model": str(model)}
    _fractions_capped(r)
    text = capsys.readouterr().out
    notes = [line for line in text.splitlines() if line.startswith("skipped ")]
    assert notes == ["skipped openvino-fp32, openvino-bf16: the openvino extra is not installed (no openvino "
                     "package; pip install 'superfusion[openvino]')",
                     "skipped torch-eager: the train extra is not installed (no torch package; "
                     "pip install 'superfusion[train]')"]


def test_bench_int8_model_speedup_is_against_fp32_onnxruntime(tiny_onnx, tiny_int8, sim_small, tmp_path, capsys):
    """An int8 --model: the fp32 speed-up is taken against onnxruntime on the fp32 export of the
    same network given by --compare-model, never against onnxruntime on the int8 file; without
    one it is not computed (null, with the reason, in the JSON and the output). The int8 rows
    count their quantised nodes at the int8 peak, and every fraction of peak is <= 1."""
    _, fp32 = tiny_onnx
    out = tmp_path / "int8.json"
    assert main(["bench", "--model", str(tiny_int8), "--dataroot", str(sim_small), "--frames", "2", "--warmup", "1",
                 "--backends", "ort", "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    assert r["reference_quantized"] and r["speedup_default_vs_ort_fp32"] is None and r["ort_fp32_baseline"] is None
    assert r["ort_fp32_baseline_note"].startswith("not computed: --model is an int8 export")
    assert r["backends"]["ort"]["speedup_vs_ort_fp32"] is None and r["speedup_default_vs_reference"] == 1.0
    assert "speedup vs ort fp32 not computed" in capsys.readouterr().out
    _fractions_capped(r)

    out = tmp_path / "int8-vs-fp32.json"
    assert main(["bench", "--model", str(tiny_int8), "--dataroot", str(sim_small), "--frames", "2", "--warmup", "1",
                 "--backends", "ort,openvino-fp32", "--compare-model", str(fp32), "--json", str(out)]) == 0
    r = json.loads(out.read_text())
    b = r["backends"]
    assert r["ort_fp32_baseline"] == {"row": "ort[tiny.onnx]", "model": str(fp32)}
    assert "fp32 export" in r["ort_fp32_baseline_note"] and "not on the int8 --model" in r["ort_fp32_baseline_note"]
    default = b[r["default_backend"]]
    assert r["speedup_default_vs_ort_fp32"] == pytest.approx(b["ort[tiny.onnx]"]["median_ms"] / default["median_ms"])
    assert r["speedup_default_vs_reference"] == pytest.approx(b["ort"]["median_ms"] / default["median_ms"])
    assert b["ort[tiny.onnx]"]["speedup_vs_ort_fp32"] == 1.0
    flops = r["flops_per_frame_by_model"]
    assert flops[str(tiny_int8)]["by_precision"]["int8"] > 0 and flops[str(fp32)]["by_precision"]["int8"] == 0
    assert flops[str(tiny_int8)]["flops"] == flops[str(fp32)]["flops"]  # the same network, the same MACs
    assert b["ort"]["precision"] == "int8" and b["ort"]["flops_by_precision"]["int8"] > 0
    assert b["ort[tiny.onnx]"]["flops_by_precision"]["int8"] == 0
    _fractions_capped(r)
    assert "vs ort fp32 (onnxruntime on the fp32 export" in capsys.readouterr().out


def test_bench_caps_the_fraction_of_peak_and_says_so(tiny_onnx, sim_small, tmp_path, capsys, monkeypatch):
    """A CPU faster than the peak model (here: a model of a 1 MHz core) reads 100 %, never
    more: the uncapped ratio and the flag are in the JSON, the cap is said in the output."""
    from superfusion.jobs import bench as bench_cli

    real = bench_cli.cpu_peak()
    slow = {**real, "ghz": 1e-3, **bench_cli.peak_model(set(), 1e-3)}
    monkeypatch.setattr(bench_cli, "cpu_peak", lambda: slow)
    _, model = tiny_onnx
    out = tmp_path / "capped.json"
    assert main(["bench", "--model", str(model), "--dataroot", str(sim_small), "--frames", "1", "--warmup", "0",
                 "--backends", "ort", "--json", str(out)]) == 0
    b = json.loads(out.read_text())["backends"]["ort"]
    assert b["fraction_of_peak"] == 1.0 and b["fraction_of_peak_raw"] > 1 and b["peak_exceeded"]
    text = capsys.readouterr().out
    assert "(capped; " in text and "% of peak capped at 100 % for ort" in text


def test_peak_model_per_precision():
    """FLOPs per cycle and core by unit: int8 on AVX2 (vpmaddubsw) is 4 x its fp32 FMA peak;
    VNNI and AMX more; no bf16 unit: bf16 runs at the fp32 peak."""
    from superfusion.jobs.bench import peak_model

    avx2 = peak_model({"avx", "avx2", "fma"}, 2.0)["flops_per_cycle_per_core"]
    assert avx2 == {"fp32": 32, "bf16": 32, "int8": 128}
    assert peak_model({"avx2", "fma"}, 2.0)["peak_gflops_per_core"] == {"fp32": 64.0, "bf16": 64.0, "int8": 256.0}
    vnni = peak_model({"avx2", "fma", "avx512f", "avx512bw", "avx512_vnni", "avx512_bf16"}, 1.0)
    assert vnni["flops_per_cycle_per_core"] == {"fp32": 64, "bf16": 128, "int8": 256}
    amx = peak_model({"avx512f", "avx512_vnni", "amx_bf16", "amx_int8"}, 1.0)["flops_per_cycle_per_core"]
    assert amx == {"fp32": 64, "bf16": 1024, "int8": 2048}
    assert peak_model(set(), 1.0)["flops_per_cycle_per_core"] == {"fp32": 8, "bf16": 8, "int8": 32}


def test_peak_fraction_of_the_issue_case_is_below_one():
    """The reported case: the bundled int8 model (11.81 G effective FLOPs, 11.56 G of them in
    int8 nodes) at 93 ms = 127 GFLOP/s on one AVX2 core at 2.45 GHz read 1.62 against the
    fp32 peak (78 GFLOP/s); with its int8 nodes at the int8 peak it is 0.43."""
    from superfusion.jobs.bench import peak_fraction, peak_model

    peaks = peak_model({"avx2", "fma"}, 2.45)["peak_gflops_per_core"]
    f = peak_fraction({"int8": 11.56e9, "float": 0.25e9}, 0.093, peaks, threads=1)
    assert f["effective_gflops"] == pytest.approx(127, abs=0.5)
    assert f["fraction_of_peak"] == pytest.approx(0.43, abs=0.01) and not f["peak_exceeded"]
    assert peaks["fp32"] == pytest.approx(78.4) and 11.81e9 / 0.093 / (peaks["fp32"] * 1e9) > 1.6  # the old figure
    fp32 = peak_fraction({"int8": 0, "float": 11.81e9}, 0.093, peaks, threads=1)
    assert fp32["fraction_of_peak"] == 1.0 and fp32["peak_exceeded"]  # capped, the raw ratio kept
    assert fp32["fraction_of_peak_raw"] == pytest.approx(1.62, abs=0.01)
    # threads beyond the cores add no peak
    assert peak_fraction({"float": 1e9}, 0.1, peaks, threads=8, cores=2)["peak_gflops"] == pytest.approx(2 * 78.4)


def test_graph_flops_counts_what_torchs_flop_counter_counts(tiny_onnx, sim_small):
    """The one FLOP counter (``jobs.bench.graph_flops``: ONNX shape inference on the frame's
    input shapes) gives the same effective FLOPs as torch's ``FlopCounterMode`` running the
    network on the same inputs (the cross-check the removed bench/bench_inference.py made)."""
    import torch
    from torch.utils.flop_counter import FlopCounterMode

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.jobs.bench import graph_flops
    from superfusion.runtime.engine import Engine

    model, path = tiny_onnx
    eng = Engine(path, threads=1)
    reader = NuScenesReader(sim_small, "v1.0-mini")
    feed = eng.prepare(reader.frame(reader.sample_tokens()[0], sweeps=eng.sweeps, skip_missing_sweeps=True,
                                    **eng.frame_options))
    counted = graph_flops(path, feed)
    assert counted is not None and counted["nodes_without_shapes"] == 0
    with torch.no_grad(), FlopCounterMode(display=False) as fc:
        model(**{k: torch.from_numpy(v) for k, v in feed.items()})
    assert counted["flops"] == pytest.approx(fc.get_total_flops(), rel=1e-3)
