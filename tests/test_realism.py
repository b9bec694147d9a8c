"""`superfusion realism`: the statistics mean what they say, and the report runs."""
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from superfusion.cli.main import main
from superfusion.evaluation.realism import (
    ROWS,
    SCENE_MIN_FRAMES,
    Row,
    bootstrap_intervals,
    cell_spreads,
    compare,
    ground_plane,
    jpeg_quality,
    noise_sigma,
    road_rows,
    road_saturation,
    scene_markdown,
    scene_picture,
    scene_spreads,
    scene_table,
    side_bright_arcs,
    side_ground_intensity,
    verdict,
    within_noise,
)
from superfusion.evaluation.realism import markdown as realism_markdown
from superfusion.evaluation.realism import markdown_multi as realism_markdown_multi

REAL = Path(__file__).resolve().parents[2] / "shared" / "real-nuscenes"


@pytest.mark.parametrize("q", [60, 80, 90, 95])
def test_jpeg_quality_is_read_from_the_quantisation_table(q):
    img = np.random.default_rng(0).integers(0, 255, (64, 96, 3), np.uint8)
    data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, q])[1].tobytes()
    assert jpeg_quality(data) == q
    assert np.isnan(jpeg_quality(cv2.imencode(".png", img)[1].tobytes()))


def test_noise_and_ground_plane_estimates():
    rng = np.random.default_rng(1)
    flat = np.full((200, 300), 120.0)
    for sigma in (0.5, 3.0):
        assert noise_sigma(flat + rng.normal(0, sigma, flat.shape)) == pytest.approx(sigma, rel=0.15)
    x, y = rng.uniform(5, 25, 2000), rng.uniform(-10, 10, 2000)
    z = np.tan(np.radians(1.0)) * x - np.tan(np.radians(0.5)) * y + rng.normal(0, 0.01, 2000)
    pitch, roll = ground_plane(np.c_[x, y, z])
    assert pitch == pytest.approx(1.0, abs=0.05) and roll == pytest.approx(-0.5, abs=0.05)
    # a raised sidewalk on one side and low objects ahead (15 % of the points within 0.5 m of
    # the ground) tilt the plain least-squares plane, not the refitted one
    side = rng.uniform(5, 25, 200), rng.uniform(6, 10, 200)
    obj = rng.uniform(18, 25, 150), rng.uniform(-3, 3, 150)
    xc = np.r_[x, side[0], obj[0]]
    yc = np.r_[y, side[1], obj[1]]
    zc = np.tan(np.radians(0.3)) * xc - np.tan(np.radians(0.5)) * yc + rng.normal(0, 0.01, len(xc))
    zc[2000:2200] += 0.15
    zc[2200:] += rng.uniform(0.1, 0.3, 150)
    cloud = np.c_[xc, yc, zc]
    plain, refit = ground_plane(cloud, refits=0), ground_plane(cloud)
    assert abs(plain[0] - 0.3) > 0.1 and abs(plain[1] + 0.5) > 0.1
    assert refit[0] == pytest.approx(0.3, abs=0.03) and refit[1] == pytest.approx(-0.5, abs=0.03)


def test_within_scene_spreads_leave_out_the_differences_between_scenes():
    """Two scenes tilted 1 degree apart, each varying +-0.2 degrees: the spread over all the
    frames is the tilt between the scenes, the within-scene spread is each scene's own; scenes
    with fewer than SCENE_MIN_FRAMES frames have no spread (NaN) but their span."""
    scene_of, stamps, frames = [], [], []
    for k, (name, offset, n) in enumerate((("a", 0.0, 10), ("b", 1.0, 10), ("c", 5.0, SCENE_MIN_FRAMES - 1))):
        for i, wobble in enumerate(np.linspace(-0.2, 0.2, n)):
            scene_of.append(name)
            stamps.append(k * 10**8 + i * 500_000)
            frames.append({"pitch_deg": offset + wobble, "roll_deg": -offset})
    per = scene_spreads(scene_of, stamps, frames)
    assert len(per) == 3 and [round(p[0], 1) for p in per] == [4.5, 4.5, 1.5]
    assert all(p[1] == pytest.approx(0.32) and p[2] == 0.0 for p in per[:2])  # p90 - p10 of the +-0.2 ramp
    assert np.isnan(per[2][1]) and np.isnan(per[2][2])
    frames[0]["roll_deg"] = float("nan")  # one frame without a ground fit still leaves 9 of 10
    assert scene_spreads(scene_of, stamps, frames)[0][2] == 0.0


