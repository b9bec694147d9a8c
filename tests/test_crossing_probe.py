"""scripts/crossing_probe.py, the research probe of issue 33: the intensity variants change
what they say and nothing else, the ring column lines up with the reader's points, and a
laser made brighter than its neighbours shows as its gain."""
import importlib.util
import shutil
from pathlib import Path

import numpy as np
import pytest

from superfusion.datasets.nuscenes import DEFAULT_MIN_DISTANCE, NuScenesReader, load_pcd_bin
from superfusion.evaluation.realism import GROUND_Z_M

_SPEC = importlib.util.spec_from_file_location("crossing_probe",
                                               Path(__file__).parents[1] / "scripts" / "crossing_probe.py")
assert _SPEC is not None and _SPEC.loader is not None
probe = importlib.util.module_from_spec(_SPEC)
_SPEC.loader.exec_module(probe)


@pytest.fixture(scope="module")
def reader(sim_small):
    return NuScenesReader(sim_small)


def test_rings_line_up_with_the_points_of_every_sweep(reader):
    tok = reader.sample_tokens()[2]
    pts = reader.points(tok, sweeps=2, skip_missing=True)
    ring = probe.rings_of(reader, tok, 2, DEFAULT_MIN_DISTANCE)
    assert len(ring) == len(pts) and ring.min() >= 0 and ring.max() < 32
    # the key sweep comes first, in file order
    raw = load_pcd_bin(reader.path(reader.key_sample_data(tok, "LIDAR_TOP")))
    raw = raw[~((np.abs(raw[:, 0]) < DEFAULT_MIN_DISTANCE) & (np.abs(raw[:, 1]) < DEFAULT_MIN_DISTANCE))]
    assert np.array_equal(ring[:len(raw)], raw[:, 4].astype(int))


def test_intensity_variants_touch_only_what_they_name(reader):
    f = reader.frame(reader.sample_tokens()[0], sweeps=0)
    p = f.points
    ground = np.abs(p[:, 2]) < GROUND_Z_M
    assert ground.any() and (~ground).any()
    g = probe.with_intensity(f, "ground_median").points
    assert np.array_equal(g[~ground], p[~ground]) and len(np.unique(g[ground, 3])) == 1
    a = probe.with_intensity(f, "above_ground_median").points
    assert np.array_equal(a[ground], p[ground]) and len(np.unique(a[~ground, 3])) == 1
    assert np.array_equal(probe.with_intensity(f, "as_read").points, p)
    d = probe.with_intensity(f, "laser_gain_removed", np.full(len(p), 2.0)).points
    assert np.array_equal(d[:, 3], np.clip(np.round(p[:, 3] / 2), 0, 255))
    for q in (g, a, d):
        assert np.array_equal(q[:, :3], p[:, :3]) and np.array_equal(q[:, 4], p[:, 4])


def test_a_brighter_laser_shows_as_its_gain(reader, tmp_path):
    tokens = reader.sample_tokens()
    plain = probe.laser_gains(reader, tokens)
    assert plain and 0.7 < np.median([g["gain"] for g in plain.values()]) < 1.4  # the simulator's lasers agree
    # the same drive with laser 12's intensities tripled in every key sweep
    root = tmp_path / "bright"
    shutil.copytree(reader.dataroot, root)
    bright = NuScenesReader(root)
    for tok in tokens:
        path = bright.path(bright.key_sample_data(tok, "LIDAR_TOP"))
        raw = load_pcd_bin(path)
        raw[raw[:, 4] == 12, 3] = np.clip(raw[raw[:, 4] == 12, 3] * 3, 0, 255)
        raw.astype(np.float32).tofile(path)
    gains = probe.laser_gains(bright, tokens)
    assert gains[12]["gain"] > 2.2 * plain[12]["gain"]


def test_cell_spread_measures_the_noise_within_a_cell(reader):
    import dataclasses

    f = reader.frame(reader.sample_tokens()[0], sweeps=0)
    p = f.points.copy()
    cell = ((p[:, 0] - 3) / 0.5).astype(int) * 1000 + ((p[:, 1] + 8) / 0.5).astype(int)
    p[:, 3] = cell % 7 + 5  # one intensity per cell: no spread within any
    flat = probe.ground_cell_spread([dataclasses.replace(f, points=p)])
    assert flat["cells"] > 100 and flat["median"] < 1e-9 and flat["p90"] < 1e-9
    rng = np.random.default_rng(0)
    q = p.copy()
    q[:, 3] = np.round(q[:, 3] * np.exp(rng.normal(0, 0.5, len(q))))
    noisy = probe.ground_cell_spread([dataclasses.replace(f, points=q)])
    assert noisy["cells"] == flat["cells"] and 0.25 < noisy["median"] < 0.6


