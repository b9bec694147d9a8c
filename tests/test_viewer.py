"""The map viewer: its routes (in-process) and the page in a real headless Chromium
against real `superfusion serve` / `superfusion view` processes on 127.0.0.1."""
import json
import re
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import httpx
import numpy as np
import pytest
from fastapi.testclient import TestClient

from superfusion.postprocess.pipeline import MapPipeline
from superfusion.runtime.engine import Engine, file_sha256
from superfusion.runtime.types import CLASS_COLOURS, EGO_COLOUR
from superfusion.service.app import create_app
from superfusion.service.main import wait_until_ready
from superfusion.service.settings import Settings
from superfusion.service.viewer import STATIC

ROOT = Path(__file__).resolve().parents[1]
BUNDLED = ROOT / "models" / "superfusion-long.onnx"
EXAMPLE = STATIC / "example.json"


@pytest.fixture(scope="module")
def example():
    return json.loads(EXAMPLE.read_text())


@pytest.fixture(scope="module")
def bundled_engine():
    return Engine(BUNDLED, threads=2)


@pytest.fixture(scope="module")
def predicted(sim_small, tmp_path_factory):
    """A predict output (with stitched maps) of the small simulated drive, bundled model."""
    from superfusion.jobs.batch import predict_dataset

    out = tmp_path_factory.mktemp("viewer_out") / "maps"
    predict_dataset(sim_small, BUNDLED, out, stitch=True, progress=False, log=lambda *a: None)
    return out


def test_static_files_ship_with_the_package():
    names = {p.name for p in STATIC.iterdir()}
    assert {"index.html", "viewer.js", "viewer.css", "example.json"} <= names
    html = (STATIC / "index.html").read_text()
    assert "http://" not in html and "https://" not in html  # no CDN: everything is local
    import fnmatch
    import re

    pyproject = (ROOT / "pyproject.toml").read_text()  # (tomllib is Python 3.11+; the project runs on 3.10)
    assert re.search(r'^packages = \[[^]]*"superfusion\.service\.static\.viewer"', pyproject, re.M)
    data = re.search(r'^"superfusion\.service\.static\.viewer" = \[([^]]*)\]', pyproject, re.M)
    assert data, "the viewer's files need a package-data entry"
    patterns = re.findall(r'"([^"]+)"', data.group(1))
    unshipped = [n for n in names if not any(fnmatch.fnmatch(n, pat) for pat in patterns)]
    assert unshipped == []  # every file of the page goes into the wheel


def test_bundled_example_matches_the_bundled_model(example):
    # rerun scripts/make_viewer_example.py after retraining the bundled model
    assert example["model_sha256"] == file_sha256(BUNDLED)
    assert {e["type"] for e in example["response"]["elements"]} >= {"divider", "boundary"}
    assert example["gt"] and example["view"]["calibration"]["K"]
    assert len(example["view"]["points_dm"]) % 2 == 0 and len(example["view"]["points_dm"]) > 2000
    assert EXAMPLE.stat().st_size < 1_000_000


def test_service_serves_the_viewer_without_a_token_but_maps_only_with_it(bundled_engine, example):
    app = create_app(lambda: MapPipeline(bundled_engine), Settings(api_token="s3cret"))
    with TestClient(app) as c:
        r = c.get("/viewer", follow_redirects=False)
        assert r.status_code in (307, 308) and r.headers["location"] == "/viewer/"
        page = c.get("/viewer/")
        assert page.status_code == 200 and "superfusion" in page.text and "viewer.js" in page.text
        assert c.get("/viewer/viewer.js").status_code == 200
        cfg = c.get("/api/viewer").json()
        assert cfg["mode"] == "service"
        assert set(cfg["classes"]) == {"1", "2", "3"} and len(cfg["classes"]["3"]["colour"]) == 3
        assert c.post("/v1/map/json?view=true", json=example["request"]).status_code == 401
        r = c.post("/v1/map/json?view=true", json=example["request"], headers={"Authorization": "Bearer s3cret"})
        assert r.status_code == 200, r.text
        body = r.json()
        view = body["view"]
        assert view["grid"] == example["view"]["grid"]
        assert np.allclose(view["calibration"]["cam_to_ego"], example["view"]["calibration"]["cam_to_ego"], atol=1e-5)
        pts = np.asarray(view["points_dm"]).reshape(-1, 2) / 10
        g = view["grid"]
        assert len(pts) > 2000 and pts[:, 0].min() >= g[1] - 5 and pts[:, 0].max() <= g[2] + 5
        assert body["elements"] and not body["warnings"]  # the example carries its earlier sweeps
        # without ?view the answer stays as it was
        plain = c.post("/v1/map/json", json=example["request"], headers={"Authorization": "Bearer s3cret"}).json()
        assert plain.get("view") is None and len(plain["elements"]) == len(body["elements"])


