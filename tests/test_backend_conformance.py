"""The suite every registered backend runs (``runtime.registry.BACKENDS``, each one whose
extra is installed): built through the registry on the exported tiny model (an "-int8"
backend on its int8 QDQ export), it satisfies the ``Backend`` protocol, takes onnxruntime's
inputs and gives its output names, shapes and dtypes, comes within its precision's
tolerance of onnxruntime's fp32 run (``registry.PARITY``), and gives the same bits run to
run and at 1 and 2 threads. A backend whose module is missing fails with the error that
names its extra and the install command.

Measured here (tiny, seeded random weights, 3 toy frames and one without points; 2-core
EPYC without bf16 units, so openvino-bf16 runs fp32): OpenVINO fp32 within 1.5e-8 of
onnxruntime; the int8 export within 1.1e-3 of the fp32 network on both runtimes, argmax
100 %; every backend bit-identical at 1 and 2 threads and run to run."""
import sys

import numpy as np
import pytest
from test_engine import _frame

from superfusion.runtime import registry
from superfusion.runtime.backends import Backend
from superfusion.runtime.engine import AUTO_MIN_AGREEMENT, AUTO_MIN_AGREEMENT_INT8, AUTO_PREFERENCE, Engine
from superfusion.runtime.errors import InputError, MissingExtraError, ModelError
from superfusion.runtime.registry import BACKENDS
from superfusion.runtime.types import Frame

HEADS = ("semantic", "embedding", "direction")
INSTALLED = [n for n in BACKENDS if registry.installed(n)]


@pytest.fixture(scope="module")
def models(tiny_onnx, tmp_path_factory):
    """{"fp32": the tiny export, "int8": its int8 QDQ export calibrated on two toy frames},
    and the feeds of four toy frames (three calibrations, one frame without points)."""
    from superfusion.export.quantize import engine_feeds, quantize_int8

    model, path = tiny_onnx
    eng = Engine(path)
    frames = [_frame(model.cfg, seed) for seed in (1, 2, 3)]
    frames.append(Frame(frames[0].image, np.zeros((0, 5), np.float32), frames[0].calibration, points_frame="ego"))
    feeds = engine_feeds(eng, frames)
    int8 = tmp_path_factory.mktemp("conformance") / "tiny.int8.onnx"
    quantize_int8(path, int8, feeds[:2])
    return {"fp32": path, "int8": int8, "feeds": feeds}


@pytest.fixture(scope="module")
def reference(models):
    """onnxruntime on the fp32 file (the network) and on the int8 file."""
    return {kind: registry.create(registry.reference().name, models[kind], 1) for kind in ("fp32", "int8")}


@pytest.fixture(scope="module", params=INSTALLED)
def built(request, models):
    """(spec, the backend at 1 thread, the backend at 2 threads) on the file its precision runs."""
    spec = BACKENDS[request.param]
    path = models["int8" if spec.quantized else "fp32"]
    return spec, registry.create(spec.name, path, 1), registry.create(spec.name, path, 2)


def test_registry_is_consistent():
    assert list(BACKENDS) == ["ort", "openvino-fp32", "openvino-bf16", "ort-int8", "openvino-int8"]
    assert [n for n, s in BACKENDS.items() if s.reference] == ["ort"]
    for name, s in BACKENDS.items():
        assert s.name == name and s.precision in registry.PRECISIONS and s.cli in registry.cli_choices("predict")
        assert s.min_agreement == registry.MIN_AGREEMENT[s.precision] and s.parity is registry.PARITY[s.precision]
        assert (s.extra is None) == (s.install_command() is None)
    assert AUTO_PREFERENCE == registry.auto_preference() == ("openvino-int8", "openvino-bf16", "openvino-fp32", "ort")
    assert (AUTO_MIN_AGREEMENT, AUTO_MIN_AGREEMENT_INT8) == (0.99, 0.98)
    assert [s.name for s in registry.auto_candidates(quantized=False)] == ["openvino-fp32", "openvino-bf16"]
    assert [s.name for s in registry.auto_candidates(quantized=True)] == ["openvino-int8"]
    assert registry.cli_choices("predict") == registry.cli_choices("serve") == ("auto", "ort", "openvino",
                                                                               "openvino-bf16")
    assert registry.cli_choices("bench") == tuple(BACKENDS)
    assert [registry.from_cli(c) for c in registry.cli_choices("serve")] == ["auto", "ort", "openvino-fp32",
                                                                            "openvino-bf16"]
    with pytest.raises(InputError, match="kind: expected one of predict, serve, bench, got 'train'"):
        registry.cli_choices("train")
    with pytest.raises(InputError, match="backend: expected one of ort, openvino-fp32, .*, got 'tensorrt'"):
        registry.get("tensorrt")