def test_lateral_swap_moves_the_sides_and_changes_only_the_side_ground_it_names(reader):
    toks = reader.sample_tokens()
    real, sim = reader.frame(toks[0], sweeps=0), reader.frame(toks[3], sweeps=0)
    seen: dict[str, np.ndarray] = {}
    calls: list[np.ndarray] = []

    def infer_cells(frame, points) -> int:
        calls.append(points)
        return len(points)

    out = probe.lateral_swap(infer_cells, [real], [sim], half_width=4.0)
    a, b = real.points, sim.points
    ca, cb = np.abs(a[:, 1]) <= 4, np.abs(b[:, 1]) <= 4
    side = a[~ca & (np.abs(a[:, 2]) < GROUND_Z_M)]
    assert out["as_read"] == len(a) and out["other_as_read"] == len(b)
    assert out["other_centre_own_sides"] == cb.sum() + (~ca).sum()
    assert out["own_centre_only"] == ca.sum() and len(side) > 50
    for name, pts in zip(("flat", "jitter", "sparse", "dark", "shuffled", "other_intensity"), calls[-6:]):
        seen[name] = pts[cb.sum():]  # the other frame's centre first, then the changed side ground
        assert np.array_equal(pts[:cb.sum()], b[cb])
    assert out["other_centre_own_ground_sides_sparse"] == cb.sum() + len(side[::2])
    flat, jit = seen["flat"], seen["jitter"]
    for left in (True, False):  # flat: one height a side, x / y / intensity untouched
        m = side[:, 1] > 0 if left else side[:, 1] <= 0
        assert np.ptp(flat[m, 2]) == 0 and np.array_equal(flat[:, [0, 1, 3]], side[:, [0, 1, 3]])
    moved = np.hypot(*(jit[:, :2] - side[:, :2]).T)  # jitter: x / y only, by about 0.5 m a coordinate
    assert np.array_equal(jit[:, 2:], side[:, 2:]) and 0.4 < np.median(moved) < 0.8
    assert np.all(seen["dark"][:, 3] == 0) and np.array_equal(seen["dark"][:, :3], side[:, :3])
    sh = seen["shuffled"]  # the same intensities on the same points, in another order
    assert np.array_equal(sh[:, :3], side[:, :3]) and np.array_equal(np.sort(sh[:, 3]), np.sort(side[:, 3]))
    assert not np.array_equal(sh[:, 3], side[:, 3])
    # other_intensity: the other side ground's intensity values, in this side's rank order
    m = seen["other_intensity"]
    other = b[~cb & (np.abs(b[:, 2]) < GROUND_Z_M)]
    assert np.array_equal(m[:, :3], side[:, :3])
    assert m[:, 3].min() >= other[:, 3].min() and m[:, 3].max() <= other[:, 3].max()
    order = np.argsort(side[:, 3], kind="stable")
    assert np.all(np.diff(m[order, 3]) >= 0)
    assert abs(np.median(m[:, 3]) - np.median(other[:, 3])) <= 1.0


def test_camera_variants_keep_the_image_size_and_change_what_they_say(reader):
    f, g = reader.frame(reader.sample_tokens()[0], sweeps=0), reader.frame(reader.sample_tokens()[3], sweeps=0)
    img = f.image
    other = np.ascontiguousarray(g.image[::2, ::2])  # another size: other_image is resized to this one's
    out = probe.camera_variants(img, other)
    assert set(out) == {*probe.CAMERA_VARIANTS, "other_colours", "other_image"}
    for name, v in out.items():
        assert v.shape == img.shape and v.dtype == np.uint8, name
    gray = out["gray"]
    assert np.array_equal(gray[:, :, 0], gray[:, :, 1]) and np.array_equal(gray[:, :, 1], gray[:, :, 2])
    assert 0.45 < out["half_contrast"].std() / img.std() < 0.55
    assert np.array_equal(out["swap_rb"][:, :, 0], img[:, :, 2]) and np.array_equal(out["swap_rb"][:, :, 1], img[:, :, 1])
    for name, gains in probe.WHITE_BALANCES.items():  # each channel times its gain
        for c in range(3):
            ratio = out[name][:, :, c].astype(float).mean() / max(img[:, :, c].astype(float).mean(), 1e-6)
            assert ratio == pytest.approx(gains[c], abs=0.02), (name, c)
    assert out["blur12"].std() < out["blur4"].std() < img.std()
    matched = out["other_colours"]  # other's values per channel, in this picture's rank order
    for c in range(3):
        assert abs(np.median(matched[:, :, c]) - np.median(other[:, :, c])) <= 1
        order = np.argsort(img[:, :, c].ravel(), kind="stable")
        assert np.all(np.diff(matched[:, :, c].ravel()[order].astype(int)) >= 0)
    assert "other_colours" not in probe.camera_variants(img)