def _colour_gap(a, b) -> float:
    """The distance of two RGB colours (0-255 channels)."""
    return float(np.linalg.norm(np.subtract(a, b, dtype=float)))


def test_viewer_palette_gives_the_ego_path_a_colour_of_its_own():
    from fastapi import FastAPI

    from superfusion.service.viewer import mount_viewer

    app = FastAPI()
    mount_viewer(app, "batch")
    with TestClient(app) as c:
        cfg = c.get("/api/viewer").json()
    ego = cfg["ego"]
    assert ego["label"] and tuple(ego["colour"]) == EGO_COLOUR
    # far from every class colour, from the GT's white and the LiDAR's grey, and from the page's background
    for other in [*(c["colour"] for c in cfg["classes"].values()), *CLASS_COLOURS.values(),
                  (255, 255, 255), (150, 150, 150), (24, 24, 24)]:
        assert _colour_gap(ego["colour"], other) >= 100, (ego["colour"], other)


def test_view_app_lists_frames_and_serves_camera_bev_and_stitched_maps(predicted, sim_small):
    from superfusion.cli.view import view_app
    from superfusion.datasets.nuscenes import NuScenesReader

    reader = NuScenesReader(sim_small, "v1.0-mini")
    with TestClient(view_app(predicted)) as c:
        listing = c.get("/api/batch").json()
        assert listing["dataset"] is True
        (scene,) = listing["scenes"]
        assert scene["name"] == "scene-0061-s5" and scene["stitched"]  # the world of seed 5
        assert scene["frames"] == reader.sample_tokens()  # in driving order
        tok = scene["frames"][2]
        f = c.get(f"/api/batch/frame/{tok}").json()
        rec = json.loads((predicted / "samples" / f"{tok}.json").read_text())
        assert len(f["elements"]) == len(rec["results"])
        assert f["camera"] and f["gt"] and len(f["points_dm"]) > 100
        assert np.allclose(f["calibration"]["K"], reader.calibration(tok).intrinsics, atol=1e-3)
        img = c.get(f"/api/batch/camera/{tok}")
        assert img.headers["content-type"] == "image/jpeg"
        decoded = cv2.imdecode(np.frombuffer(img.content, np.uint8), cv2.IMREAD_COLOR)
        assert decoded is not None and decoded.shape[:2] == (270, 480)
        m = c.get(f"/api/batch/stitched/{scene['name']}").json()
        # global METRES (the file is WGS84): the path runs through the frames' ego positions
        ego = np.array([json.loads((predicted / "samples" / f"{t}.json").read_text())["ego_pose"] for t in scene["frames"]])
        assert np.allclose(np.asarray(m["ego_path"]), ego[:, :2, 3], atol=0.01)
        assert m["elements"] and m["gt"] and m["scores"]["mean"]["f1"] is not None
        b = m["box"]
        assert b[0] <= ego[:, 0, 3].min() and b[1] >= ego[:, 0, 3].max()
        assert c.get("/api/batch/frame/nope").status_code == 404
        assert c.get("/api/batch/stitched/nope").status_code == 404


