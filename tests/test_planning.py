"""Planning success: DWA on a map, goals 30-90 m ahead, failure on crossing a GT boundary."""
import numpy as np
import pytest
from shapely.geometry import LineString, box

from superfusion.evaluation.planning import (
    DWAConfig,
    combine,
    drivable_mask,
    planning_success,
    sample_goals,
)
from superfusion.evaluation.synthetic import LAYOUTS
from superfusion.runtime.grid import BEVGrid
from superfusion.runtime.types import MapElement

N_GOALS = 12


def near_half(elements, xmax=45.0):
    """The map with everything beyond ``xmax`` metres removed."""
    out = []
    for e in elements:
        g = LineString(e.points).intersection(box(-1.0, -20.0, xmax, 20.0))
        for part in getattr(g, "geoms", [g]):
            if not part.is_empty and part.length > 0:
                out.append(MapElement(e.cls, np.asarray(part.coords)))
    return out


@pytest.fixture(scope="module")
def results():
    gt_runs, cut_runs = {}, {}
    for name, make in LAYOUTS.items():
        gt = make()
        gt_runs[name] = planning_success(gt, gt, n_goals=N_GOALS, seed=1)
        cut_runs[name] = planning_success(near_half(gt), gt, n_goals=N_GOALS, seed=1)
    return gt_runs, cut_runs


def test_gt_map_succeeds_on_nearly_all_goals(results):
    gt_runs, _ = results
    total = combine(list(gt_runs.values()))
    assert total["n_goals"] == N_GOALS * len(LAYOUTS)
    assert total["success_rate"] >= 0.95, {k: r["outcomes"] for k, r in gt_runs.items()}


def test_map_without_its_far_half_succeeds_less_often(results):
    gt_runs, cut_runs = results
    gt_rate = combine(list(gt_runs.values()))["success_rate"]
    cut_rate = combine(list(cut_runs.values()))["success_rate"]
    assert cut_rate <= gt_rate - 0.05
    # at the L-shaped corner, goals round the corner need the far map
    assert cut_runs["corner"]["success_rate"] <= gt_runs["corner"]["success_rate"] - 0.15
    assert cut_runs["corner"]["outcomes"]["crossed"] > 0


def test_goals_are_drivable_and_30_to_90_m_ahead():
    gt = LAYOUTS["corner"]()
    grid = BEVGrid(0.25)
    goals = sample_goals(gt, grid, 50, seed=0)
    assert len(goals) == 50
    assert np.all((goals[:, 0] >= 30) & (goals[:, 0] < 90))
    free = drivable_mask(gt, grid)
    r, c = grid.cell_index(goals)
    assert np.all(free[r, c])
    # off the road (beside the straight part) is not drivable
    r, c = grid.cell_index(np.array([[30.0, 10.0], [30.0, 0.0]]))
    assert not free[r[0], c[0]] and free[r[1], c[1]]
    assert np.array_equal(goals, sample_goals(gt, grid, 50, seed=0))


def test_deterministic_and_reports_paths():
    gt = LAYOUTS["intersection"]()
    a = planning_success(gt, gt, n_goals=4, seed=3, return_paths=True)
    b = planning_success(gt, gt, n_goals=4, seed=3, return_paths=True)
    assert a["per_goal"] == b["per_goal"] and a["goals"] == b["goals"]
    for p, q, goal in zip(a["paths"], b["paths"], a["goals"]):
        assert np.array_equal(p, q)
        assert np.allclose(p[0], [0.5, 0.0])
        assert np.hypot(*(p[-1] - goal)) <= DWAConfig().goal_tol_m + DWAConfig().v_max * DWAConfig().dt


def test_no_map_means_straight_to_the_goal_and_crossing_counts_as_failure():
    gt = LAYOUTS["corner"]()
    r = planning_success([], gt, n_goals=N_GOALS, seed=1)
    assert r["outcomes"]["crossed"] > 0
    assert r["n_success"] + sum(v for k, v in r["outcomes"].items() if k != "success") == r["n_goals"]


def test_frame_without_boundaries_has_goals_and_succeeds():
    gt = [MapElement(1, [[0.5, 0.0], [89.0, 0.0]])]  # a divider only: everything drivable
    r = planning_success(gt, gt, n_goals=3, seed=0)
    assert r["n_goals"] == 3 and r["success_rate"] == 1.0


def test_map_dependent_goals_rank_maps_where_driving_straight_would_not(results):
    gt_runs, cut_runs = results
    gt, cut = combine(list(gt_runs.values())), combine(list(cut_runs.values()))
    assert gt["n_map_dependent"] == cut["n_map_dependent"] > 0  # same goals, same empty-map runs
    assert gt["success_rate_map_dependent"] >= 0.9
    assert cut["success_rate_map_dependent"] <= gt["success_rate_map_dependent"] - 0.2
    # an empty map fails every map-dependent goal, by definition
    layout = LAYOUTS["corner"]()
    empty = planning_success([], layout, n_goals=N_GOALS, seed=1)
    assert empty["n_map_dependent"] > 0 and empty["success_rate_map_dependent"] == 0.0
    assert empty["n_success"] == N_GOALS - empty["n_map_dependent"]
    print({k: (r["n_map_dependent"], r["success_rate_map_dependent"]) for k, r in gt_runs.items()},
          cut["success_rate_map_dependent"])
