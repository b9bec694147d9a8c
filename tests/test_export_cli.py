"""`superfusion export` on a tiny checkpoint saved the way training saves one: the ONNX
file rebuilds the config and carries provenance, the command prints (and enforces) the
parity line over toy and simulated frames, and int8 writes its report."""
import json

import pytest
import torch

from superfusion.cli.main import main
from superfusion.evaluation.quantized import split_tokens
from superfusion.export.metadata import KEYS, export_metadata, git_commit, read_metadata, training_data
from superfusion.export.model import build_model
from superfusion.export.parity import envelope_line, parity_line, parity_ok
from superfusion.export.train import save_atomic
from superfusion.runtime.config import ModelConfig, preset
from superfusion.runtime.engine import Engine


@pytest.fixture(scope="module")
def exported(tmp_path_factory, sim_small):
    """Run the CLI once: tiny checkpoint -> fp32 + int8 ONNX, report JSON, stdout."""
    tmp = tmp_path_factory.mktemp("export_cli")
    torch.manual_seed(3)
    cfg = preset("tiny")
    cfg.extra = {"dataroot": "data/sim", "version": "v1.0-mini", "train_samples": 12, "val_samples": 4}
    model = build_model(cfg).eval()
    ck = {"model": model.state_dict(), "config": cfg.to_json(), "epoch": 2, "step": 6, "step_in_epoch": 0,
          "best": 0.12, "train_config": {"epochs": 2, "batch_size": 2, "lr": 0.1, "seed": 0, "workers": 0}}
    save_atomic(ck, tmp / "best.pt")
    out = tmp / "m.onnx"
    import contextlib
    import io

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        rc = main(["export", "--checkpoint", str(tmp / "best.pt"), "--out", str(out), "--quantize", "int8",
                   "--calib-dataroot", str(sim_small), "--calib-frames", "3", "--eval-frames", "3",
                   "--sim-parity-frames", "2", "--report", str(tmp / "report.json")])
    return {"rc": rc, "stdout": buf.getvalue(), "out": out, "cfg": cfg, "model": model,
            "report": json.loads((tmp / "report.json").read_text())}


def test_export_cli_exits_0_and_prints_the_parity_line(exported):
    assert exported["rc"] == 0, exported["stdout"]
    text = exported["stdout"]
    assert "parity torch vs onnxruntime (6 frames, threads 1,2)" in text  # 4 toy + 2 simulated
    assert "bit-identical repeats: yes" in text and "parity: PASS" in text
    for name in ("semantic", "embedding", "direction", "depth"):
        assert f"{name} " in text.split("max abs err")[1]
    par = exported["report"]["parity"]
    assert par["pass"] and max(par["max_abs_err"].values()) <= 1e-4 and par["argmax_agreement"] >= 0.999
    assert sum(n.startswith("sim-") for n in par["frames"]) == 2


def test_a_model_past_the_plain_bound_is_judged_against_torchs_own_noise(exported, tmp_path):
    """Past the plain bound (here an impossible --tol), the export measures torch against
    itself and judges by that envelope; within it (the fixture's run) there is none."""
    from superfusion.jobs.export import export_model

    assert exported["report"]["parity"]["torch_envelope"] is None
    rep = export_model(tmp_path / "m.onnx", checkpoint=str(exported["out"].parent / "best.pt"), threads=2,
                       tol=1e-30, log=lambda *a: None)["parity"]
    env = rep["torch_envelope"]
    assert env is not None and env["kernels"] == ["onednn", "native"] and set(env["max_abs_err"]) == set(rep["max_abs_err"])
    assert rep["pass"] == parity_ok(rep, 1e-30, env)


def test_export_cli_fp16_weights_without_a_dataset(exported, tmp_path, capsys):
    out = tmp_path / "m.onnx"
    rc = main(["export", "--checkpoint", str(exported["out"].parent / "best.pt"), "--out", str(out),
               "--quantize", "fp16-weights", "--no-parity", "--report", str(tmp_path / "r.json")])
    assert rc == 0
    text = capsys.readouterr().out
    assert "fp16 weights -> " in text and "float32 arithmetic" in text
    rep = json.loads((tmp_path / "r.json").read_text())["fp16_weights"]
    assert rep["path"].endswith("m.fp16w.onnx") and rep["fp16_bytes"] < rep["fp32_bytes"]
    assert Engine(rep["path"], threads=1).config == exported["cfg"]


def test_exported_metadata_rebuilds_config_and_records_provenance(exported):
    meta = read_metadata(exported["out"])
    assert ModelConfig.from_metadata(meta) == exported["cfg"]
    assert set(KEYS) <= set(meta)
    assert meta["superfusion.version"] == "0.1.0"
    commit = meta["superfusion.git_commit"]
    assert commit == "unknown" or len(commit.split("-")[0]) == 40
    td = json.loads(meta["superfusion.training_data"])
    assert td["epoch"] == 2 and td["step"] == 6 and td["train_config"]["epochs"] == 2
    assert td["checkpoint"].endswith("best.pt")
    assert td["dataroot"] == "data/sim" and td["train_samples"] == 12
    assert meta["superfusion.exported_at"].endswith("+00:00")
    assert not exported["out"].with_name("m.onnx.data").exists()  # one self-contained file
    eng = Engine(exported["out"])  # the torch-free runtime accepts it as is
    assert eng.config == exported["cfg"]


