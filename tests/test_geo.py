"""GeoJSON that GIS tools place right: WGS84 longitude / latitude from nuScenes map metres,
read back by GDAL (pyogrio) from predict's files, the stitched maps and the service."""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import shapely
from conftest import wait_ready

from superfusion.runtime.errors import InputError
from superfusion.runtime.geo import MAP_ORIGINS, from_wgs84, to_wgs84

REAL = Path(__file__).resolve().parents[2] / "shared" / "real-nuscenes"


def test_map_metres_to_wgs84_and_back():
    rng = np.random.default_rng(0)
    for loc, (lat0, lon0) in MAP_ORIGINS.items():
        xy = rng.uniform(0, 4000, (200, 2))
        ll = to_wgs84(loc, xy)
        assert np.allclose(from_wgs84(loc, ll), xy, atol=1e-6)
        o = to_wgs84(loc, [[0.0, 0.0]])[0]
        assert o == pytest.approx([lon0, lat0], abs=1e-12)
        north, east = to_wgs84(loc, [[0.0, 1000.0], [1000.0, 0.0]])
        assert north[1] - lat0 == pytest.approx(1000.0 / 6378137.0 * 180 / np.pi, rel=1e-6)  # ~0.00898 deg
        assert north[0] == pytest.approx(lon0, abs=1e-12)
        assert east[0] > lon0 and abs(east[1] - lat0) < 1e-6
    with pytest.raises(InputError, match="location"):
        to_wgs84("atlantis", [[0, 0]])


def _gdal_read(path):
    """(crs, bounds, shapely geometries) of a vector file as GDAL reads it."""
    import pyogrio
    from pyogrio.raw import read

    info = pyogrio.read_info(path)
    _meta, _fids, wkb, _fields = read(path)
    return info["crs"], info["total_bounds"], shapely.from_wkb(wkb)


def _map_area(dataroot, location):
    """The location's map canvas (from the map expansion) as a WGS84 polygon."""
    me = json.loads((Path(dataroot) / "maps" / "expansion" / f"{location}.json").read_text())
    w, h = me["canvas_edge"]
    return shapely.Polygon(to_wgs84(location, [[0, 0], [w, 0], [w, h], [0, h]]))


def test_predict_writes_geojson_that_gdal_places_inside_the_map(sim_small, tiny_onnx, tmp_path):
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.jobs.batch import predict_dataset

    _, model = tiny_onnx
    out = tmp_path / "out"
    predict_dataset(sim_small, model, out, stitch=True, progress=False, log=lambda *_: None)
    r = NuScenesReader(sim_small)
    loc = r.location(r.sample_tokens()[0])
    area = _map_area(sim_small, loc).buffer(1e-4)
    files = sorted((out / "geojson").glob("*.geojson")) + sorted((out / "stitched").glob("*.geojson"))
    assert len(files) >= 2
    for f in files:
        crs, bounds, geoms = _gdal_read(f)
        assert crs == "EPSG:4326", (f, crs)
        assert len(geoms) and all(area.contains(g) for g in geoms), f
        assert -180 <= bounds[0] <= 180 and -90 <= bounds[1] <= 90
    feats = json.loads(files[0].read_text())["features"]
    assert {ft["properties"]["crs"] for ft in feats} == {"EPSG:4326"}
    assert {ft["properties"]["location"] for ft in feats} == {loc}
    # --crs local keeps the map metres (and says so)
    out2 = tmp_path / "local"
    predict_dataset(sim_small, model, out2, progress=False, crs="local", log=lambda *_: None)
    f2 = json.loads(next((out2 / "geojson").glob("*.geojson")).read_text())["features"]
    assert {ft["properties"]["crs"] for ft in f2} == {"local"}
    xy = np.asarray(f2[0]["geometry"]["coordinates"])
    ll = np.asarray(feats[0]["geometry"]["coordinates"])
    assert np.abs(xy).max() > 180  # metres, not degrees
    assert np.allclose(from_wgs84(loc, ll), xy, atol=0.01)  # the same points


@pytest.mark.skipif(not (REAL / "v1.0-mini" / "sample.json").is_file(), reason="../shared/real-nuscenes absent")
def test_real_frames_land_in_their_city(tmp_path):
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.jobs.batch import predict_dataset

    model = Path(__file__).resolve().parents[1] / "models" / "superfusion-long.onnx"
    predict_dataset(REAL, model, tmp_path / "out", limit=2, progress=False, log=lambda *_: None)
    r = NuScenesReader(REAL)
    loc = r.location(r.sample_tokens()[0])
    lat0, lon0 = MAP_ORIGINS[loc]
    crs, bounds, geoms = _gdal_read(next((tmp_path / "out" / "geojson").glob("*.geojson")))
    assert crs == "EPSG:4326" and len(geoms)
    # every nuScenes map is under 4 km across: the features lie within that of the reference
    assert abs(bounds[1] - lat0) < 0.04 and abs(bounds[3] - lat0) < 0.04
    assert abs(bounds[0] - lon0) < 0.06 and abs(bounds[2] - lon0) < 0.06


def test_service_geojson_is_wgs84_with_a_location_and_local_without():

    from fastapi.testclient import TestClient
    from test_service import FakePipeline, _post

    from superfusion.service.app import create_app
    from superfusion.service.settings import Settings

    with TestClient(create_app(lambda: FakePipeline(), Settings())) as c:
        wait_ready(c)
        geo = _post(c, format="geojson", location="boston-seaport").json()
        local = _post(c, format="geojson").json()
        bad = _post(c, format="geojson", location="atlantis")
    lon, lat = geo["features"][0]["geometry"]["coordinates"][0]
    assert abs(lat - 42.35) < 0.05 and abs(lon + 71.05) < 0.05
    assert geo["features"][0]["properties"]["crs"] == "EPSG:4326"
    assert local["features"][0]["properties"]["crs"] == "local"
    assert abs(local["features"][0]["geometry"]["coordinates"][0][0]) > 100  # map metres (ego pose at 600, 1600)
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "location"