def test_the_real_value_is_placed_among_the_simulated_scenes():
    """scene_table: per judged row the scenes' min / median / max, the share of scenes below
    the real value (ties half) and whether it lies inside their range; scenes without a
    value (NaN) are left out of that row; info, flag and JPEG rows are not placed."""
    scenes = [{"lidar_valid": v, "pitch_scene_spread_deg": p} for v, p in
              ((10.0, 0.2), (20.0, float("nan")), (30.0, 0.4), (40.0, 0.6))]
    real = {"lidar_valid": 30.0, "pitch_scene_spread_deg": 0.9}
    rows = {r["key"]: r for r in scene_table(real, scenes)}
    assert set(rows) == {r.key for r in ROWS if r.kind in ("ratio", "sparse")}
    v = rows["lidar_valid"]
    assert (v["n"], v["min"], v["median"], v["max"], v["rank"], v["place"]) == (4, 10.0, 25.0, 40.0, 0.625, "inside")
    p = rows["pitch_scene_spread_deg"]
    assert (p["n"], p["rank"], p["place"]) == (3, 1.0, "above")
    assert rows["saturation"]["place"] == "n/a" and rows["saturation"]["n"] == 0  # no scene has it
    md = scene_markdown(list(rows.values()), 4)
    assert "| 62 % | inside |" in md and md.rstrip().endswith("| 1 of 2 |")
    img = scene_picture(list(rows.values()), scenes)
    assert img.ndim == 3 and img.shape[0] > 26 * len(rows) and (img < 128).any()


def test_verdicts_follow_the_bands():
    assert verdict(Row("a", "a"), 100, 140)[1] == "ok" and verdict(Row("a", "a"), 100, 160)[1] == "FAIL"
    assert verdict(Row("a", "a", "sparse"), 10, 19)[1] == "ok" and verdict(Row("a", "a", "sparse"), 10, 21)[1] == "FAIL"
    assert verdict(Row("q", "q", "jpeg"), 80, 86)[1] == "ok" and verdict(Row("q", "q", "jpeg"), 80, 90)[1] == "FAIL"
    assert verdict(Row("i", "i", "flag"), True, False)[1] == "FAIL"
    rows = compare({r.key: 1.0 for r in ROWS}, {r.key: 1.0 for r in ROWS})
    assert len(rows) == len(ROWS) and all(r["verdict"] in ("ok", "-") for r in rows)


def test_bootstrap_intervals_resample_each_scene_in_blocks():
    """The real value's interval: it holds the point value, it is narrower than the data's
    range, it is the same for the same seed, a constant gives a point; and resamples keep
    every scene's frame count (two scenes of constant roll 0 and 1, as many frames each:
    the all-frames roll spread is 1 in every resample, where resampling frames across
    scenes would move it)."""
    n = 40
    scene_of = ["a"] * n + ["b"] * n
    stamps = [i * 500_000 for i in range(n)] + [10**9 + i * 500_000 for i in range(n)]
    rng = np.random.default_rng(3)
    frames = [{"lidar_valid": float(i % n), "saturation": 7.0, "pitch_deg": float(rng.normal(0, 0.3)),
               "roll_deg": float(i >= n), "intensity_integer": True} for i in range(2 * n)]
    iv = bootstrap_intervals(frames, scene_of, stamps, reps=300, seed=1)
    lo, hi = iv["lidar_valid"]
    assert lo < 19.5 < hi and hi - lo < 39 / 2
    assert iv["saturation"] == [7.0, 7.0] and "intensity_integer" not in iv
    assert iv["roll_spread_deg"] == [1.0, 1.0]
    assert iv["roll_scene_spread_deg"] == [0.0, 0.0] and iv["pitch_scene_spread_deg"][0] > 0
    assert bootstrap_intervals(frames, scene_of, stamps, reps=300, seed=1) == iv
    assert bootstrap_intervals([], [], []) == {}


