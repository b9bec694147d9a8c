"""The engine's backends on the exported tiny model: OpenVINO reads the same .onnx and
gives onnxruntime's outputs (fp32 to 1e-4, bf16 by semantic argmax), every backend is
bit-identical at 1 and 2 threads, ``auto`` picks the fastest backend that agrees (fake
timings inject the order) and keeps that choice per model and CPU in a cache that a
second load reads instead of measuring, and a missing openvino says how to install it.

Measured here (tiny, seeded random weights, 4 frames incl. one without points): OpenVINO
fp32 within 2e-8 of onnxruntime, bf16 within 1e-3 with 100 % argmax agreement; both
bit-identical at 1 and 2 threads (the pooling segment sums are one sequential sum per
segment, runtime/backends.py), so the thread test asserts equality for all three."""
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from test_engine import _frame

from superfusion.postprocess.formats import to_submission
from superfusion.postprocess.pipeline import MapPipeline
from superfusion.runtime import engine as engine_mod
from superfusion.runtime.engine import (
    AUTO_MIN_AGREEMENT,
    AUTO_MIN_AGREEMENT_INT8,
    AUTO_MIN_TIMED_RUNS,
    CACHE_ENV,
    Engine,
    auto_cache_key,
    auto_cache_name,
    auto_timed_passes,
    backend_cache_dir,
    choose_auto,
    cpu_model,
    describe_auto,
)
from superfusion.runtime.errors import MissingExtraError, ModelError
from superfusion.runtime.registry import BACKENDS
from superfusion.runtime.types import Frame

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


def test_auto_takes_the_fastest_backend_that_agrees(tiny_onnx, frames):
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
    assert not trial["from_cache"] and trial["cache_file"] is None  # (no auto_cache: nothing kept)
    ok = {n: c["median_ms"] for n, c in trial["candidates"].items() if c["argmax_agreement"] >= AUTO_MIN_AGREEMENT}
    assert "ort" in ok and eng.backend in ok
    if len(ok) > 1:  # the fastest of those that agree, by their measured medians
        assert all(m is not None and m > 0 for m in ok.values())
        assert ok[eng.backend] == min(ok.values())
    out, _ = eng.infer(frames[0])
    assert out["semantic"].shape[0] == 4
    synthetic = Engine(path, backend="auto", auto_trial_rounds=2)  # no frames given: seeded synthetic ones
    assert synthetic.auto_trial is not None and synthetic.auto_trial["synthetic_frames"]
    assert not synthetic.frustums._store  # the synthetic rigs are not kept in the cache


def test_loading_and_choosing_are_separate_steps(tiny_onnx, frames, monkeypatch):
    """``choose_backend`` runs the trial on an engine loaded on onnxruntime and returns its
    choice without switching the engine; ``Engine(backend="auto")`` is the two in a row."""
    from superfusion.runtime.engine import choose_backend

    _, path = tiny_onnx
    _fake_clock(monkeypatch, {"ort": 30.0, "openvino-fp32": 20.0, "openvino-bf16": 25.0})
    eng = Engine(path)
    assert eng.backend == "ort" and eng.auto_trial is None
    trial, chosen = choose_backend(eng, frames[:2], rounds=2)
    assert chosen.name == trial["chosen"] == "openvino-fp32" and eng.backend == "ort"
    auto = Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2)
    assert auto.auto_trial is not None and auto.backend == "openvino-fp32"
    assert {k: v for k, v in auto.auto_trial.items() if k not in ("from_cache", "cache_file", "measured_at")} == \
        {k: v for k, v in trial.items() if k != "measured_at"}


def _fake_clock(monkeypatch, ms: dict, disagree=()):
    """The auto trial's clock says ``ms[backend]`` for every run, and the backends in
    ``disagree`` answer with another class in every cell; returns the list of the backends
    run, one name per run."""
    real = engine_mod._timed_run
    runs: list[str] = []

    def fake(backend, feed):
        out, _ = real(backend, feed)
        runs.append(backend.name)
        if backend.name in disagree:
            out = {**out, "semantic": np.roll(out["semantic"], 1, axis=1)}
        return out, ms[backend.name]

    monkeypatch.setattr(engine_mod, "_timed_run", fake)
    return runs


