"""The engine's backends on the exported tiny model: OpenVINO reads the same .onnx and
gives onnxruntime's outputs (fp32 to 1e-4, bf16 by semantic argmax), every backend is
bit-identical at 1 and 2 threads, ``auto`` picks only an agreeing backend and never
OpenVINO for an int8 model, and a missing openvino says how to install it.

Measured here (tiny, seeded random weights, 4 frames incl. one without points): OpenVINO
fp32 within 2e-8 of onnxruntime, bf16 within 1e-3 with 100 % argmax agreement; both
bit-identical at 1 and 2 threads (the pooling segment sums are one sequential sum per
segment, runtime/backends.py), so the thread test asserts equality for all three."""
import sys
from pathlib import Path

import numpy as np
import pytest
from test_engine import _frame

from superfusion.postprocess.formats import to_submission
from superfusion.runtime.backends import INSTALL_HINT
from superfusion.runtime.engine import AUTO_MIN_AGREEMENT, AUTO_MIN_AGREEMENT_INT8, AUTO_PREFERENCE, Engine
from superfusion.runtime.errors import ModelError
from superfusion.runtime.types import Frame
from superfusion.service.pipeline import MapPipeline

BUNDLED = Path(__file__).resolve().parents[1] / "models" / "superfusion-long.onnx"
HEADS = ("semantic", "embedding", "direction")


@pytest.fixture(scope="module")
def frames(tiny_onnx):
    model, _ = tiny_onnx
    fs = [_frame(model.cfg, seed) for seed in (1, 2, 3)]  # three calibrations
    fs.append(Frame(fs[0].image, np.zeros((0, 5), np.float32), fs[0].calibration, points_frame="ego"))
    return fs


@pytest.fixture(scope="module")
def engines(tiny_onnx):
    """{(backend name, threads): Engine} for ort, openvino-fp32, openvino-bf16 at 1 and 2 threads."""
    _, path = tiny_onnx
    out = {}
    for threads in (1, 2):
        out["ort", threads] = Engine(path, threads=threads)
        for precision in ("fp32", "bf16"):
            out[f"openvino-{precision}", threads] = Engine(path, threads=threads, backend="openvino",
                                                           precision=precision)
    return out


def test_openvino_reads_the_same_file_and_matches_onnxruntime(tiny_onnx, frames, engines):
    model, _ = tiny_onnx
    ref = engines["ort", 1]
    fp32, bf16 = engines["openvino-fp32", 1], engines["openvino-bf16", 1]
    assert fp32.backend == "openvino-fp32" and bf16.backend == "openvino-bf16" and ref.backend == "ort"
    assert fp32.config == bf16.config == model.cfg  # config from the file's metadata, without onnxruntime
    assert fp32.metadata == ref.metadata
    assert fp32._impl.rewrites == 2  # both pooling prefix sums became segment sums
    for f in frames:
        feed = ref.prepare(f)
        a, b, c = ref.run(feed), fp32.run(feed), bf16.run(feed)
        assert set(b) == set(c) == set(a)
        for k in HEADS:
            assert b[k].shape == a[k].shape and b[k].dtype == np.float32
            assert np.abs(b[k] - a[k]).max() <= 1e-4, k
        agree = (c["semantic"].argmax(1) == a["semantic"].argmax(1)).mean()
        assert agree >= 0.98
    # the whole pipeline on the OpenVINO engine: the same vector map as onnxruntime (the
    # confidences, means of the probabilities, agree to ~1e-10)
    pa, pb = MapPipeline(ref).predict(frames[0]), MapPipeline(fp32).predict(frames[0])
    ra, rb = (to_submission([p])["results"][p.token] for p in (pa, pb))
    assert [(e["type"], e["pts"]) for e in ra] == [(e["type"], e["pts"]) for e in rb]
    assert np.allclose([e["confidence_level"] for e in ra], [e["confidence_level"] for e in rb], atol=1e-6)
    out, timings = fp32.infer(frames[1])
    H, W = fp32.config.bev_shape
    assert out["semantic"].shape == (4, H, W) and set(timings) == {"preprocess", "inference"}


@pytest.mark.parametrize("name", ["ort", "openvino-fp32", "openvino-bf16"])
def test_each_backend_is_identical_at_1_and_2_threads(name, frames, engines):
    e1, e2 = engines[name, 1], engines[name, 2]
    for f in frames:
        feed = e1.prepare(f)
        a, b = e1.run(feed), e2.run(feed)
        assert all(np.array_equal(a[k], b[k]) for k in a), name
        again = e2.run(feed)  # and run to run
        assert all(np.array_equal(b[k], again[k]) for k in b)


