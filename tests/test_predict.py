"""Batch map generation: outputs, and resuming after kill -9 gives the same files."""
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path


def _predict_cmd(sim, model, out, *extra):
    return [sys.executable, "-m", "superfusion.cli.main", "predict", "--dataroot", str(sim), "--model", str(model),
            "--out", str(out), *extra]


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_predict_writes_maps_and_resumes_after_kill(sim_small, tiny_onnx, tmp_path):
    _, model = tiny_onnx
    a, b = tmp_path / "a", tmp_path / "b"
    r = subprocess.run(_predict_cmd(sim_small, model, a, "--render", "--stitch"), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    # one merged map per scene, with the ego path, a picture and scores against the GT map
    scenes = json.loads((a / "summary.json").read_text())["scenes"]
    scores = json.loads((a / "stitched" / "scores.json").read_text())
    assert sorted(scores) == scenes
    for scene in scenes:
        st = json.loads((a / "stitched" / f"{scene}.geojson").read_text())
        kinds = [f["properties"].get("kind") for f in st["features"]]
        assert kinds.count("ego_path") == 1 and kinds.count("ego_pose") >= 1
        assert (a / "stitched" / f"{scene}.png").read_bytes()[:4] == b"\x89PNG"
        assert set(scores[scene]) == {"divider", "ped_crossing", "boundary", "mean"}
    assert "frames ->" in r.stdout and "polylines" in r.stdout
    sub = json.loads((a / "predictions.json").read_text())
    assert len(sub["results"]) == 6 and set(sub["meta"]) >= {"use_camera", "use_lidar"}
    gj = json.loads(next((a / "geojson").glob("*.geojson")).read_text())
    assert gj["type"] == "FeatureCollection"
    assert len(list((a / "render").glob("*.png"))) == 6
    assert "frames/s" in r.stdout

    # kill -9 after the first sample file appears, then rerun
    p = subprocess.Popen(_predict_cmd(sim_small, model, b, "--render", "--stitch"), stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True)
    deadline = time.time() + 300
    while time.time() < deadline and not list((b / "samples").glob("*.json")):
        time.sleep(0.01)
    os.killpg(p.pid, signal.SIGKILL)
    p.wait()
    done = len(list((b / "samples").glob("*.json")))
    assert 1 <= done < 6, "the kill came too late to test resuming"
    r = subprocess.run(_predict_cmd(sim_small, model, b, "--render", "--stitch"), capture_output=True, text=True,
                       timeout=600)
    assert r.returncode == 0, r.stderr
    assert f"{done} already done" in r.stdout
    fa, fb = _files(a), _files(b)
    assert not [k for k in fb if k.endswith(".tmp")]
    assert fa.keys() == fb.keys()
    assert all(fa[k] == fb[k] for k in fa), [k for k in fa if fa[k] != fb[k]]


def test_predict_survives_broken_inputs_and_outputs(sim_small, tiny_onnx, tmp_path):
    """Truncated LiDAR / JPEG files are reported and skipped, a corrupt sample file in --out
    is redone, stale temporaries are removed, and names cannot escape --out."""
    import shutil

    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.jobs.batch import predict_dataset, safe_name

    _, model = tiny_onnx
    data = tmp_path / "data"
    shutil.copytree(sim_small, data)
    r = NuScenesReader(data)
    toks = r.sample_tokens()
    lidar = r.path(r.key_sample_data(toks[1], "LIDAR_TOP"))
    lidar.write_bytes(lidar.read_bytes()[:-8])  # a multiple of 4 bytes, not of 20
    cam = r.path(r.key_sample_data(toks[2], "CAM_FRONT"))
    cam.write_bytes(cam.read_bytes()[: len(cam.read_bytes()) // 2])
    out = tmp_path / "out"
    logs = []
    s = predict_dataset(data, model, out, progress=False, log=logs.append)
    assert set(s["failed"]) == {toks[1], toks[2]}
    assert "truncated" in s["failed"][toks[1]] and "truncated JPEG" in s["failed"][toks[2]]
    assert len(json.loads((out / "predictions.json").read_text())["results"]) == 4
    # a corrupt sample file and a stale temporary, as a crash could leave them
    victim = out / "samples" / f"{toks[0]}.json"
    victim.write_text('{"token": "' + toks[0])
    (out / "samples" / f".{toks[3]}.json.4242.tmp").write_text("partial")
    logs.clear()
    s = predict_dataset(data, model, out, progress=False, log=logs.append)
    text = "\n".join(logs)
    assert "is corrupt" in text and "temporary file" in text
    assert json.loads(victim.read_text())["token"] == toks[0]
    assert not list(out.rglob("*.tmp"))
    assert safe_name("../../etc/passwd") == "_.._etc_passwd" and safe_name("scene-0061") == "scene-0061"


def test_reading_ahead_writes_what_one_frame_at_a_time_writes(sim_small, tiny_onnx, tmp_path, monkeypatch):
    """One worker reads and preprocesses the next sample in a thread while the current one's
    network runs; the files are those of the plain one-after-the-other loop, and every
    frame's stages are timed."""
    from superfusion.jobs import batch

    _, model = tiny_onnx
    fast = batch.predict_dataset(sim_small, model, tmp_path / "ahead", progress=False, log=lambda *a: None)
    assert {"decode", "preprocess", "inference", "vectorize"} <= set(fast["median_ms"])
    monkeypatch.setattr(batch, "_work_prefetched", lambda todo: (batch._work(t) for t in todo))
    batch.predict_dataset(sim_small, model, tmp_path / "plain", progress=False, log=lambda *a: None)
    fa, fb = _files(tmp_path / "ahead"), _files(tmp_path / "plain")
    assert fa.keys() == fb.keys() and len([k for k in fa if k.startswith("samples")]) == 6
    assert all(fa[k] == fb[k] for k in fa if k != "summary.json"), [k for k in fa if fa[k] != fb[k]]