@pytest.mark.parametrize("ms, disagree, chosen", [
    # the fastest that agrees wins, though OpenVINO comes first in AUTO_PREFERENCE
    ({"ort": 10.0, "openvino-fp32": 20.0, "openvino-bf16": 15.0}, (), "ort"),
    ({"ort": 30.0, "openvino-fp32": 20.0, "openvino-bf16": 25.0}, (), "openvino-fp32"),
    # a faster candidate that disagrees loses (and is not timed)
    ({"ort": 30.0, "openvino-fp32": 5.0, "openvino-bf16": 40.0}, ("openvino-fp32",), "ort"),
    ({"ort": 30.0, "openvino-fp32": 20.0, "openvino-bf16": 1.0}, ("openvino-bf16",), "openvino-fp32"),
])
def test_auto_chooses_by_the_measured_medians_among_those_that_agree(tiny_onnx, frames, monkeypatch, ms, disagree,
                                                                     chosen):
    _, path = tiny_onnx
    runs = _fake_clock(monkeypatch, ms, disagree)
    eng = Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=3)
    trial = eng.auto_trial
    assert trial is not None and eng.backend == trial["chosen"] == chosen
    agreeing = [n for n in trial["candidates"] if n not in disagree]
    for name, c in trial["candidates"].items():
        if name in disagree or len(agreeing) == 1:  # (one that agrees: nothing to time)
            assert c["argmax_agreement"] == (0.0 if name in disagree else 1.0) and c["median_ms"] is None
            assert runs.count(name) == 2  # the warm-up pass only (it gives the agreement)
        else:
            # the warm-up pass, then 3 timed passes over the 2 frames (at least AUTO_MIN_TIMED_RUNS runs)
            assert c["median_ms"] == ms[name] and runs.count(name) == 2 + 2 * auto_timed_passes(3, 2) == 2 + 6
    line = describe_auto(trial)
    assert line.startswith(f"backend auto: {chosen} (median {ms[chosen]:.0f} ms) over " if len(agreeing) > 1
                           else f"backend auto: {chosen} over ")
    assert "not cached" in line and cpu_model() in line
    for name in set(disagree) & set(trial["candidates"]):
        assert f"{name} (argmax agreement 0.0 % < 99 %)" in line


def test_auto_times_at_least_a_few_runs_per_candidate():
    assert auto_timed_passes(3, 3) == 2 and auto_timed_passes(3, 1) == AUTO_MIN_TIMED_RUNS == 5
    assert auto_timed_passes(2, 2) == 3 and auto_timed_passes(8, 3) == 7 and auto_timed_passes(1, 10) == 1


def test_choose_auto_rule():
    c = {"ort": {"median_ms": 20.0, "argmax_agreement": 1.0},
         "openvino-fp32": {"median_ms": 20.0, "argmax_agreement": 0.995},
         "openvino-bf16": {"median_ms": 9.0, "argmax_agreement": 0.9}}
    assert choose_auto(c, 0.99) == "openvino-fp32"  # a tie: AUTO_PREFERENCE
    assert choose_auto(c, 0.85) == "openvino-bf16"
    assert choose_auto({**c, "ort": {"median_ms": 19.9, "argmax_agreement": 1.0}}, 0.99) == "ort"
    assert choose_auto({"ort": {"median_ms": None, "argmax_agreement": 1.0}}, 0.99) == "ort"


