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