def test_camera_tiles_follow_the_ground_rows(reader):
    f = reader.frame(reader.sample_tokens()[0], sweeps=0)
    rows = [probe.ground_row(f.calibration, d) for d in (5.0, 15.0, 30.0, 60.0, 90.0)]
    assert np.all(np.diff(rows) < 0)  # farther ground lies higher in the picture
    tiles = probe.camera_tiles(f.calibration, f.image.shape)
    H, W = f.image.shape[:2]
    names = [t[0] for t in tiles]
    assert names[:3] == ["0-15 m left", "0-15 m centre", "0-15 m right"] and names[-1] == "above right"
    covered = np.zeros((H, W), int)
    for _, r, c in tiles:
        covered[r, c] += 1
    assert covered.max() == 1  # no pixel in two tiles
    top_of_ground = int(round(rows[-1]))
    assert covered[top_of_ground:].min() == 1 and covered[:top_of_ground].min() == 1  # every pixel in one


def test_the_occlusion_probe_finds_the_tile_that_draws_the_crossings(reader):
    """A stand-in model whose crossing cells are the bright pixels of one patch of road: the
    tile holding that patch, occluded, takes them all; the others take none."""
    from superfusion.runtime.grid import BEVGrid
    from superfusion.runtime.types import CLASSES

    f = reader.frame(reader.sample_tokens()[0], sweeps=0)
    crossing = CLASSES.index("ped_crossing")
    tiles = {name: (r, c) for name, r, c in probe.camera_tiles(f.calibration, f.image.shape)}
    r, c = tiles["15-30 m centre"]
    img = f.image.copy()
    v, u = (r.start + r.stop) // 2, (c.start + c.stop) // 2
    img[v - 3:v + 3, u - 60:u + 60] = 255  # a thin bright bar across the road: a crossing to this model
    f.image = img
    rows, cols = slice(v - 3, v + 3), slice(u - 60, u + 60)

    def class_cells(frame) -> np.ndarray:
        out = np.zeros(len(CLASSES), np.int64)
        out[crossing] = int((frame.image[rows, cols] > 250).all(axis=2).sum())
        return out

    got = probe.camera_probe(class_cells, [f])
    base = got["crossing_cells"]["as_read"]
    assert base == 720 and got["crossing_cells"]["blur12"] == 0
    drops = {k: base - n for k, n in got["tile_occluded_crossing_cells"].items()}
    assert drops.pop("15-30 m centre") == base and set(drops.values()) == {0}
    sem = np.zeros(BEVGrid(0.5).shape, np.int64)
    sem[20:40, 40:60] = crossing  # 20-30 m ahead, |y| < 5 m: drawn onto the road in blue
    picture = probe.camera_picture(f, sem, BEVGrid(0.5), crossing, got["tile_occluded_crossing_cells"], base)
    assert picture.shape[1] == 800 and picture.dtype == np.uint8
    blue = (picture[:, :, 0] > 200) & (picture[:, :, 2] < 60)
    assert blue.sum() > 100


def test_horizon_variants_change_one_side_of_the_cut_only(reader):
    f, g = reader.frame(reader.sample_tokens()[0], sweeps=0), reader.frame(reader.sample_tokens()[3], sweeps=0)
    cut = int(np.ceil(probe.ground_row(f.calibration, 90.0)))
    assert 0 < cut < f.image.shape[0]
    out = probe.horizon_variants(f, g.image)
    assert set(out) == {"above_blurred", "above_from_other", "below_from_other", "gray_above", "gray_below"}
    for name, side in (("gray_above", slice(0, cut)), ("gray_below", slice(cut, None))):
        v = out[name]
        assert np.array_equal(v[side][:, :, 0], v[side][:, :, 2])  # no colour on its side
        rest = slice(cut, None) if side.start == 0 else slice(0, cut)
        assert np.array_equal(v[rest], f.image[rest])  # the other side as read
    img, other = f.image, g.image
    blurred, above, below = out["above_blurred"], out["above_from_other"], out["below_from_other"]
    assert np.array_equal(blurred[cut:], img[cut:]) and not np.array_equal(blurred[:cut], img[:cut])
    assert np.array_equal(above[:cut], other[:cut]) and np.array_equal(above[cut:], img[cut:])
    assert np.array_equal(below[cut:], other[cut:]) and np.array_equal(below[:cut], img[:cut])
    assert set(probe.horizon_variants(f)) == {"above_blurred", "gray_above", "gray_below"}