def test_export_cli_int8_report(exported):
    text, rep = exported["stdout"], exported["report"]["int8"]
    assert "int8 vs fp32 on 3 held-out frames" in text and "| change (points) |" in text
    assert "speedup x" in text
    assert rep["calibration_frames"] == 3 and rep["frames"] == 3
    assert set(rep["iou_delta"]["mean"]) == {"0-30", "30-60", "60-90", "all"}
    assert rep["median_ms_fp32"] > 0 and rep["median_ms_int8"] > 0
    int8 = Engine(rep["path"])
    assert int8.config == exported["cfg"] and "superfusion.quantization" in int8.metadata
    assert int8.metadata["superfusion.git_commit"] == read_metadata(exported["out"])["superfusion.git_commit"]


def test_export_cli_refuses_bad_requests(tmp_path, capsys):
    assert main(["export", "--preset", "tiny", "--out", str(tmp_path / "a.onnx")]) == 1
    assert "--random-init" in capsys.readouterr().err
    assert main(["export", "--preset", "tiny", "--random-init", "--out", str(tmp_path / "a.onnx"),
                 "--quantize", "int8"]) == 1
    assert "--calib-dataroot" in capsys.readouterr().err
    assert main(["export", "--checkpoint", str(tmp_path / "none.pt"), "--out", str(tmp_path / "a.onnx")]) == 1
    assert "checkpoint not found" in capsys.readouterr().err
    assert not (tmp_path / "a.onnx").exists()


def test_parity_verdict_and_line():
    good = {"max_abs_err": {"semantic": 3e-7, "embedding": 1e-6}, "bit_identical": True, "argmax_agreement": 1.0}
    assert parity_ok(good, 1e-4)
    assert not parity_ok({**good, "bit_identical": False}, 1e-4)
    assert not parity_ok({**good, "argmax_agreement": 0.998}, 1e-4)
    assert not parity_ok({**good, "max_abs_err": {"semantic": 2e-4}}, 1e-4)
    line = parity_line(good, (1, 2), 5)
    assert "semantic 3.00e-07" in line and "100.000 %" in line and "threads 1,2" in line
    # against torch's own noise (1 vs 2 threads): the bounds widen to it, never tighten
    env = {"max_abs_err": {"semantic": 0.3, "embedding": 0.2}, "argmax_agreement": 0.984, "threads": [1, 2]}
    assert parity_ok(good, 1e-4, env)
    moved = {**good, "max_abs_err": {"semantic": 0.45, "embedding": 0.1}, "argmax_agreement": 0.978}
    assert parity_ok(moved, 1e-4, env) and not parity_ok(moved, 1e-4)
    assert not parity_ok({**moved, "argmax_agreement": 0.97}, 1e-4, env)  # more than 1 point below torch's own
    assert not parity_ok({**moved, "max_abs_err": {"semantic": 0.61}}, 1e-4, env)  # beyond twice torch's own
    assert not parity_ok({**moved, "bit_identical": False}, 1e-4, env)
    assert "threads 1 vs 2" in envelope_line(env) and "98.400 %" in envelope_line(env)



def test_torch_envelope_covers_the_other_kernels_not_only_threads():
    """A network whose output moves only when torch's oneDNN kernels are off (as a near-tied
    max-unpooling window moves under another library's convolutions) widens the envelope by
    that much; thread counts alone would not see it."""
    from superfusion.export.onnx_export import torch_envelope

    class Kernels(torch.nn.Module):
        def forward(self, x):
            jump = 0.0 if torch.backends.mkldnn.enabled else 0.25
            sem = torch.stack([x, x + jump], dim=1)  # the jump flips the argmax of every cell
            return {"semantic": sem, "depth": x * 2}

    env = torch_envelope(Kernels(), [{"x": torch.zeros(1, 4, 4).numpy()}], threads=2)
    assert env["max_abs_err"] == {"semantic": 0.25, "depth": 0.0}
    assert env["argmax_agreement"] == 0.0
    assert "oneDNN kernels on vs off" in envelope_line(env)
    assert torch.backends.mkldnn.enabled  # switched back on

def test_metadata_helpers_without_checkpoint():
    assert training_data(None) == "none (random weights)"
    meta = export_metadata(None, extra={"superfusion.note": 1})
    assert meta["superfusion.note"] == "1" and meta["superfusion.training_data"].startswith("none")
    assert git_commit("/") == "unknown"
    assert split_tokens(list("abcdef"), 4, 10) == (list("abcd"), list("ef"))
    assert split_tokens(list("ab"), 4, 10) == (list("ab"), [])