def test_a_miss_within_the_real_noise_is_told_apart():
    """A row out of its band is marked "within the real noise" when the simulated value lies
    inside the band around the real interval, and not when it lies beyond that too; the
    tables show the interval and count both."""
    row = Row("lidar_valid", "valid points")
    assert within_noise(row, [0.8, 1.4], 2.05) and not within_noise(row, [0.8, 1.4], 2.2)
    assert within_noise(Row("x", "x", "sparse"), [0.0, 2.0], 0.0) and not within_noise(Row("j", "j", "jpeg"), [1, 1], 1)
    real = {r.key: 1.0 for r in ROWS}
    real["intervals"] = {"lidar_valid": [0.8, 1.4], "saturation": [0.9, 1.1]}
    near = {**{r.key: 1.0 for r in ROWS}, "lidar_valid": 1.8, "saturation": 2.0}
    rows = {r["key"]: r for r in compare(real, near)}
    assert rows["lidar_valid"]["verdict"] == "FAIL" and rows["lidar_valid"]["noise"] is True
    assert rows["saturation"]["verdict"] == "FAIL" and rows["saturation"]["noise"] is False
    assert rows["noise_sigma"].get("real_interval") is None  # no interval given: no column value
    md = realism_markdown(list(rows.values()))
    assert "real 90 % interval" in md and "| 0.8-1.4 | 1.8 | 1.8 | FAIL (within the real noise) |" in md
    far = "| points at x 60-90 m, \\|y\\| < 15 m, any height |"  # a label's pipes escaped: one cell
    assert far in md and all(line.count(" | ") == md.splitlines()[0].count(" | ") for line in md.splitlines()
                             if line.startswith("| points at x 60-90 m"))
    multi = realism_markdown_multi([("a", list(rows.values())), ("b", compare(real, {r.key: 1.0 for r in ROWS}))])
    n = len(ROWS)
    assert f"| rows within their bands | | | {n - 2} of {n} | | | {n} of {n} |" in multi
    assert f"| the same, or within the real noise | | | {n - 1} of {n} | | | {n} of {n} |" in multi