def test_auto_choice_is_cached_per_model_and_read_back(tiny_onnx, frames, monkeypatch, tmp_path):
    import onnx

    _, path = tiny_onnx
    cache = tmp_path / "cache"
    runs = _fake_clock(monkeypatch, {"ort": 30.0, "openvino-fp32": 20.0, "openvino-bf16": 25.0})
    first = Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2, auto_cache=cache)
    assert first.backend == "openvino-fp32" and first.auto_trial is not None and not first.auto_trial["from_cache"]
    files = sorted(cache.glob("backend-auto-*.json"))
    assert [str(f) for f in files] == [first.auto_trial["cache_file"]]
    assert not list(cache.glob(".*.tmp"))  # written atomically: no temporary left
    n = len(runs)
    t0 = time.perf_counter()
    second = Engine(path, backend="auto", auto_frames=lambda config: pytest.fail("the trial ran again"),
                    auto_cache=cache)
    load_s = time.perf_counter() - t0
    assert len(runs) == n  # not one trial run
    assert load_s < 5, f"a load with the cached choice took {load_s:.1f} s"
    trial = second.auto_trial
    assert trial is not None and trial["from_cache"] and second.backend == "openvino-fp32"
    assert trial["candidates"] == first.auto_trial["candidates"] and trial["cpu"] == cpu_model()
    assert "from the cache " + str(files[0]) in describe_auto(trial)
    feed = first.prepare(frames[0])
    assert all(np.array_equal(a, b) for a, b in zip(first.run(feed).values(), second.run(feed).values()))
    # another model's bytes (one more metadata entry): another key, another file, a new trial
    m = onnx.load(str(path))
    onnx.helper.set_model_props(m, {**{p.key: p.value for p in m.metadata_props}, "superfusion.note": "copy"})
    other = tmp_path / "other.onnx"
    onnx.save(m, str(other))
    third = Engine(other, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2, auto_cache=cache)
    assert len(runs) > n and third.auto_trial is not None and not third.auto_trial["from_cache"]
    assert len(list(cache.glob("backend-auto-*.json"))) == 2
    key = auto_cache_key(first.sha256, 1)
    assert key["model_sha256"] == first.sha256 != third.sha256 and key["cpu"] == cpu_model()
    assert key["onnxruntime"] and key["openvino"]
    names = {auto_cache_name(k) for k in (key, auto_cache_key(third.sha256, 1), auto_cache_key(first.sha256, 2),
                                          {**key, "cpu": "another CPU"}, {**key, "openvino": "0.0"})}
    assert len(names) == 5  # the model's bytes, threads, CPU and runtime versions each change the key
    # no cache (--backend-cache off): the trial runs at every load and nothing is written
    for _ in range(2):
        n = len(runs)
        off = Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2, auto_cache=None)
        assert off.auto_trial is not None and not off.auto_trial["from_cache"] and off.auto_trial["cache_file"] is None
        assert len(runs) - n == 2 * (1 + auto_timed_passes(2, 2)) * len(off.auto_trial["candidates"])
    assert len(list(cache.glob("backend-auto-*.json"))) == 2


def test_a_broken_or_foreign_cache_file_is_ignored_and_measured_again(tiny_onnx, frames, monkeypatch, tmp_path,
                                                                      caplog):
    import json
    import logging

    _, path = tiny_onnx
    runs = _fake_clock(monkeypatch, {"ort": 30.0, "openvino-fp32": 20.0, "openvino-bf16": 25.0})
    first = Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2, auto_cache=tmp_path)
    assert first.auto_trial is not None
    file = Path(first.auto_trial["cache_file"])
    good = file.read_text()
    foreign = json.loads(good)
    foreign["key"]["cpu"] = "another CPU"  # (a file copied from another machine under this name)
    unknown = json.loads(good)
    unknown["trial"]["chosen"] = "tensorrt"
    for bad in ("{not json", json.dumps(foreign), json.dumps(unknown)):
        file.write_text(bad)
        n = len(runs)
        caplog.clear()
        with caplog.at_level(logging.WARNING, logger="superfusion.runtime.engine"):
            eng = Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2, auto_cache=tmp_path)
        assert len(runs) > n and eng.auto_trial is not None and not eng.auto_trial["from_cache"], bad
        warnings = [r for r in caplog.records if r.levelno >= logging.WARNING]
        assert len(warnings) == 1 and str(file) in warnings[0].getMessage() and "measuring again" in \
            warnings[0].getMessage(), bad
        assert json.loads(file.read_text())["trial"]["chosen"] == "openvino-fp32"  # written again, whole
    # a cached choice that cannot be loaded now (openvino gone): one line, measured again
    monkeypatch.setitem(sys.modules, "openvino", None)
    caplog.clear()
    with caplog.at_level(logging.WARNING, logger="superfusion.runtime.engine"):
        eng = Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2, auto_cache=tmp_path)
    assert eng.backend == "ort" and eng.auto_trial is not None and not eng.auto_trial["from_cache"]
    assert len([r for r in caplog.records if r.levelno >= logging.WARNING]) == 1
    # an unwritable cache folder: the choice is made, not kept, and said so
    monkeypatch.delitem(sys.modules, "openvino")
    blocked = tmp_path / "file-not-folder"
    blocked.write_text("")
    eng = Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2, auto_cache=blocked)
    assert eng.backend == "openvino-fp32" and eng.auto_trial is not None and eng.auto_trial["cache_file"] is None
    assert describe_auto(eng.auto_trial).endswith("not cached")


def test_backend_cache_dir_follows_the_flag_the_variable_and_xdg(monkeypatch, tmp_path):
    monkeypatch.delenv(CACHE_ENV, raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "xdg"))
    assert backend_cache_dir() == tmp_path / "xdg" / "superfusion"
    monkeypatch.delenv("XDG_CACHE_HOME")
    assert backend_cache_dir(None) == Path.home() / ".cache" / "superfusion"
    monkeypatch.setenv(CACHE_ENV, str(tmp_path / "env"))
    assert backend_cache_dir(None) == tmp_path / "env"
    assert backend_cache_dir(str(tmp_path / "flag")) == tmp_path / "flag"  # the flag before the variable
    assert backend_cache_dir("off") is None
    monkeypatch.setenv(CACHE_ENV, "off")
    assert backend_cache_dir(None) is None


