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
    assert r["auto_choice"] in ("ort", "openvino-fp32", "openvino-bf16")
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
    from superfusion.cli.bench import POOLING_KEY
    from superfusion.export.onnx_export import POOLING_KEY as EXPORT_KEY
    from superfusion.export.onnx_export import export_onnx

    assert POOLING_KEY == EXPORT_KEY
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