def test_report_runs_on_two_dataroots_and_writes_table_and_pictures(sim_small, tmp_path, capsys):
    real = REAL if (REAL / "v1.0-mini" / "sample.json").is_file() else sim_small
    assert main(["realism", "--real", str(real), "--sim", str(sim_small), "--frames", "3",
                 "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "| statistic |" in text and "rows within their bands" in text
    res = json.loads((tmp_path / "realism.json").read_text())
    assert res["real"]["frames"] == 3 and len(res["rows"]) == len(ROWS)
    valid = next(r for r in res["rows"] if r["key"] == "lidar_valid")  # the real value's bootstrap interval
    assert valid["real_interval"][0] <= valid["real"] <= valid["real_interval"][1] and "real 90 % interval" in text
    assert len(res["sim"]["ring_counts"]) == 32 and len(res["sim"]["range_hist"]) == 10
    assert res["sim"]["scenes"] == 1 and res["sim"]["roll_scene_spread_deg"] is None  # 3 frames < 5: no data
    assert res["real"]["scenes"] == 1 and res["real"]["scene_seconds"] > 0
    if real == REAL:  # 3 frames over the real 20 s scene, 3 over the simulated 3 s one
        assert "note: simulated's scenes span" in text and "key frames a scene" in text
    for name in ("realism.md", "realism_bev.png", "realism_camera.jpg"):
        assert (tmp_path / name).stat().st_size > 1000
    assert not (tmp_path / "realism_scenes.md").exists() and "scene_table" not in res  # only with --per-scene


def test_per_scene_report_pools_the_scenes_of_every_dataroot(sim_small, tmp_path, capsys):
    """--per-scene: the scenes of both --sim dataroots pooled (the same world twice: two
    scenes with equal values, so the real value equal to them sits inside at rank 50 %)
    and written as a table and a picture; scenes too short for spreads are named."""
    assert main(["realism", "--real", str(sim_small), "--sim", str(sim_small), str(sim_small), "--names", "a", "b",
                 "--frames", "4", "--per-scene", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "the real scene among the 2 simulated scenes" in text and "fewer than 5 of the compared key frames" in text
    res = json.loads((tmp_path / "realism.json").read_text())
    st = res["scene_table"]
    assert [sc["frames"] for sc in st["scenes"]] == [4, 4] and "scene_summaries" not in res["sim"]
    lidar = next(r for r in st["rows"] if r["key"] == "lidar_valid")
    assert lidar["n"] == 2 and lidar["place"] == "inside" and lidar["rank"] == 0.5
    spread = next(r for r in st["rows"] if r["key"] == "pitch_scene_spread_deg")
    assert spread["n"] == 0 and spread["place"] == "n/a"  # 4 frames a scene: no within-scene spread
    assert "real inside the 2 simulated scenes' range" in (tmp_path / "realism_scenes.md").read_text()
    assert cv2.imread(str(tmp_path / "realism_scenes.png")) is not None


def test_report_compares_several_simulators_in_one_table(sim_small, tmp_path, capsys):
    real = REAL if (REAL / "v1.0-mini" / "sample.json").is_file() else sim_small
    assert main(["realism", "--real", str(real), "--sim", str(sim_small), str(sim_small), "--names", "old", "new",
                 "--frames", "2", "--out", str(tmp_path)]) == 0
    text = capsys.readouterr().out
    assert "| old | old/real | verdict | new | new/real | verdict |" in text
    res = json.loads((tmp_path / "realism.json").read_text())
    assert [s["name"] for s in res["sims"]] == ["old", "new"]
    md = (tmp_path / "realism.md").read_text()
    assert md.count("\n| ") >= len(ROWS) + 1 and "rows within their bands" in md


def test_camera_strips_outline_the_measured_road_bands(sim_small):
    """The camera picture outlines the three road bands whose marking contrast the table
    measures, in their colours, and leaves the image it was given unchanged."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.evaluation.realism import _BAND_COLOURS, _draw_road_bands

    r = NuScenesReader(sim_small, "v1.0-mini")
    t = r.sample_tokens()[0]
    im = cv2.imread(str(r.path(r.key_sample_data(t, "CAM_FRONT"))))
    before = im.copy()
    out = _draw_road_bands(im, r.calibration(t))
    assert np.array_equal(im, before) and out.shape == im.shape
    for col in _BAND_COLOURS:
        assert (np.abs(out.astype(int) - np.array(col)).max(axis=2) < 40).sum() > 50


def test_report_names_must_match_the_dataroots(sim_small, capsys):
    assert main(["realism", "--real", str(sim_small), "--sim", str(sim_small), "--names", "a", "b",
                 "--frames", "1"]) != 0
    assert "--names" in capsys.readouterr().err


def test_simulated_scenes_can_be_matched_to_the_real_scenes_weather(sim_small, capsys):
    """--sim-weather keeps the simulated scenes of the named weathers (the real scene is one
    sunny day; a dusk world measured against it fails its camera rows for that alone); a
    weather no scene has is an error naming the option."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.evaluation.realism import dataset_stats

    r = NuScenesReader(sim_small, "v1.0-mini")
    weather = r.scene_of(r.sample_tokens()[0])["description"].split(", ")[1]  # "simulated, <weather>, seed N"
    st = dataset_stats(sim_small, max_frames=2, weather=[weather.upper()])
    assert st["frames"] == 2 and st["weather"] == [weather]
    other = "dusk" if weather != "dusk" else "clear"
    assert main(["realism", "--real", str(sim_small), "--sim", str(sim_small), "--sim-weather", other,
                 "--frames", "1"]) != 0
    err = capsys.readouterr().err
    assert "--sim-weather" in err and other in err


def test_road_cell_spread_is_the_noise_within_a_cell_of_the_ground():
    """The `road_cell_spread` row's measure: per 0.5 m cell of the ground ahead (|z| < 0.25 m,
    x 3-30 m, |y| < 8 m) with 3+ returns, the std of log(1 + intensity); returns off the ground
    or out of that box do not count."""
    rng = np.random.default_rng(0)
    n = 20000
    ego = np.c_[rng.uniform(3, 30, n), rng.uniform(-8, 8, n), rng.normal(0, 0.05, n)]
    patch = np.floor(ego[:, 0] / 0.5) * 7 + np.floor(ego[:, 1] / 0.5)
    calm = 5 + (patch % 11)  # one intensity per cell, varied between cells
    assert len(cell_spreads(ego, calm)) > 1000 and np.all(cell_spreads(ego, calm) < 1e-12)
    noisy = np.round(calm * np.exp(rng.normal(0, 0.55, n)))
    assert 0.3 < np.median(cell_spreads(ego, noisy)) < 0.6
    off = ego.copy()
    off[:, 2] += 1.0  # the same returns a metre up: none is ground
    assert len(cell_spreads(off, noisy)) == 0
    far = ego.copy()
    far[:, 0] += 40
    assert len(cell_spreads(far, noisy)) == 0


def test_side_ground_rows_read_the_ground_beside_the_road_only():
    rng = np.random.default_rng(0)
    n = 400
    x = rng.uniform(3.5, 29.5, n)
    bands = {"road": (0.0, 3.9, 7.0), "near": (4.1, 7.9, 12.0), "far": (8.1, 15.9, 4.0), "beyond": (16.1, 30.0, 50.0)}
    pts, inten = [], []
    for lo, hi, val in bands.values():
        y = rng.uniform(lo, hi, n) * rng.choice([-1, 1], n)
        pts.append(np.c_[x, y, rng.uniform(-0.2, 0.2, n)])
        inten.append(np.full(n, val))
    # a wall beside the road (above the ground) and returns behind the car do not count
    pts += [np.c_[x, np.full(n, 6.0), np.full(n, 1.5)], np.c_[-x, np.full(n, 6.0), np.zeros(n)]]
    inten += [np.full(n, 99.0), np.full(n, 99.0)]
    out = side_ground_intensity(np.concatenate(pts), np.concatenate(inten))
    assert out == {"side_ground_intensity_4_8": 12.0, "side_ground_intensity_8_16": 4.0}
    assert {r.key for r in ROWS} >= set(out)
    # too few returns in a band: no value for it, not a median of three points
    few = side_ground_intensity(np.array([[10.0, 5.0, 0.0]] * 3), np.full(3, 9.0))
    assert np.isnan(few["side_ground_intensity_4_8"]) and np.isnan(few["side_ground_intensity_8_16"])


def test_side_bright_arcs_counts_the_bright_side_ground_in_long_runs_along_a_ring():
    """Ring 0 holds a bright 3 m arc beside the road, ring 1 bright returns one by one between
    dark ones, ring 2 a bright 1 m arc: only ring 0's returns are in arcs of 2 m or more. Returns
    on the road, above the ground or behind the car do not count, and a dark return ends a run."""
    rows, inten, ring = [], [], []

    def arc(k, y, x0, x1, n, values):
        x = np.linspace(x0, x1, n)
        rows.append(np.c_[x, np.full(n, y), np.zeros(n)])
        inten.append(np.asarray(values, float))
        ring.append(np.full(n, k))

    arc(0, 6.0, 10.0, 13.0, 31, [40] * 31)  # 3 m bright: 31 returns in one arc
    arc(1, 9.0, 10.0, 13.0, 31, [40 if i % 2 else 5 for i in range(31)])  # 15 bright, none in a run
    arc(2, -5.0, 20.0, 21.0, 11, [50] * 11)  # 1 m bright: too short
    arc(3, 2.0, 10.0, 14.0, 41, [90] * 41)  # on the road: not counted
    rows.append(np.c_[np.linspace(10, 14, 20), np.full(20, 6.0), np.full(20, 1.5)])  # a wall
    inten.append(np.full(20, 99.0))
    ring.append(np.full(20, 4))
    ego, it, rg = np.concatenate(rows), np.concatenate(inten), np.concatenate(ring)
    az = np.arctan2(ego[:, 1], ego[:, 0])
    assert side_bright_arcs(ego, it, rg, az) == pytest.approx(31 / (31 + 15 + 11))
    # the same returns in any order give the same share (runs follow the ring and the azimuth)
    perm = np.random.default_rng(0).permutation(len(it))
    assert side_bright_arcs(ego[perm], it[perm], rg[perm], az[perm]) == pytest.approx(31 / 57)
    # too few bright returns: no value
    assert np.isnan(side_bright_arcs(ego[:5], it[:5], rg[:5], az[:5]))
    assert "side_bright_arcs_2m" in {r.key for r in ROWS}


def test_road_colour_row_reads_the_tint_of_the_road_band():
    """The road's colour row: a colourless grey road reads 0, a warm grey one (the real scene's
    asphalt, about R 142 G 136 B 129) about 23, whatever lies outside the road band."""
    K = np.array([[1266.4, 0, 816.3], [0, 1266.4, 491.5], [0, 0, 1.0]])
    cam_to_ego = np.array([[0, 0, 1, 1.7], [-1, 0, 0, 0], [0, -1, 0, 1.5], [0, 0, 0, 1.0]])
    m = road_rows(K, cam_to_ego, (1600, 900), 10.0, 30.0)
    assert m is not None and m[600:700, 700:900].any() and not m[:450].any()
    for rgb, want in (((128, 128, 128), 0.0), ((142, 136, 129), 23.0)):
        img = np.zeros((900, 1600, 3), np.uint8)
        img[:] = (0, 200, 0)  # green outside the road band
        img[m] = rgb
        hsv = cv2.cvtColor(img, cv2.COLOR_RGB2HSV)
        assert road_saturation(hsv, m) == pytest.approx(want, abs=1.0)