def test_two_loads_at_once_measure_once(tiny_onnx, frames, monkeypatch, tmp_path):
    """serve / predict workers starting together: one measures, the other reads its choice."""
    from concurrent.futures import ThreadPoolExecutor

    _, path = tiny_onnx
    _fake_clock(monkeypatch, {"ort": 30.0, "openvino-fp32": 20.0, "openvino-bf16": 25.0})
    with ThreadPoolExecutor(2) as ex:
        engs = list(ex.map(lambda _: Engine(path, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2,
                                            auto_cache=tmp_path), range(2)))
    assert sorted(bool((e.auto_trial or {})["from_cache"]) for e in engs) == [False, True]
    assert {e.backend for e in engs} == {"openvino-fp32"}


def test_auto_runs_an_int8_model_on_the_fastest_agreeing_backend(tiny_onnx, sim_small, tmp_path):
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.export.quantize import engine_feeds, quantize_int8

    reader = NuScenesReader(sim_small, "v1.0-mini")
    frames = [reader.frame(t, sweeps=2) for t in reader.sample_tokens()[:3]]
    int8 = tmp_path / "tiny.int8.onnx"
    quantize_int8(tiny_onnx[1], int8, engine_feeds(Engine(tiny_onnx[1], threads=1), frames), activations="uint8")
    eng = Engine(int8, backend="auto", auto_frames=frames[:2], auto_trial_rounds=2)
    trial = eng.auto_trial
    assert trial is not None and trial["min_agreement"] == AUTO_MIN_AGREEMENT_INT8
    assert set(trial["candidates"]) == {"ort", "openvino-int8"}  # the QDQ nodes run as OpenVINO int8
    assert trial["candidates"]["openvino-int8"]["argmax_agreement"] > 0.97
    assert eng.backend == choose_auto(trial["candidates"], AUTO_MIN_AGREEMENT_INT8)


def test_auto_runs_the_bundled_model_on_a_float_backend_that_agrees(sim_small):
    """The bundled model stores its weights in float16 and computes in float32: auto tries
    the float backends against onnxruntime at the float bar, and OpenVINO agrees."""
    from superfusion.datasets.nuscenes import NuScenesReader

    reader = NuScenesReader(sim_small, "v1.0-mini")
    frames = [reader.frame(t, sweeps=2) for t in reader.sample_tokens()[:2]]
    eng = Engine(BUNDLED, backend="auto", auto_frames=frames, auto_trial_rounds=2)
    trial = eng.auto_trial
    assert trial is not None and trial["min_agreement"] == AUTO_MIN_AGREEMENT
    assert {"ort", "openvino-fp32"} <= set(trial["candidates"]) and "openvino-int8" not in trial["candidates"]
    assert trial["candidates"]["openvino-fp32"]["argmax_agreement"] > 0.99
    assert eng.backend == choose_auto(trial["candidates"], AUTO_MIN_AGREEMENT)


def test_missing_openvino_names_the_backend_and_the_extra(tiny_onnx, monkeypatch):
    _, path = tiny_onnx
    monkeypatch.setitem(sys.modules, "openvino", None)  # `import openvino` raises ImportError
    with pytest.raises(MissingExtraError, match=r"backend 'openvino-fp32' needs the 'openvino' extra .*"
                                                r"pip install 'superfusion\[openvino\]'"):
        Engine(path, backend="openvino")
    eng = Engine(path, backend="auto")  # auto falls back to onnxruntime and says why
    assert eng.backend == "ort" and eng.auto_trial is not None
    install = BACKENDS["openvino-fp32"].install_command()
    assert install == "pip install 'superfusion[openvino]'" and install in eng.auto_trial["skipped"]["openvino"]


def test_bad_backend_and_precision_are_named(tiny_onnx):
    _, path = tiny_onnx
    with pytest.raises(ModelError, match=r"backend: expected one of ort, openvino, auto, openvino-fp32, "
                                         r"openvino-bf16, ort-int8, openvino-int8, got 'tensorrt'"):
        Engine(path, backend="tensorrt")
    with pytest.raises(ModelError, match=r"precision: expected None, 'fp32' or 'bf16', got 'int4'"):
        Engine(path, backend="openvino", precision="int4")
    with pytest.raises(ModelError, match="ort backend runs fp32 only; bf16 runs on openvino-bf16"):
        Engine(path, precision="bf16")
    with pytest.raises(ModelError, match="openvino-bf16 backend runs bf16 only"):
        Engine(path, backend="openvino-bf16", precision="fp32")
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