def test_lift_without_leaves_out_exactly_the_dropped_frustum_points(sim_small):
    """``lift_without``: the kept points keep their cells and order, the dropped ones reach no cell,
    and dropping nothing gives the same arrays; ``upward_rows`` marks whole image rows, the top ones."""
    from superfusion.datasets.nuscenes import NuScenesReader
    from superfusion.runtime.config import preset
    from superfusion.runtime.inputs import network_inputs
    from superfusion.runtime.preprocess import network_image

    cfg = preset("long")
    f = NuScenesReader(sim_small).frame(NuScenesReader(sim_small).sample_tokens()[0], sweeps=0)
    image, K = network_image(f.image, f.calibration.intrinsics, cfg.image_size, cfg.image_crop)
    T = f.calibration.cam_to_ego
    inputs = network_inputs([(image, K, T, np.zeros((0, 5), np.float32))], cfg)

    def cells(x):  # each lifted point's BEV cell
        n = len(x["frustum_bounds"]) - 1
        of_seg = np.empty(n, np.int64)
        used = np.flatnonzero(x["frustum_cell_map"] < n)
        of_seg[x["frustum_cell_map"][used]] = used
        return dict(zip(x["frustum_depth_index"].tolist(), np.repeat(of_seg, np.diff(x["frustum_bounds"])).tolist()))

    same = probe.lift_without(inputs, np.zeros(cfg.n_depth_bins * cfg.feature_size[0] * cfg.feature_size[1], bool))
    for k in ("frustum_depth_index", "frustum_feature_index", "frustum_bounds", "frustum_cell_map"):
        assert np.array_equal(same[k], inputs[k]), k
    up = probe.upward_rows(K, T, cfg)
    rows = up.reshape(cfg.n_depth_bins, *cfg.feature_size)[0].all(axis=1)
    assert rows[0] and not rows[-1] and np.all(np.diff(rows.astype(int)) <= 0)  # the top rows, then none
    out = probe.lift_without(inputs, up)
    before, after = cells(inputs), cells(out)
    assert set(after) == {d for d in before if not up[d]} and len(after) < len(before)
    assert all(after[d] == before[d] for d in after)
    hw = cfg.feature_size[0] * cfg.feature_size[1]
    assert np.array_equal(out["frustum_feature_index"], out["frustum_depth_index"] % hw)


def _load_script(name: str):
    spec = importlib.util.spec_from_file_location(name, Path(__file__).parents[1] / "scripts" / f"{name}.py")
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_crossing_cue_sees_a_line_across_the_view_in_the_ego_frame_and_counts_physics_15_bare_junctions():
    """scripts/crossing_cue.py: a divider 30 m ahead running across the view is "across"; the
    same line seen with the car turned 90 degrees runs along the view and is not; a crossing
    counts only inside the 5-90 m box ahead. On placed worlds, physics 13 shows every line
    across with a crossing, and physics 15's bare junctions break that."""
    from types import SimpleNamespace

    from shapely.geometry import LineString, Polygon

    cue = _load_script("crossing_cue")
    line = LineString([(30.0, -10.0), (30.0, 10.0)])
    behind = Polygon([(-20, -5), (-16, -5), (-16, 5), (-20, 5)])

    def world(yaw, crossings):
        return SimpleNamespace(ego_pose=lambda t: (0.0, 0.0, yaw), lane_dividers=[line], road_dividers=[],
                               ped_crossings=crossings)

    assert cue.frame_cues(world(0.0, [behind]), 0.0) == (False, True)
    assert cue.frame_cues(world(np.pi / 2, []), 0.0) == (False, False)  # now x = 30 m is 30 m to the right
    ahead = Polygon([(40, -5), (44, -5), (44, 5), (40, 5)])
    assert cue.frame_cues(world(0.0, [ahead]), 0.0) == (True, True)
    n13, n15 = (cue.count(seed=100, scenes=4, samples=10, physics=p) for p in (13, 15))
    assert n13["frames"] == n15["frames"] == 40 and n13["divider_across"] == n15["divider_across"] > 0
    assert n13["divider_across_with_crossing"] == n13["divider_across"]
    assert n15["crossing_ahead"] < n13["crossing_ahead"]
