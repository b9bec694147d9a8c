"""The map viewer's live drive (``/viewer/?drive=ID`` on ``superfusion serve --drives-dir``):
the page polls ``GET /v1/drives/ID/map`` with the ETag of the version it has (304 until a
frame changes the map) and draws the map growing, the ego path and the newest frame.
In-process routes first, then the page in headless Chromium against a server process
while frames arrive. The stand-in pipeline is test_drives' (the test road seen from each
frame's pose)."""
from __future__ import annotations

from contextlib import contextmanager

import httpx
import numpy as np
import pytest
from conftest import wait_ready
from fastapi.testclient import TestClient
from test_drives import FRAMES, RoadPipeline, Server, _parts
from test_viewer import _chromium, _colour_pixels, _drawn_pixels

from superfusion.runtime.types import EGO_COLOUR
from superfusion.service.app import create_app
from superfusion.service.settings import Settings
from superfusion.service.viewer import STATIC


@contextmanager
def _ready(app):
    """A TestClient of ``app`` once its model has loaded (the lifespan runs on entering)."""
    with TestClient(app) as c:
        wait_ready(c)
        yield c


def test_the_page_polls_a_live_drive_and_the_map_answers_each_new_version(tmp_path):
    app = create_app(lambda: RoadPipeline(), Settings(max_body_bytes=4 * 2**20, drives_dir=str(tmp_path)))
    with _ready(app) as c:
        cfg = c.get("/api/viewer").json()
        assert cfg["mode"] == "service" and cfg["drives"] is True and cfg["auth"] is False
        page = c.get("/viewer/").text
        assert 'id="drive-view"' in page and 'id="drive-canvas"' in page and 'id="in-drive"' in page
        js = c.get("/viewer/viewer.js").text
        assert js == (STATIC / "viewer.js").read_text()
        for needle in ("/v1/drives/", '"/map?format=json"', "If-None-Match", "params.get(\"drive\")", "\"/v1/drives\""):
            assert needle in js, needle

        drive = c.post("/v1/drives", json={"location": "boston-seaport"}).json()["drive_id"]
        r = c.get(f"/v1/drives/{drive}/map")
        assert r.status_code == 200 and r.json()["version"] == 0 and r.json()["latest"] is None
        tag0 = r.headers["etag"]
        assert tag0 == 'W/"drive-0"' and r.headers["x-drive-version"] == "0"
        r = c.get(f"/v1/drives/{drive}/map", headers={"If-None-Match": tag0})
        assert r.status_code == 304 and r.content == b"" and r.headers["etag"] == tag0

        sent = None
        for i, (tok, s) in enumerate(FRAMES[:3]):
            files, data = _parts(tok, s, timestamp=1_000_000 * i)
            sent = c.post(f"/v1/drives/{drive}/frames", files=files, data=data).json()
            # the tag the page holds is now stale: the newer version comes, whole
            r = c.get(f"/v1/drives/{drive}/map", headers={"If-None-Match": tag0})
            assert r.status_code == 200, r.text
            body = r.json()
            assert body["version"] == i + 1 and body["frames"] == i + 1 and len(body["ego_path"]) == i + 1
            assert r.headers["etag"] != tag0
            tag0 = r.headers["etag"]
            latest = body["latest"]
            assert latest["token"] == tok and latest["version"] == i + 1 and latest["timestamp"] == 1_000_000 * i
            assert len(latest["footprint"]) == 4
            assert [e["pts"] for e in latest["elements"]] == [e["pts_global"] for e in sent["elements"]]
            assert np.allclose([latest["x"], latest["y"]], [body["ego_path"][-1]["x"], body["ego_path"][-1]["y"]])
        assert sent is not None
        # the same version again: 304, for a list of tags and a strong form of the tag too
        assert c.get(f"/v1/drives/{drive}/map", headers={"If-None-Match": f'"x", {tag0}'}).status_code == 304
        assert c.get(f"/v1/drives/{drive}/map", headers={"If-None-Match": tag0[2:]}).status_code == 304
        # the picker's list
        listed = c.get("/v1/drives").json()["drives"]
        assert [(d["drive_id"], d["frames"], d["location"]) for d in listed] == [(drive, 3, "boston-seaport")]
        c.delete(f"/v1/drives/{drive}")
        assert c.get(f"/v1/drives/{drive}/map", headers={"If-None-Match": tag0}).status_code == 404

    # with a token the page's settings say so (and stay open); the drive list needs the token
    app = create_app(lambda: RoadPipeline(), Settings(api_token="s3cret", drives_dir=str(tmp_path / "auth")))
    with _ready(app) as c:
        assert c.get("/api/viewer").json()["auth"] is True
        assert c.get("/v1/drives").status_code == 401
        assert c.get("/v1/drives", headers={"Authorization": "Bearer s3cret"}).json() == {"drives": []}
    # without a drives directory the panel stays hidden
    with _ready(create_app(lambda: RoadPipeline(), Settings(drives_dir=None))) as c:
        assert c.get("/api/viewer").json()["drives"] is False


