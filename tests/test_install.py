"""The lock file holds: every install path takes its exact versions from constraints.txt, and
the lock satisfies the ranges pyproject.toml gives users who install into their own
environment (a fresh `make test` once broke on an unpinned onnx release)."""
import re
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from packaging.version import Version

tomllib = pytest.importorskip("tomllib", reason="tomllib is in the standard library from Python 3.11")

ROOT = Path(__file__).parents[1]


def _lock() -> dict[str, Version]:
    pins = {}
    for line in (ROOT / "constraints.txt").read_text().splitlines():
        line = line.split("#")[0].strip()
        if not line:
            continue
        name, eq, version = line.partition("==")
        assert eq and version, f"constraints.txt: {line!r} is not an exact pin (name==version)"
        pins[re.sub(r"[-_.]+", "-", name).lower()] = Version(version)
    return pins


def test_lock_pins_every_dependency_within_its_range():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    reqs = [Requirement(r) for r in project["dependencies"]]
    reqs += [Requirement(r) for extra in project["optional-dependencies"].values() for r in extra]
    pins = _lock()
    for r in reqs:
        if r.marker is not None and not r.marker.evaluate({"extra": ""}):
            continue
        name = re.sub(r"[-_.]+", "-", r.name).lower()
        assert name in pins, f"constraints.txt does not pin {r.name} (pyproject.toml: {r})"
        assert r.specifier.contains(pins[name], prereleases=True), f"constraints.txt {name}=={pins[name]} is outside {r}"
    # the test path's CPU build of torch, and pip and the build backend themselves
    assert pins["torch"] == Version("2.13.0") and "pip" in pins and "setuptools" in pins


def test_every_install_path_uses_the_lock():
    make = (ROOT / "Makefile").read_text()
    assert "LOCK := constraints.txt" in make and make.count("$(PIP_LOCKED)") >= 2
    assert "-c $(LOCK) --build-constraint $(LOCK)" in make
    for script in ("Dockerfile", "scripts/check_serving_install.sh"):
        text = (ROOT / script).read_text()
        installs = [ln for ln in text.splitlines() if re.search(r"pip\"? install", ln) and not ln.lstrip().startswith("#")]
        assert installs, script
        for ln in installs:
            assert "-c constraints.txt" in ln, f"{script}: an install without the lock: {ln.strip()}"


def test_make_passes_pytest_arguments_and_the_demo_venv_has_the_service():
    import shutil
    import subprocess

    if shutil.which("make") is None:
        pytest.skip("needs make")
    # -n: print the commands without running them (nothing is installed or tested here)
    dry = subprocess.run(["make", "-n", "-C", str(ROOT), "test", "PYTEST_ARGS=-x -k some_test"],
                         capture_output=True, text=True, timeout=60)
    assert dry.returncode == 0, dry.stderr
    assert "-m pytest -q -n auto --dist loadfile -x -k some_test" in dry.stdout  # one process per core
    serial = subprocess.run(["make", "-n", "-C", str(ROOT), "test", "PYTEST_WORKERS=0"],
                            capture_output=True, text=True, timeout=60)
    assert "-m pytest -q -n 0 --dist loadfile" in serial.stdout
    make = (ROOT / "Makefile").read_text()
    demo_install = [ln for ln in make.splitlines() if "$(DEMO_VENV)/bin/$(PIP_LOCKED)" in ln]
    assert len(demo_install) == 1 and '-e ".[serve]"' in demo_install[0]  # serve and view run in the demo venv


def test_the_install_checks_python_lines_run():
    """The `python -c` checks of the Dockerfile and scripts/check_serving_install.sh run on
    this tree (a renamed function there would only fail at docker build time)."""
    import subprocess
    import sys

    snippets = []
    for script in ("Dockerfile", "scripts/check_serving_install.sh"):
        snippets += [(script, m) for m in re.findall(r'python"? -c "([^"]+)"', (ROOT / script).read_text())
                     # not the check that must fail (no torch) nor the HEALTHCHECK (it asks a live server)
                     if m != "import torch" and "urlopen" not in m]
    assert len(snippets) >= 3
    for script, code in snippets:
        r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, f"{script}: python -c {code!r}: {r.stderr[-2000:]}"