def test_auto_takes_the_preferred_backend_that_agrees_and_always_the_same(tiny_onnx, frames):
    _, path = tiny_onnx
    eng = Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2)
    trial = eng.auto_trial
    assert trial is not None
    # OpenVINO's bf16 is a candidate where the CPU has bf16 units (AMX / AVX512-BF16); elsewhere
    # it would run as fp32 and the trial says it skipped it
    if "openvino-bf16" in trial["skipped"]:
        assert trial["skipped"]["openvino-bf16"] == "this CPU runs it as fp32"
        assert set(trial["candidates"]) == {"ort", "openvino-fp32"}
    else:
        assert set(trial["candidates"]) == {"ort", "openvino-fp32", "openvino-bf16"}
    assert trial["chosen"] == eng.backend and trial["frames"] == 2 and not trial["synthetic_frames"]
    ok = [n for n, c in trial["candidates"].items() if c["argmax_agreement"] >= AUTO_MIN_AGREEMENT]
    assert eng.backend == min(ok, key=AUTO_PREFERENCE.index)  # by the rule, not by the timings
    again = Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2)
    assert again.backend == eng.backend  # the same choice on every load (resumed batch runs)
    out, _ = eng.infer(frames[0])
    assert out["semantic"].shape[0] == 4
    synthetic = Engine(path, backend="auto", auto_trial_rounds=2)  # no frames given: seeded synthetic ones
    assert synthetic.auto_trial is not None and synthetic.auto_trial["synthetic_frames"]
    assert not synthetic.frustums._store  # the synthetic rigs are not kept in the cache


def test_auto_runs_an_int8_model_on_openvino_int8_when_it_agrees(sim_small):
    from superfusion.datasets.nuscenes import NuScenesReader

    reader = NuScenesReader(sim_small, "v1.0-mini")
    real = [reader.frame(t, sweeps=2) for t in reader.sample_tokens()[:2]]
    eng = Engine(BUNDLED, backend="auto", auto_frames=real, auto_trial_rounds=2)
    trial = eng.auto_trial
    assert trial is not None and trial["min_agreement"] == AUTO_MIN_AGREEMENT_INT8
    assert set(trial["candidates"]) == {"ort", "openvino-int8"}  # the QDQ nodes run as OpenVINO int8
    agree = trial["candidates"]["openvino-int8"]["argmax_agreement"]
    assert agree > 0.97
    assert eng.backend == ("openvino-int8" if agree >= AUTO_MIN_AGREEMENT_INT8 else "ort")


def test_missing_openvino_names_the_backend_and_the_extra(tiny_onnx, monkeypatch):
    _, path = tiny_onnx
    monkeypatch.setitem(sys.modules, "openvino", None)  # `import openvino` raises ImportError
    with pytest.raises(ModelError, match=r"backend='openvino'.*pip install superfusion\[openvino\]"):
        Engine(path, backend="openvino")
    eng = Engine(path, backend="auto")  # auto falls back to onnxruntime and says why
    assert eng.backend == "ort" and eng.auto_trial is not None
    assert INSTALL_HINT in eng.auto_trial["skipped"]["openvino"]


def test_bad_backend_and_precision_are_named(tiny_onnx):
    _, path = tiny_onnx
    with pytest.raises(ModelError, match=r"backend: expected one of ort, openvino, auto, got 'tensorrt'"):
        Engine(path, backend="tensorrt")
    with pytest.raises(ModelError, match=r"precision: expected None, 'fp32' or 'bf16', got 'int4'"):
        Engine(path, backend="openvino", precision="int4")
    with pytest.raises(ModelError, match="ort backend runs fp32 only"):
        Engine(path, precision="bf16")
    with pytest.raises(ModelError, match="auto' chooses the precision"):
        Engine(path, backend="auto", precision="fp32")
    with pytest.raises(ModelError, match="no such file"):
        Engine(path.with_name("missing.onnx"), backend="openvino")


def test_predict_runs_on_the_backend_asked_for(tiny_onnx, sim_small, tmp_path):
    """``superfusion predict --backend openvino`` maps the frames as the onnxruntime run does."""
    import json

    from superfusion.cli.main import main

    _, path = tiny_onnx
    runs = {}
    for backend in ("ort", "openvino"):
        out = tmp_path / backend
        assert main(["predict", "--dataroot", str(sim_small), "--model", str(path), "--out", str(out),
                     "--limit", "2", "--backend", backend]) == 0
        runs[backend] = {p.name: json.loads(p.read_text()) for p in sorted((out / "samples").glob("*.json"))}
    assert len(runs["ort"]) == 2 and runs["ort"].keys() == runs["openvino"].keys()
    for name, a in runs["ort"].items():
        b = runs["openvino"][name]
        assert [(e["type"], e["pts"]) for e in a["results"]] == [(e["type"], e["pts"]) for e in b["results"]]
        assert np.allclose([e["confidence_level"] for e in a["results"]],
                           [e["confidence_level"] for e in b["results"]], atol=1e-6)
