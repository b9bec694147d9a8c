"""Shared, session-scoped test data: a small simulated drive and an exported tiny model."""
import pytest


@pytest.fixture(scope="session", autouse=True)
def backend_cache(tmp_path_factory):
    """``--backend auto`` keeps its choices in a folder of this test session
    (SUPERFUSION_CACHE_DIR, which subprocesses inherit), not in the user's cache, so that no
    test reads a choice that an earlier session or the user's own runs measured."""
    folder = tmp_path_factory.mktemp("backend_cache")
    mp = pytest.MonkeyPatch()
    mp.setenv("SUPERFUSION_CACHE_DIR", str(folder))
    yield folder
    mp.undo()


@pytest.fixture(scope="session")
def sim_small(tmp_path_factory):
    """1 scene x 6 key frames at 480x270, 2 sweeps per key frame (nuScenes format)."""
    from superfusion.datasets.sim.simulate import simulate

    root = tmp_path_factory.mktemp("sim_small")
    simulate(root, "v1.0-mini", n_scenes=1, n_samples=6, seed=5, sweeps_per_sample=2, progress=False,
             image_size=(480, 270))
    return root


@pytest.fixture(scope="session")
def tiny_onnx(tmp_path_factory):
    """(torch model, path) of the `tiny` preset with seeded random weights, exported."""
    import torch

    from superfusion.export.model import build_model
    from superfusion.export.onnx_export import export_onnx
    from superfusion.runtime.config import preset

    torch.manual_seed(0)
    model = build_model(preset("tiny")).eval()
    path = tmp_path_factory.mktemp("tiny_onnx") / "tiny.onnx"
    export_onnx(model, path, metadata={"superfusion.training_data": "none (random weights)"})
    return model, path


@pytest.fixture(scope="session")
def onnx_model():
    """Makes a hand-built test graph into a model that names its opset (the exporter's) and the
    lowest IR version for it: onnx's own defaults follow the newest onnx release (onnx 1.24:
    opset 29), which an onnxruntime of the same day may not load yet."""
    from onnx import helper

    from superfusion.export.onnx_export import OPSET

    opsets = [helper.make_opsetid("", OPSET)]
    return lambda graph: helper.make_model(graph, opset_imports=opsets,
                                           ir_version=helper.find_min_ir_version_for(opsets))


@pytest.fixture(scope="session")
def ort_max_opset():
    """The newest default-domain opset the installed onnxruntime loads, found by loading a
    one-node model at each opset in turn (onnxruntime has no API that says it)."""
    import onnxruntime as ort
    from onnx import TensorProto, helper

    g = helper.make_graph([helper.make_node("Identity", ["x"], ["y"])], "probe",
                          [helper.make_tensor_value_info("x", TensorProto.FLOAT, [1])],
                          [helper.make_tensor_value_info("y", TensorProto.FLOAT, [1])])
    best = None
    for opset in range(7, 64):
        ids = [helper.make_opsetid("", opset)]
        m = helper.make_model(g, opset_imports=ids, ir_version=helper.find_min_ir_version_for(ids, True))
        try:
            ort.InferenceSession(m.SerializeToString(), providers=["CPUExecutionProvider"])
        except Exception:  # noqa: BLE001 - the first opset it refuses ends the search
            break
        best = opset
    assert best is not None, "onnxruntime loads no opset at all"
    return best


@pytest.fixture(params=["compiled", "numpy"])
def index_path(request, monkeypatch):
    """Run a test on both paths of the per-frame index work (runtime.kernels): the compiled
    kernels (numba, which the test install has) and the numpy path they must equal."""
    from superfusion.runtime import kernels

    if request.param == "numpy":
        monkeypatch.setenv(kernels.ENV, "numpy")
    else:
        monkeypatch.delenv(kernels.ENV, raising=False)
        assert kernels.available(), "the test install has numba (the `fast` extra)"
    return request.param


def wait_ready(client, timeout_s: float = 120.0) -> None:
    """Poll ``GET /readyz`` of a TestClient until the model has loaded; fail with its last
    answer if it is not ready within ``timeout_s`` (a load error would otherwise surface
    as a confusing 503 in the test's first request)."""
    import time

    t0 = time.monotonic()
    while True:
        r = client.get("/readyz")
        if r.status_code == 200:
            return
        if time.monotonic() > t0 + timeout_s:
            pytest.fail(f"the service was not ready within {timeout_s:g} s: {r.status_code} {r.text[:500]}")
        time.sleep(0.02)