def test_the_command_line_offers_the_registry_choices():
    import argparse

    from superfusion.cli.main import build_parser

    sub = next(a for a in build_parser()._actions if isinstance(a, argparse._SubParsersAction))
    for kind in ("predict", "serve"):
        backend = next(a for a in sub.choices[kind]._actions if a.dest == "backend")
        assert tuple(backend.choices) == registry.cli_choices(kind) and backend.default == "auto", kind


def test_satisfies_the_protocol_and_matches_the_reference_interface(built, reference):
    spec, b1, b2 = built
    ref = reference["int8" if spec.quantized else "fp32"]
    for b in (b1, b2):
        assert isinstance(b, Backend)
        assert b.name in BACKENDS and BACKENDS[b.name].module == spec.module
        assert b.precision_in_effect in registry.PRECISIONS
        assert sorted(b.input_names) == sorted(ref.input_names)
        assert b.output_names == ref.output_names and set(HEADS) <= set(b.output_names)
        assert b.metadata == ref.metadata  # (where the model's configuration lives)


def test_parity_with_onnxruntime_within_the_precision_tolerance(built, reference, models):
    spec, b, _ = built
    tol = spec.parity
    for feed in models["feeds"]:
        out = b.run(feed)
        # against the fp32 network, and (an int8 file) against onnxruntime on the same file
        for ref in {id(r): r for r in (reference["fp32"], reference["int8" if spec.quantized else "fp32"])}.values():
            want = ref.run(feed)
            for k in want:
                assert out[k].shape == want[k].shape and out[k].dtype == np.float32, (spec.name, k)
            for k in HEADS:
                if tol.max_abs is not None:
                    assert np.abs(out[k] - want[k]).max() <= tol.max_abs, (spec.name, k)
            agree = float((out["semantic"].argmax(1) == want["semantic"].argmax(1)).mean())
            assert agree >= tol.argmax, (spec.name, agree)


def test_same_bits_run_to_run_and_at_1_and_2_threads(built, models):
    spec, b1, b2 = built
    for feed in models["feeds"]:
        a, b, again = b1.run(feed), b2.run(feed), b2.run(feed)
        assert all(np.array_equal(a[k], b[k]) for k in a), spec.name
        assert all(np.array_equal(b[k], again[k]) for k in b), spec.name


@pytest.mark.parametrize("name", [n for n, s in BACKENDS.items() if s.extra is not None])
def test_a_missing_extra_is_named_with_its_install_command(name, tiny_onnx, monkeypatch):
    _, path = tiny_onnx
    spec = BACKENDS[name]
    monkeypatch.setitem(sys.modules, spec.module, None)  # `import <module>` raises ImportError
    install = f"pip install 'superfusion[{spec.extra}]'"
    assert spec.install_command() == install
    assert registry.missing(name) == f"the {spec.extra} extra is not installed (no {spec.module} package; {install})"
    assert not registry.installed(name)
    for build in (lambda: registry.require(name), lambda: registry.create(name, path, 1),
                  lambda: Engine(path, backend=name)):
        with pytest.raises(MissingExtraError) as e:
            build()
        assert e.value.extra == spec.extra and e.value.module == spec.module
        assert str(e.value) == f"backend {name!r} needs the '{spec.extra}' extra (missing module " \
                               f"'{spec.module}'): {install}"


def test_the_reference_missing_is_a_broken_install(tiny_onnx, monkeypatch):
    _, path = tiny_onnx
    monkeypatch.setitem(sys.modules, "onnxruntime", None)
    with pytest.raises(ModelError, match="backend 'ort': the onnxruntime package is not installed .*reinstall"):
        registry.create("ort", path, 1)


def test_create_names_an_option_no_backend_takes(tiny_onnx):
    _, path = tiny_onnx
    with pytest.raises(InputError, match="options: expected some of graph_optimization, loaded, optimized_cache, "
                                         "providers, got precision"):
        registry.create("ort", path, 1, precision="bf16")
