"""`superfusion predict --engine ray`: a Ray Data actor pool writes the local engine's files
byte for byte, resumes like it, reports a missing Ray or a misplaced --address, and leaves
no Ray process behind (also after a failed worker or a Ctrl-C).

Each Ray session runs in a spawned process of its own, as it does under the command (one
``superfusion predict``, one Ray): a Ray that ends its driver (its core worker exits the
process where it loses the raylet) then fails that test with the driver's output, instead
of ending the whole test run with nothing printed."""
import contextlib
import io
import multiprocessing as mp
import os
import queue
import shutil
import sys
import time
import traceback
from pathlib import Path

import pytest

from superfusion.cli.main import main

MODEL = Path(__file__).resolve().parents[1] / "models" / "superfusion-long.onnx"
LIMIT = 5  # samples of sim_small's one scene
CHILD_LIMIT_S = 600


def _args(sim, out, *extra, model=MODEL):
    # onnxruntime named: the auto trial (OpenVINO compiling, timing) in every run would
    # only slow these tests, which are about Ray's processes and files
    return ["predict", "--dataroot", str(sim), "--model", str(model), "--out", str(out), "--limit", str(LIMIT),
            "--backend", "ort", *extra]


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


def _watch(name: str, seen: set[int], then=None) -> list:
    """Note the Ray processes alive when the driver calls ``jobs.batch.<name>`` (mid-run);
    returns the list of the first arguments of those calls (the sample token). ``then``
    replaces the call (after the note) where given. Only in a child process: nothing puts
    the function back."""
    import superfusion.jobs.batch as batch

    fn = getattr(batch, name)
    calls = []

    def spy(*a, **k):
        seen.update(_ray_descendants())
        calls.append(a[0])
        return (then or fn)(*a, **k)

    setattr(batch, name, spy)
    return calls


def _no_ray_left(seen: set[int]) -> str:
    """'' when Ray is shut down: not initialised here, every Ray process seen during the run
    has exited (a zombie counts as exited), and no Ray process is left below this one;
    else what is wrong."""
    import ray

    if ray.is_initialized():
        return "Ray is still initialised in the driver"
    if not seen:
        return "saw no Ray process during the run"
    # workers that loaded OpenVINO take longer to exit on a loaded machine
    t0 = time.time()
    while True:
        alive = {p for p in seen | _ray_descendants() if (_stat(p) or ("Z", 0))[0] != "Z"}
        if not alive or time.time() > t0 + 60:
            break
        time.sleep(0.2)
    names = {p: open(f"/proc/{p}/cmdline", "rb").read()[:120] for p in alive if os.path.exists(f"/proc/{p}")}
    return f"Ray processes left: {names}" if alive else ""


def _child_main(job: str, kwargs: dict, log: str, results) -> None:
    """Run ``job`` (a function of this module) in this spawned process, its fd 1/2 output to
    ``log``; put ("ok", value) or ("error", traceback) on ``results``."""
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_APPEND)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    try:
        results.put(("ok", globals()[job](**kwargs)))
    except BaseException:
        results.put(("error", traceback.format_exc()))


def _isolated(tmp_path: Path, job: str, **kwargs) -> dict:
    """What ``job(**kwargs)`` returns, run in a spawned process; a failure there (an
    exception, or the process ending without an answer) fails the test with its output."""
    ctx = mp.get_context("spawn")
    results = ctx.Queue()
    log = tmp_path / f"{job}.log"
    p = ctx.Process(target=_child_main, args=(job, kwargs, str(log), results))
    p.start()
    status, value, t0 = "hung", {}, time.time()
    while time.time() < t0 + CHILD_LIMIT_S:
        alive = p.is_alive()
        try:
            status, value = results.get(timeout=1)
            break
        except queue.Empty:
            if not alive:  # ended without an answer
                status = "died"
                break
    p.join(timeout=60)
    if p.is_alive():
        p.kill()
    out = log.read_text(errors="replace") if log.exists() else ""
    if status != "ok":
        pytest.fail(f"{job} in its own process: {status} (exit code {p.exitcode})\n{value or ''}\n"
                    f"--- its output (last 6000 characters) ---\n{out[-6000:]}")
    return value


# --- the jobs, each in a child process (module-level, so that spawn can find them) ------