def test_view_app_without_its_dataset_shows_the_maps_only(predicted, tmp_path):
    from superfusion.cli.view import view_app

    with TestClient(view_app(predicted, dataroot=tmp_path / "moved")) as c:
        listing = c.get("/api/batch").json()
        assert listing["dataset"] is False and "moved" in listing["dataset_error"]
        tok = listing["scenes"][0]["frames"][0]
        f = c.get(f"/api/batch/frame/{tok}").json()
        assert f["camera"] is False and f["calibration"] is None and f["elements"]
        assert c.get(f"/api/batch/camera/{tok}").status_code == 404
        assert c.get(f"/api/batch/stitched/{listing['scenes'][0]['name']}").json()["gt"] is None


def test_view_refuses_a_folder_that_is_not_a_predict_output(tmp_path):
    from superfusion.cli.main import main

    assert main(["view", str(tmp_path)]) == 1


# -- the page in a real browser ---------------------------------------------------------------
def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _chromium() -> str:
    exe = shutil.which("chromium") or shutil.which("chromium-browser") or shutil.which("google-chrome")
    assert exe, "headless Chromium is needed (make test installs Debian's chromium package)"
    return exe


def _serve(args: list[str], port: int) -> subprocess.Popen:
    proc = subprocess.Popen([sys.executable, "-m", "superfusion.cli.main", *args, "--port", str(port)],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return proc


def _wait(url: str, proc: subprocess.Popen, timeout: float = 120) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.stderr.read().decode() if proc.stderr else "exited"
        try:
            if httpx.get(url, timeout=2).status_code == 200:
                return
        except httpx.HTTPError:
            pass
        time.sleep(0.3)
    raise AssertionError(f"{url} did not answer")


def _drawn_pixels(page, canvas_id: str) -> int:
    """How many pixels of a canvas differ from its background colour."""
    return page.evaluate("""(id) => {
        const c = document.getElementById(id), t = document.createElement('canvas');
        t.width = c.width; t.height = c.height;
        const g = t.getContext('2d', {willReadFrequently: true});
        g.drawImage(c, 0, 0);
        const d = g.getImageData(0, 0, t.width, t.height).data;
        let n = 0;
        for (let i = 0; i < d.length; i += 4) if (Math.abs(d[i] - 24) + Math.abs(d[i+1] - 24) + Math.abs(d[i+2] - 24) > 30) n++;
        return n; }""", canvas_id)


def _colour_pixels(page, canvas_id: str, rgb, tol: int = 40) -> int:
    """How many pixels of a canvas lie within ``tol`` (per channel) of an RGB colour."""
    return page.evaluate("""([id, c, tol]) => {
        const c0 = document.getElementById(id), t = document.createElement('canvas');
        t.width = c0.width; t.height = c0.height;
        const g = t.getContext('2d', {willReadFrequently: true});
        g.drawImage(c0, 0, 0);
        const d = g.getImageData(0, 0, t.width, t.height).data;
        let n = 0;
        for (let i = 0; i < d.length; i += 4)
          if (Math.abs(d[i] - c[0]) <= tol && Math.abs(d[i+1] - c[1]) <= tol && Math.abs(d[i+2] - c[2]) <= tol) n++;
        return n; }""", [canvas_id, list(rgb), tol])


def _rgb(css: str) -> tuple[int, ...]:
    return tuple(int(v) for v in re.findall(r"\d+", css)[:3])


def _check_legend(pg) -> None:
    """The legend lists the ego path with its own colour, apart from every class's."""
    assert pg.is_visible("#lg-ego") and "Ego" in pg.inner_text("#lg-ego")
    ego = _rgb(pg.evaluate("getComputedStyle(document.getElementById('sw-ego')).backgroundColor"))
    assert ego == EGO_COLOUR
    classes = [_rgb(c) for c in pg.eval_on_selector_all(
        "#tg-classes .swatch", "els => els.map((e) => getComputedStyle(e).backgroundColor)")]
    assert len(classes) == 3
    assert all(_colour_gap(ego, c) >= 100 for c in classes), (ego, classes)


def _check_frame_counts(pg) -> None:
    """The frame header's counts are the "lines per class" table's totals, whole numbers."""
    head = pg.inner_text("#frame-title")
    m = re.search(r"· (\d+) predicted(?: · GT (\d+))? lines$", head)
    assert m, head
    cells = pg.eval_on_selector_all("#counts-table tbody td:nth-child(n+3)", "els => els.map((e) => e.textContent)")
    assert cells and all(re.fullmatch(r"\d+|-", c) for c in cells), cells
    total = pg.eval_on_selector_all("#counts-table tr.total td", "els => els.map((e) => e.textContent)")
    assert total[2] == m.group(1) == str(pg.locator("#elements-table tbody tr").count())
    assert total[3] == (m.group(2) or "-")


def _check_scene_counts(pg) -> None:
    """The scene header's line counts are the scores table's "all classes" row: the sums of
    its class rows, printed as whole numbers."""
    title = pg.inner_text("#scene-title")
    head = re.search(r"scored lines: (\d+) predicted · GT (\d+)$", title)
    assert head, title

    def col(k: str) -> list[str]:
        return pg.eval_on_selector_all(f"#scores-table tbody td[data-col='{k}']", "els => els.map((e) => e.textContent)")

    for k, n in (("pred_lines", head.group(1)), ("gt_lines", head.group(2))):
        v = col(k)
        assert len(v) == 4 and all(re.fullmatch(r"\d+", x) for x in v), (k, v)  # three classes + all
        assert v[-1] == n and sum(int(x) for x in v[:-1]) == int(n) > 0, (k, v, title)
    for k in ("gt_samples", "pred_samples"):
        assert all(re.fullmatch(r"\d+", x) for x in col(k)), (k, col(k))


def _not_blank(png: Path) -> None:
    img = cv2.imread(str(png))
    assert img is not None and img.shape[0] > 300 and img.shape[1] > 600
    assert float(img.std()) > 20 and len(np.unique(img.reshape(-1, 3), axis=0)) > 500


@pytest.mark.timeout(600)
def test_viewer_in_headless_chromium(predicted, tmp_path):
    from playwright.sync_api import sync_playwright

    sport, vport = _free_port(), _free_port()
    serve = _serve(["serve", "--model", str(BUNDLED), "--threads", "1", "--log-level", "warning"], sport)
    view = _serve(["view", str(predicted)], vport)
    try:
        assert wait_until_ready(f"http://127.0.0.1:{sport}", timeout_s=120)
        _wait(f"http://127.0.0.1:{vport}/api/batch", view)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=_chromium(), args=["--no-sandbox"])
            problems: list[str] = []

            def page(url: str):
                pg = browser.new_page(viewport={"width": 1400, "height": 1000})
                pg.on("console", lambda m: problems.append(f"{url}: {m.text}") if m.type in ("error", "warning") else None)
                pg.on("pageerror", lambda e: problems.append(f"{url}: {e}"))
                pg.goto(url)
                pg.wait_for_selector("body[data-ready='1']", timeout=60_000)
                return pg

            # 1. ?demo=1: the bundled example with no input and no server inference
            pg = page(f"http://127.0.0.1:{sport}/viewer/?demo=1")
            assert pg.is_visible("#frame-view") and pg.is_visible("#upload")
            # names and messages from the server reach the page escaped
            assert pg.evaluate("esc('<img src=x onerror=alert(1)>')") == "&lt;img src=x onerror=alert(1)&gt;"
            assert pg.locator("#elements-table tbody tr").count() >= 3
            _check_legend(pg)
            _check_frame_counts(pg)
            assert "GT" in pg.inner_text("#frame-title")  # the example carries its GT map
            assert _drawn_pixels(pg, "camera-canvas") > 50_000 and _drawn_pixels(pg, "bev-canvas") > 1_000
            lidar_on = _drawn_pixels(pg, "bev-canvas")
            pg.click("#tg-lidar")  # toggles redraw: fewer pixels without the LiDAR points
            assert _drawn_pixels(pg, "bev-canvas") < lidar_on
            pg.screenshot(path=str(tmp_path / "demo.png"), full_page=True)
            _not_blank(tmp_path / "demo.png")

            # 2. the example frame through the served model (POST /v1/map/json?view=true)
            pg = page(f"http://127.0.0.1:{sport}/viewer/")
            pg.click("#btn-example")
            pg.wait_for_function("document.getElementById('status').textContent.startsWith('example frame')",
                                 timeout=60_000)
            assert pg.locator("#timings-table tbody tr").count() >= 3  # preprocess / inference / vectorize
            assert _drawn_pixels(pg, "camera-canvas") > 50_000

            # 3. upload files through the form: a bad calibration names the field
            d = tmp_path / "up"
            d.mkdir()
            import base64
            ex = json.loads(EXAMPLE.read_text())
            (d / "cam.jpg").write_bytes(base64.b64decode(ex["request"]["image_b64"]))
            (d / "points.npy").write_bytes(base64.b64decode(ex["request"]["points_b64"]))
            calib = {k: v for k, v in ex["request"]["calibration"].items() if k != "sweeps"}
            pg.set_input_files("#in-image", str(d / "cam.jpg"))
            pg.set_input_files("#in-points", str(d / "points.npy"))
            pg.fill("#in-calib", json.dumps({**calib, "intrinsics": [[1, 0], [0, 1]]}))
            n_before = len(problems)
            pg.click("#btn-map")
            pg.wait_for_selector("#status.error", timeout=60_000)
            assert "calibration.intrinsics" in pg.inner_text("#status")
            # the browser logs the (expected) 400 answer itself; nothing else may appear
            assert all("status of 400" in m for m in problems[n_before:])
            del problems[n_before:]
            pg.fill("#in-calib", json.dumps(calib))
            pg.click("#btn-map")
            pg.wait_for_function("document.getElementById('status').textContent.includes('ms (server)')",
                                 timeout=60_000)
            assert pg.locator("#warnings li").count() == 1  # no earlier sweeps sent: the service says so

            # 4. superfusion view: the stitched scene map first, then a frame picked on it
            pg = page(f"http://127.0.0.1:{vport}/viewer/")
            assert pg.is_visible("#scene-view") and pg.locator("#scene-list .frames a").count() == 6
            assert _drawn_pixels(pg, "scene-canvas") > 2_000
            assert pg.locator("#scores-table tbody tr").count() >= 3
            _check_legend(pg)
            _check_scene_counts(pg)
            # the ego path and poses are drawn in the ego colour, and only they
            assert _colour_pixels(pg, "scene-canvas", EGO_COLOUR) > 30
            pg.click("#tg-ego")
            assert _colour_pixels(pg, "scene-canvas", EGO_COLOUR) == 0
            pg.click("#tg-ego")
            before = _drawn_pixels(pg, "scene-canvas")
            pg.mouse.move(700, 450)
            pg.mouse.wheel(0, -600)  # zoom in: the lines get longer on screen
            pg.wait_for_timeout(200)
            assert _drawn_pixels(pg, "scene-canvas") != before
            pg.screenshot(path=str(tmp_path / "scene.png"), full_page=True)
            _not_blank(tmp_path / "scene.png")
            pg.click("#scene-list .frames a >> nth=3")
            pg.wait_for_function("!document.getElementById('frame-view').hidden && "
                                 "document.getElementById('status').textContent.includes('elements')", timeout=60_000)
            pg.wait_for_timeout(300)  # the camera image decodes
            assert _drawn_pixels(pg, "camera-canvas") > 50_000 and _drawn_pixels(pg, "bev-canvas") > 1_000
            _check_frame_counts(pg)
            assert "GT" in pg.inner_text("#frame-title")
            assert _colour_pixels(pg, "bev-canvas", EGO_COLOUR, tol=10) > 5  # the ego car
            gt_on = _drawn_pixels(pg, "bev-canvas")
            pg.click("#tg-gt")
            assert _drawn_pixels(pg, "bev-canvas") < gt_on
            browser.close()
        assert not problems, problems
    finally:
        for proc in (serve, view):
            proc.terminate()
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