def test_predict_backend_cache_flag(tiny_onnx, sim_small, tmp_path, capsys):
    """``superfusion predict --backend auto --backend-cache DIR``: the first run measures and
    keeps the choice, the second reads it (and says so), ``off`` measures and keeps nothing."""
    from superfusion.cli.main import main

    _, path = tiny_onnx
    cache = tmp_path / "cache"
    lines = []
    for i, flag in enumerate([str(cache), str(cache), "off"]):
        assert main(["predict", "--dataroot", str(sim_small), "--model", str(path), "--out", str(tmp_path / f"o{i}"),
                     "--limit", "1", "--backend", "auto", "--backend-cache", flag]) == 0
        lines.append([m for m in capsys.readouterr().out.splitlines() if m.startswith("predict: inference on")])
    assert [len(x) for x in lines] == [1, 1, 1]
    first, second, off = (x[0] for x in lines)
    file = next(cache.glob("backend-auto-*.json"))
    assert "; backend auto: " in first and f"cached in {file}" in first and "measured on" in first
    assert f"from the cache {file}" in second and second.split(";")[0] == first.split(";")[0]
    assert off.endswith("not cached") and len(list(cache.glob("backend-auto-*.json"))) == 1


def test_predict_with_workers_chooses_once_for_all_of_them(tiny_onnx, sim_small, tmp_path, capsys):
    """``--workers 2 --backend auto``: the choice is made once, in the driver, and every worker
    runs it, so the files are those of a one-process run on the chosen backend."""
    from superfusion.cli.main import main

    _, path = tiny_onnx
    args = ["predict", "--dataroot", str(sim_small), "--model", str(path), "--limit", "3"]
    assert main([*args, "--out", str(tmp_path / "w2"), "--workers", "2", "--backend", "auto",
                 "--backend-cache", "off"]) == 0
    said = [m for m in capsys.readouterr().out.splitlines() if m.startswith("predict: inference on")]
    assert len(said) == 1 and "; backend auto: " in said[0]
    chosen = said[0].split(";")[0].removeprefix("predict: inference on ")
    assert main([*args, "--out", str(tmp_path / "w1"), "--backend", BACKENDS[chosen].cli]) == 0
    assert capsys.readouterr().out.count(f"predict: inference on {chosen}") == 1
    files = [{p.name: p.read_bytes() for p in sorted((tmp_path / w / "samples").glob("*.json"))} for w in ("w2", "w1")]
    assert len(files[0]) == 3 and files[0] == files[1]


def _signal_stack_is_mapped() -> bool:
    """Whether this thread's alternate signal stack (if it has one) lies in mapped memory."""
    import ctypes

    class StackT(ctypes.Structure):
        _fields_ = [("ss_sp", ctypes.c_void_p), ("ss_flags", ctypes.c_int), ("ss_size", ctypes.c_size_t)]

    old = StackT()
    libc = ctypes.CDLL(None, use_errno=True)
    assert libc.sigaltstack(None, ctypes.byref(old)) == 0
    if old.ss_flags & 2 or not old.ss_sp:  # SS_DISABLE: none installed
        return True
    lo, hi = old.ss_sp, old.ss_sp + old.ss_size
    for line in Path("/proc/self/maps").read_text().splitlines():
        a, b = (int(x, 16) for x in line.split()[0].split("-"))
        if a <= lo and hi <= b:
            return True
    return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/maps")
def test_openvino_models_ended_out_of_order_leave_a_live_signal_stack(tiny_onnx):
    """OpenVINO's CPU plugin swaps the thread's alternate signal stack per Core; cores ended
    out of order once left it on freed memory, and the next DataLoader worker's SIGCHLD
    killed the process (SIGSEGV in a later training test)."""
    import gc
    import signal

    from superfusion.runtime.backends import OpenVinoBackend

    _, path = tiny_onnx
    a = OpenVinoBackend(path)
    b = OpenVinoBackend(path)
    del a
    gc.collect()
    del b
    gc.collect()
    assert _signal_stack_is_mapped()
    # a Python handler runs on that stack: it must survive a signal
    got = []
    previous = signal.signal(signal.SIGUSR1, lambda *_: got.append(1))
    try:
        signal.raise_signal(signal.SIGUSR1)
    finally:
        signal.signal(signal.SIGUSR1, previous)
    assert got == [1]