def _job_predict(argv: list[str], watch: str, interrupt: bool = False) -> dict:
    """``main(argv)`` with Ray processes noted at each ``jobs.batch.<watch>`` call (a Ctrl-C
    there instead of the call where ``interrupt``): rc, stdout, stderr, the watched calls and
    what ``_no_ray_left`` finds."""
    seen: set[int] = set()

    def ctrl_c(*_):
        raise KeyboardInterrupt

    calls = _watch(watch, seen, then=ctrl_c if interrupt else None)
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = main(argv)
    return {"rc": rc, "out": out.getvalue(), "err": err.getvalue(), "calls": [str(c) for c in calls],
            "left": _no_ray_left(seen)}


def _job_resume(sim: str, out: str) -> dict:
    from superfusion.jobs.batch import predict_dataset

    seen: set[int] = set()
    ran = _watch("_collect", seen)
    s = predict_dataset(Path(sim), MODEL, Path(out), limit=LIMIT, workers=2, engine="ray", progress=False,
                        log=lambda *_: None, backend="ort")
    return {"summary": (s["samples"], s["done_before"], s["failed"]), "ran": [str(t) for t in ran],
            "left": _no_ray_left(seen)}


# --- the tests ---------------------------------------------------------------------------

@pytest.fixture(scope="module")
def local_out(sim_small, tmp_path_factory):
    """The local engine's files (one process) for the first LIMIT samples of sim_small."""
    out = tmp_path_factory.mktemp("local") / "out"
    assert main(_args(sim_small, out)) == 0
    return out


def test_ray_engine_writes_the_local_engines_files(sim_small, local_out, tmp_path):
    out = tmp_path / "ray"
    r = _isolated(tmp_path, "_job_predict", argv=_args(sim_small, out, "--engine", "ray", "--workers", "2"),
                  watch="_collect")
    assert r["rc"] == 0, r["err"]
    assert "--engine ray: 2 actor(s) on a local Ray started for this run" in r["out"]
    assert r["left"] == ""
    local, ray_ = _files(local_out), _files(out)
    assert len([k for k in local if k.startswith("samples/")]) == LIMIT
    assert local.keys() == ray_.keys()
    assert [k for k in local if local[k] != ray_[k]] == []


def test_ray_engine_resumes_where_a_run_stopped(sim_small, local_out, tmp_path):
    out = tmp_path / "resumed"
    done = sorted((local_out / "samples").glob("*.json"))[:2]
    (out / "samples").mkdir(parents=True)
    for p in done:
        shutil.copy(p, out / "samples" / p.name)
    r = _isolated(tmp_path, "_job_resume", sim=str(sim_small), out=str(out))
    assert r["summary"] == (LIMIT, 2, {})
    every = sorted(p.stem for p in (local_out / "samples").glob("*.json"))
    assert sorted(r["ran"]) == [t for t in every if t not in {p.stem for p in done}]  # only the others ran
    assert r["left"] == ""
    assert _files(out) == _files(local_out)


def test_missing_ray_and_misplaced_address_are_clear_errors(sim_small, tmp_path, monkeypatch, capsys):
    out = tmp_path / "out"
    assert main(_args(sim_small, out, "--address", "127.0.0.1:6379")) == 1
    err = capsys.readouterr().err
    assert "--address" in err and "--engine ray" in err
    monkeypatch.setitem(sys.modules, "ray", None)  # as if the ray extra were not installed
    monkeypatch.setitem(sys.modules, "ray.data", None)
    assert main(_args(sim_small, out, "--engine", "ray")) == 2  # a missing extra
    err = capsys.readouterr().err
    assert "--engine" in err and "pip install 'superfusion[ray]'" in err
    assert not out.exists()  # refused before anything was written


def test_no_ray_process_remains_after_a_failed_worker_or_ctrl_c(sim_small, tmp_path):
    bad = tmp_path / "bad.onnx"
    bad.write_bytes(b"not an onnx model")  # passes the driver's file check, fails in each actor
    # (a named backend, as _args gives: with --backend auto the driver itself loads the model)
    r = _isolated(tmp_path, "_job_predict", watch="_raise_worker_error",
                  argv=_args(sim_small, tmp_path / "a", "--engine", "ray", "--workers", "2", model=bad))
    assert r["rc"] == 1
    assert "onnxruntime cannot load it" in r["err"]  # the worker's ModelError, as itself
    assert r["left"] == ""
    # Ctrl-C when the first frame arrives
    r = _isolated(tmp_path, "_job_predict", watch="_collect", interrupt=True,
                  argv=_args(sim_small, tmp_path / "b", "--engine", "ray", "--workers", "2"))
    assert r["rc"] == 130, r["err"]
    assert r["left"] == ""