def latest_map(url: str, drive: str) -> dict:
    return httpx.get(f"{url}/v1/drives/{drive}/map").json()


@pytest.mark.timeout(120)
def test_the_page_draws_a_drive_growing_in_headless_chromium(tmp_path):
    """A drive with one frame opened at /viewer/?drive=ID; four more frames posted while
    the page is open: it shows version 5 within a few polls, the map drawn grows, the ego
    path is in the ego colour, the newest frame's highlight can be turned off, and the
    polls between frames were answered 304."""
    from playwright.sync_api import sync_playwright

    srv = Server(tmp_path / "drives")
    try:
        drive = httpx.post(srv.url + "/v1/drives", json={"location": "boston-seaport"}).json()["drive_id"]

        def post(i: int) -> None:
            files, data = _parts(*FRAMES[i], timestamp=1_000_000 * i)
            assert httpx.post(f"{srv.url}/v1/drives/{drive}/frames", files=files, data=data, timeout=30).status_code == 200

        post(0)
        with sync_playwright() as p:
            browser = p.chromium.launch(executable_path=_chromium(), args=["--no-sandbox"])
            problems: list[str] = []
            statuses: list[int] = []
            pg = browser.new_page(viewport={"width": 1400, "height": 1000})
            pg.on("console", lambda m: problems.append(m.text) if m.type in ("error", "warning") else None)
            pg.on("pageerror", lambda e: problems.append(str(e)))
            pg.on("response", lambda r: statuses.append(r.status) if "/map?format=json" in r.url else None)
            pg.goto(f"{srv.url}/viewer/?drive={drive}")
            pg.wait_for_selector("body[data-ready='1']", timeout=30_000)
            pg.wait_for_selector("body[data-drive-version='1']", timeout=30_000)
            assert pg.is_visible("#drive-view") and pg.is_visible("#drives")
            assert pg.locator(f"#drive-list a[data-drive='{drive}']").count() == 1  # the picker lists it
            one = _drawn_pixels(pg, "drive-canvas")
            ego_one = _colour_pixels(pg, "drive-canvas", EGO_COLOUR, tol=10)
            pg.wait_for_timeout(1500)  # polls with nothing new: 304s
            assert 304 in statuses
            for i in range(1, 5):
                post(i)
            pg.wait_for_selector("body[data-drive-version='5']", timeout=30_000)
            title = pg.inner_text("#drive-title")
            assert "5 frames" in title and "version 5" in title
            assert FRAMES[4][0] in pg.inner_text("#drive-latest")
            five = _drawn_pixels(pg, "drive-canvas")
            assert five > 10_000 and five != one
            # the ego path grew from one pose to five and a line through them, in the ego colour
            ego_five = _colour_pixels(pg, "drive-canvas", EGO_COLOUR, tol=10)
            assert ego_five > 1.5 * ego_one > 30, (ego_one, ego_five)
            assert f"{len(latest_map(srv.url, drive)['elements'])} polylines" in title
            # the table: lines per class of the map and of the newest frame
            cells = pg.eval_on_selector_all("#drive-table tbody tr td:nth-child(4)", "els => els.map((e) => e.textContent)")
            latest = latest_map(srv.url, drive)["latest"]
            assert sum(int(x) for x in cells) == len(latest["elements"]) > 0
            pg.screenshot(path=str(tmp_path / "drive.png"), full_page=True)
            pg.click("#tg-latest")  # the newest frame's halo and patch off: fewer pixels drawn
            assert _drawn_pixels(pg, "drive-canvas") < five
            # the drive closed: the page stops polling and says so
            assert httpx.delete(f"{srv.url}/v1/drives/{drive}").status_code == 200
            pg.wait_for_selector("#status.error", timeout=10_000)
            assert "drive_id" in pg.inner_text("#status")
            browser.close()
        # the only console message: the browser's own line for the (expected) 404 at the end
        assert all("404" in m for m in problems), problems
    finally:
        srv.kill()
