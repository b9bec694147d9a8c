"""A command whose optional dependency (an extra of the distribution) is missing says so in
one line on stderr and exits 2: no traceback. The extras are hidden from a subprocess by a
``sitecustomize`` that sets ``sys.modules[name] = None`` (what an uninstalled package looks
like to ``import``)."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from superfusion.cli.main import EXIT_MISSING_EXTRA, MODULE_EXTRAS, main

BUNDLED = Path(__file__).resolve().parents[1] / "models" / "superfusion-long.onnx"

SITECUSTOMIZE = '''import os, sys
for _m in os.environ.get("SUPERFUSION_TEST_HIDE", "").split(","):
    if _m:
        sys.modules[_m] = None
'''


def _run(tmp_path: Path, hide: list[str], *argv: str) -> subprocess.CompletedProcess:
    site = tmp_path / "site"
    site.mkdir(exist_ok=True)
    (site / "sitecustomize.py").write_text(SITECUSTOMIZE)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(site), os.environ.get("PYTHONPATH", "")]),
           "SUPERFUSION_TEST_HIDE": ",".join(hide)}
    return subprocess.run([sys.executable, "-m", "superfusion.cli.main", *argv], env=env, cwd=tmp_path,
                          capture_output=True, text=True, timeout=120)


CASES = [
    # (hidden modules, argv, command as the line names it, missing module, extra)
    (["uvicorn"], ["serve", "--model", str(BUNDLED)], "serve", "uvicorn", "serve"),
    (["fastapi"], ["serve", "--model", "no-such.onnx"], "serve", "fastapi", "serve"),  # before the file check
    (["uvicorn"], ["view", "OUT"], "view", "uvicorn", "serve"),
    (["starlette"], ["view", "pred"], "view", "starlette", "serve"),  # found on import, not by the pre-check
    (["torch"], ["train", "--dataroot", "D", "--out", "R"], "train", "torch", "train"),
    (["torch"], ["export", "--preset", "tiny", "--random-init", "--out", "m.onnx"], "export", "torch", "train"),
    (["onnx"], ["export", "--preset", "tiny", "--random-init", "--out", "m.onnx"], "export", "onnx", "train"),
    (["torch"], ["benchmark", "train"], "benchmark", "torch", "train"),
    (["ray", "ray.data"], ["predict", "--dataroot", "D", "--model", str(BUNDLED), "--out", "O", "--engine", "ray"],
     "predict", "ray", "ray"),
    (["openvino"], ["predict", "--dataroot", "D", "--model", str(BUNDLED), "--out", "O", "--backend", "openvino"],
     "predict", "openvino", "openvino"),
    (["openvino"], ["serve", "--model", str(BUNDLED), "--backend", "openvino-bf16"], "serve", "openvino", "openvino"),
]


@pytest.mark.parametrize("hide,argv,command,module,extra", CASES, ids=[" ".join(c[1][:1] + c[0]) for c in CASES])
def test_missing_extra_is_one_line_and_exit_2(tmp_path, hide, argv, command, module, extra):
    (tmp_path / "pred" / "samples").mkdir(parents=True)  # an (empty) predict output folder for view
    r = _run(tmp_path, hide, *argv)
    assert r.returncode == EXIT_MISSING_EXTRA == 2, r.stderr
    assert "Traceback" not in r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"superfusion {command}: ")
    assert f"the '{extra}' extra (missing module '{module}')" in lines[0]
    assert lines[0].endswith(f"pip install 'superfusion[{extra}]'")
    assert MODULE_EXTRAS[module] == extra
    assert not list(tmp_path.glob("[DROm]*"))  # nothing written


def test_commands_that_have_their_extras_run_as_before(tmp_path):
    r = _run(tmp_path, [], "serve", "--model", "no-such.onnx")  # gets past the check to its own error
    assert r.returncode == 1 and "--model: no such file" in r.stderr
    r = _run(tmp_path, ["torch"], "benchmark", "commands")  # needs no torch: unaffected by its absence
    assert r.returncode == 0 and r.stdout.startswith("superfusion train ")


def test_a_missing_core_module_is_not_called_an_extra(monkeypatch):
    """Only the optional dependencies are reported as extras; any other missing module is a
    broken install or a bug and keeps its traceback."""
    import superfusion.cli.evaluate as evaluate

    def run(args):
        raise ModuleNotFoundError("No module named 'numpy'", name="numpy")

    monkeypatch.setattr(evaluate, "run", run)
    with pytest.raises(ModuleNotFoundError):
        main(["evaluate", "--pred", "p.json", "--dataroot", "d"])
