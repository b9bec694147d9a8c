"""`superfusion predict --engine ray`: a Ray Data actor pool writes the local engine's files
byte for byte, resumes like it, reports a missing Ray or a misplaced --address, and leaves
no Ray process behind (also after a failed worker or a Ctrl-C)."""
import os
import shutil
import sys
import time
from pathlib import Path

import pytest

from superfusion.cli.main import main

# Ray Data's own DataContext warns about its deprecated settings each time it is copied
pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning:ray.data.context")

MODEL = Path(__file__).resolve().parents[1] / "models" / "superfusion-long.onnx"
LIMIT = 5  # samples of sim_small's one scene


def _args(sim, out, *extra, model=MODEL):
    return ["predict", "--dataroot", str(sim), "--model", str(model), "--out", str(out), "--limit", str(LIMIT),
            *extra]


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of a process, None when it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return fields[0], int(fields[1])


def _is_ray(pid: int) -> bool:
    """Ray's core binaries (raylet, gcs_server), its Python services, or a worker (which
    names itself ray::...)."""
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
    except OSError:
        return False
    return cmd.startswith("ray::") or "site-packages/ray/" in cmd


def _ray_descendants() -> set[int]:
    """The Ray processes below this one (the local Ray a run started, and its workers)."""
    parents: dict[int, list[int]] = {}
    for d in Path("/proc").iterdir():
        st = _stat(int(d.name)) if d.name.isdigit() else None
        if st is not None:
            parents.setdefault(st[1], []).append(int(d.name))
    found, todo = set(), [os.getpid()]
    while todo:
        for kid in parents.get(todo.pop(), []):
            found.add(kid)
            todo.append(kid)
    return {p for p in found if _is_ray(p)}


def _watch(monkeypatch, name: str, seen: set[int]) -> list:
    """Note the Ray processes alive when the driver calls ``cli.batch.<name>`` (mid-run);
    returns the list of the first arguments of those calls (the sample token)."""
    import superfusion.cli.batch as batch

    fn = getattr(batch, name)
    calls = []

    def spy(*a, **k):
        seen.update(_ray_descendants())
        calls.append(a[0])
        return fn(*a, **k)

    monkeypatch.setattr(batch, name, spy)
    return calls


def _assert_no_ray_left(seen: set[int]) -> None:
    """Ray is shut down: not initialised here, every Ray process seen during the run has
    exited (a zombie counts as exited), and no Ray process is left below this one."""
    import ray

    assert not ray.is_initialized()
    assert seen, "saw no Ray process during the run"
    # workers that loaded OpenVINO take longer to exit on a loaded machine
    t0 = time.time()
    while True:
        alive = {p for p in seen | _ray_descendants() if (_stat(p) or ("Z", 0))[0] != "Z"}
        if not alive or time.time() > t0 + 60:
            break
        time.sleep(0.2)
    names = {p: open(f"/proc/{p}/cmdline", "rb").read()[:120] for p in alive if os.path.exists(f"/proc/{p}")}
    assert not alive, names
    print(f"Ray processes gone {time.time() - t0:.1f} s after the run")


@pytest.fixture(scope="module")
def local_out(sim_small, tmp_path_factory):
    """The local engine's files (one process) for the first LIMIT samples of sim_small."""
    out = tmp_path_factory.mktemp("local") / "out"
    assert main(_args(sim_small, out)) == 0
    return out


def test_ray_engine_writes_the_local_engines_files(sim_small, local_out, tmp_path, capsys, monkeypatch):
    seen: set[int] = set()
    _watch(monkeypatch, "_collect", seen)
    out = tmp_path / "ray"
    assert main(_args(sim_small, out, "--engine", "ray", "--workers", "2")) == 0
    assert "--engine ray: 2 actor(s) on a local Ray started for this run" in capsys.readouterr().out
    _assert_no_ray_left(seen)
    local, ray_ = _files(local_out), _files(out)
    assert len([k for k in local if k.startswith("samples/")]) == LIMIT
    assert local.keys() == ray_.keys()
    assert [k for k in local if local[k] != ray_[k]] == []


def test_ray_engine_resumes_where_a_run_stopped(sim_small, local_out, tmp_path, monkeypatch):
    from superfusion.cli.batch import predict_dataset

    seen: set[int] = set()
    ran = _watch(monkeypatch, "_collect", seen)
    out = tmp_path / "resumed"
    done = sorted((local_out / "samples").glob("*.json"))[:2]
    (out / "samples").mkdir(parents=True)
    for p in done:
        shutil.copy(p, out / "samples" / p.name)
    s = predict_dataset(sim_small, MODEL, out, limit=LIMIT, workers=2, engine="ray", progress=False,
                        log=lambda *_: None)
    assert (s["samples"], s["done_before"], s["failed"]) == (LIMIT, 2, {})
    every = sorted(p.stem for p in (local_out / "samples").glob("*.json"))
    assert sorted(ran) == [t for t in every if t not in {p.stem for p in done}]  # only the others ran
    _assert_no_ray_left(seen)
    assert _files(out) == _files(local_out)


def test_missing_ray_and_misplaced_address_are_clear_errors(sim_small, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    assert main(_args(sim_small, out, "--address", "127.0.0.1:6379")) == 1
    err = capsys.readouterr().err
    assert "--address" in err and "--engine ray" in err
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the ray extra were not installed
    monkeypatch.setitem(sys.modules, "ray.data", None)
    assert main(_args(sim_small, out, "--engine", "ray")) == 1
    err = capsys.readouterr().err
    assert "--engine" in err and "pip install 'superfusion[ray]'" in err
    assert not out.exists()  # refused before anything was written


def test_no_ray_process_remains_after_a_failed_worker_or_ctrl_c(sim_small, tmp_path, monkeypatch, capsys):
    import superfusion.cli.batch as batch

    seen: set[int] = set()
    _watch(monkeypatch, "_raise_worker_error", seen)
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not an onnx model")  # passes the driver's file check, fails in each actor
    assert main(_args(sim_small, tmp_path / "a", "--engine", "ray", "--workers", "2", model=bad)) == 1
    assert "onnxruntime cannot load it" in capsys.readouterr().err  # the worker's ModelError, as itself
    _assert_no_ray_left(seen)

    seen = set()

    def ctrl_c(*_):
        seen.update(_ray_descendants())
        raise KeyboardInterrupt

    monkeypatch.setattr(batch, "_collect", ctrl_c)  # Ctrl-C when the first frame arrives
    assert main(_args(sim_small, tmp_path / "b", "--engine", "ray", "--workers", "2")) == 130
    _assert_no_ray_left(seen)
