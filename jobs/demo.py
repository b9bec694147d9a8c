"""The demo job: simulate a short drive, map it with the bundled model, score it
(``superfusion demo``; its module docstring lists what lands where).
"""
from __future__ import annotations

from pathlib import Path

BUNDLED = "models/superfusion-long.onnx"
#: the simulator version the bundled model was trained on (benchmarks/sim-v2.json): the demo
#: drive is made with it, so the demo shows the model on the data it was built for
BUNDLED_PHYSICS = 2


def bundled_model() -> Path | None:
    """The bundled model file, from the working directory or the source tree; None where
    neither has it."""
    for base in (Path.cwd(), Path(__file__).resolve().parents[1]):
        if (base / BUNDLED).is_file():
            return base / BUNDLED
    return None


def run_demo(out: str | Path, model: str | Path | None = None, scenes: int = 1, samples: int = 12,
             seed: int = 2024, threads: int = 2, physics: int = BUNDLED_PHYSICS, log=print) -> dict:
    """Simulate the drive into ``out``/data (kept when it is there already), write the
    previews and one frame's REST request; with a model (``model``, else the bundled one)
    also map the drive into ``out``/maps (rendered and stitched) and score it into
    ``out``/eval. Returns {"data", "preview", "previews", "request" (``write_request``'s
    result), "model" (None when there is none), "maps" and "eval" (None without a model)}."""
    from superfusion.datasets.preview import write_previews
    from superfusion.datasets.sim.simulate import simulate

    from .request import DEFAULT_SWEEPS, model_sweeps, write_request

    out = Path(out)
    data = out / "data"
    version = "v1.0-mini"
    if not (data / version / "sample.json").is_file():
        log(f"demo: simulating {scenes} scene(s) x {samples} key frames (seed {seed}) -> {data}")
        simulate(data, version, n_scenes=scenes, n_samples=samples, seed=seed, physics=physics)
    else:
        log(f"demo: reusing the simulated drive in {data}")
    previews = write_previews(data, version, out / "preview", max_samples=3)
    found = Path(model) if model else bundled_model()
    if found is not None and not found.is_file():
        found = None
    sweeps = model_sweeps(found) if found is not None else DEFAULT_SWEEPS
    req = write_request(data, out / "request", version=version, sweeps=sweeps)
    result: dict = {"data": data, "preview": out / "preview", "previews": previews, "request": req, "model": found,
                    "maps": None, "eval": None}
    if found is None:
        return result
    from .batch import predict_dataset
    from .evaluate import evaluate_predictions

    maps = out / "maps"
    predict_dataset(data, found, maps, version=version, threads=threads, render=True, stitch=True, log=log)
    evaluate_predictions(maps / "predictions.json", data, version=version, out=out / "eval", log=log)
    return {**result, "maps": maps, "eval": out / "eval"}
