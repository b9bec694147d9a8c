"""Planning success on a generated map (the paper's Table VI), with a DWA planner.

For one frame (ego metres, x forward, y left):
1. Goals: points 30-90 m ahead that are drivable in the GROUND TRUTH: the free space
   reachable from the ego (flood fill) when the GT boundaries are walls, at least
   ``goal_clearance_m`` from any GT boundary; ``n_goals`` of them drawn with a seeded
   generator (deterministic).
2. The dynamic window approach plans on the PREDICTED map: its boundary elements are
   the obstacles (dividers and ped crossings are not). The vehicle starts at x = 0.5 m,
   y = 0, heading +x, at ``v0``; each step it samples (v, yaw rate) in the window its
   acceleration limits allow, rolls each pair out for ``horizon_s``, drops rollouts that
   come closer than ``robot_radius_m`` to a predicted boundary, and takes the cheapest
   (distance of the rollout's end to the goal + clearance + speed terms).
3. Success iff the executed path reaches the goal (within ``goal_tol_m``) and the path
   crosses no GT boundary. Failures are "crossed" (reached, but through a GT boundary;
   or crossed on the way before getting stuck), "no_path" (every rollout collides) and
   "timeout".
4. Map-dependent goals: most goals on a gently curving road are reached by driving
   straight at them, with no map at all (an early model's near-empty map scored 94 %).
   Each goal is therefore also planned on an EMPTY map; the goals that fail there are
   the ones that need a map, and ``success_rate_map_dependent`` (success on those only)
   is the number that ranks maps. ``success_rate`` over all goals is kept for the
   paper's Table VI layout.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass

import cv2
import numpy as np
from shapely.geometry import LineString, MultiLineString

from superfusion.datasets.rasterize import draw_polylines
from superfusion.runtime.grid import INTERVALS_M, X_RANGE, BEVGrid
from superfusion.runtime.types import CLASS_IDS, MapElement

BOUNDARY = CLASS_IDS["boundary"]


@dataclass(frozen=True)
class DWAConfig:
    """Vehicle and planner parameters (metres, seconds, radians)."""

    v_max: float = 8.0
    v0: float = 5.0
    a_max: float = 4.0
    w_max: float = 1.0
    dw_max: float = 2.5
    dt: float = 0.2
    horizon_s: float = 2.0
    n_v: int = 6
    n_w: int = 21
    robot_radius_m: float = 1.0
    goal_tol_m: float = 1.5
    max_time_s: float = 40.0
    w_goal: float = 1.0
    w_clear: float = 2.0
    w_speed: float = 0.1


def _boundaries(elements: list[MapElement]) -> list[np.ndarray]:
    return [e.points for e in elements if e.cls == BOUNDARY and len(e.points) >= 2]


def clearance_map(elements: list[MapElement], grid: BEVGrid, thickness_px: int = 1) -> np.ndarray:
    """(H, W) float32 distance in metres from each cell centre to the nearest boundary
    element drawn on ``grid`` (large where there is none)."""
    H, W = grid.shape
    walls = np.zeros((H, W), np.uint8)
    draw_polylines(walls, grid, _boundaries(elements), [1] * len(_boundaries(elements)), thickness_px)
    if not walls.any():
        return np.full((H, W), 1e3, np.float32)
    d = cv2.distanceTransform((1 - walls).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return d * np.float32(grid.resolution)


def drivable_mask(gt_elements: list[MapElement], grid: BEVGrid, start=(0.5, 0.0)) -> np.ndarray:
    """(H, W) bool: cells reachable from ``start`` (ego metres) without crossing a GT
    boundary (drawn 3 cells thick so the 0.2 m clipping gaps at the patch edge close)."""
    H, W = grid.shape
    walls = np.zeros((H, W), np.uint8)
    b = _boundaries(gt_elements)
    draw_polylines(walls, grid, b, [1] * len(b), 3)
    r, c = grid.cell_index(np.asarray([start], float))
    if r[0] < 0 or walls[r[0], c[0]]:
        return np.zeros((H, W), bool)
    ff = walls.copy()
    mask = np.zeros((H + 2, W + 2), np.uint8)
    cv2.floodFill(ff, mask, (int(c[0]), int(r[0])), 2, flags=4)
    return ff == 2


def sample_goals(gt_elements: list[MapElement], grid: BEVGrid, n_goals: int, seed: int = 0,
                 x_range=(INTERVALS_M[1], X_RANGE[1]), goal_clearance_m: float = 2.0) -> np.ndarray:
    """(n, 2) goals in ego metres (fewer if fewer cells qualify), see the module doc."""
    free = drivable_mask(gt_elements, grid)
    clear = clearance_map(gt_elements, grid)
    H, W = grid.shape
    xy = grid.pixel_to_ego(np.stack(np.meshgrid(np.arange(W), np.arange(H)), -1).reshape(-1, 2)).reshape(H, W, 2)
    ok = free & (clear >= goal_clearance_m) & (xy[..., 0] >= x_range[0]) & (xy[..., 0] < x_range[1] - 1.0)
    ok &= np.abs(xy[..., 1] - 0.0) < (grid.ymax - 1.0)
    cand = np.flatnonzero(ok.ravel())
    if cand.size == 0:
        return np.zeros((0, 2))
    rng = np.random.default_rng(seed)
    pick = np.sort(rng.choice(cand, size=min(n_goals, cand.size), replace=False))
    return xy.reshape(-1, 2)[pick]


def _lookup(clear: np.ndarray, grid: BEVGrid, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    col = np.floor((x - grid.xmin) / grid.resolution).astype(np.int64)
    row = np.floor((y - grid.ymin) / grid.resolution).astype(np.int64)
    inside = (col >= 0) & (col < grid.W) & (row >= 0) & (row < grid.H)
    out = np.full(x.shape, 1e3, np.float32)  # outside the map: nothing known, free
    out[inside] = clear[row[inside], col[inside]]
    return out


def dwa_plan(clear: np.ndarray, grid: BEVGrid, goal, cfg: DWAConfig = DWAConfig(), start=(0.5, 0.0, 0.0)):
    """Run DWA from ``start`` (x, y, yaw) to ``goal`` (x, y) on a clearance map.
    Returns (path (K, 2) metres, outcome "reached" | "no_path" | "timeout")."""
    x, y, yaw = map(float, start)
    v, w = cfg.v0, 0.0
    gx, gy = float(goal[0]), float(goal[1])
    T = max(1, int(round(cfg.horizon_s / cfg.dt)))
    ts = cfg.dt * np.arange(1, T + 1)
    path = [(x, y)]
    for _ in range(int(cfg.max_time_s / cfg.dt)):
        vs = np.linspace(max(0.0, v - cfg.a_max * cfg.dt), min(cfg.v_max, v + cfg.a_max * cfg.dt), cfg.n_v)
        ws = np.linspace(max(-cfg.w_max, w - cfg.dw_max * cfg.dt), min(cfg.w_max, w + cfg.dw_max * cfg.dt), cfg.n_w)
        V, Wr = (a.ravel()[:, None] for a in np.meshgrid(vs, ws))
        th = yaw + Wr * ts[None, :]
        small = np.abs(Wr) < 1e-6
        Ws = np.where(small, 1.0, Wr)
        px = np.where(small, x + V * ts * np.cos(yaw), x + V / Ws * (np.sin(th) - np.sin(yaw)))
        py = np.where(small, y + V * ts * np.sin(yaw), y - V / Ws * (np.cos(th) - np.cos(yaw)))
        c = _lookup(clear, grid, px, py).min(axis=1)
        valid = c >= cfg.robot_radius_m
        if not valid.any():
            return np.asarray(path), "no_path"
        dgoal = np.hypot(px - gx, py - gy)
        # the rollout's closest approach counts, so that a goal passed mid-rollout is not penalised
        cost = cfg.w_goal * dgoal.min(axis=1) + cfg.w_clear / np.clip(c, 1e-3, 3.0) + cfg.w_speed * (cfg.v_max - V[:, 0])
        cost[~valid] = np.inf
        k = int(np.argmin(cost))
        v, w = float(V[k, 0]), float(Wr[k, 0])
        x, y, yaw = float(px[k, 0]), float(py[k, 0]), float(th[k, 0])
        prev = path[-1]
        path.append((x, y))
        # reached if the step's segment passes within the tolerance of the goal
        seg = np.array([x - prev[0], y - prev[1]])
        L2 = float(seg @ seg)
        s = 0.0 if L2 < 1e-12 else min(1.0, max(0.0, ((gx - prev[0]) * seg[0] + (gy - prev[1]) * seg[1]) / L2))
        if np.hypot(prev[0] + s * seg[0] - gx, prev[1] + s * seg[1] - gy) <= cfg.goal_tol_m:
            return np.asarray(path), "reached"
    return np.asarray(path), "timeout"


def planning_success(pred_elements: list[MapElement], gt_elements: list[MapElement], grid: BEVGrid | None = None,
                     n_goals: int = 10, seed: int = 0, cfg: DWAConfig = DWAConfig(),
                     return_paths: bool = False) -> dict:
    """Plan on ``pred_elements`` to goals drawn from ``gt_elements``; see the module doc.

    grid: the planning raster (default 0.25 m cells over the 90 m x 30 m patch).
    Returns {"n_goals", "n_success", "success_rate" (NaN without goals), "outcomes":
    {"success", "crossed", "no_path", "timeout"} counts, "goals": [[x, y], ...],
    "per_goal": ["success" | ...], "config"} (+ "paths" when ``return_paths``)."""
    grid = grid or BEVGrid(0.25)
    goals = sample_goals(gt_elements, grid, n_goals, seed)
    clear = clearance_map(pred_elements, grid)
    gt_b = _boundaries(gt_elements)
    walls = MultiLineString([LineString(b) for b in gt_b]) if gt_b else None
    empty = clearance_map([], grid)

    def outcome_of(clearance, g):
        path, outcome = dwa_plan(clearance, grid, g, cfg)
        if walls is not None and len(path) >= 2 and LineString(path).intersects(walls):
            return path, "crossed"
        return path, "success" if outcome == "reached" else outcome

    per_goal, paths, needs_map = [], [], []
    for g in goals:
        path, outcome = outcome_of(clear, g)
        per_goal.append(outcome)
        paths.append(path)
        needs_map.append(outcome_of(empty, g)[1] != "success")
    counts = {k: per_goal.count(k) for k in ("success", "crossed", "no_path", "timeout")}
    n = len(goals)
    n_dep = int(sum(needs_map))
    n_dep_ok = int(sum(o == "success" for o, d in zip(per_goal, needs_map) if d))
    out = {"n_goals": n, "n_success": counts["success"],
           "success_rate": counts["success"] / n if n else float("nan"),
           "n_map_dependent": n_dep, "n_success_map_dependent": n_dep_ok,
           "success_rate_map_dependent": n_dep_ok / n_dep if n_dep else float("nan"),
           "outcomes": counts, "goals": np.asarray(goals).round(3).tolist(), "per_goal": per_goal,
           "map_dependent": needs_map, "config": asdict(cfg)}
    if return_paths:
        out["paths"] = paths
    return out


def combine(results: list[dict]) -> dict:
    """Sum per-frame ``planning_success`` results into split totals."""
    counts = {k: sum(r["outcomes"][k] for r in results) for k in ("success", "crossed", "no_path", "timeout")}
    n = sum(r["n_goals"] for r in results)
    n_dep = sum(r.get("n_map_dependent", 0) for r in results)
    n_dep_ok = sum(r.get("n_success_map_dependent", 0) for r in results)
    return {"n_frames": len(results), "n_goals": n, "n_success": counts["success"],
            "success_rate": counts["success"] / n if n else float("nan"), "outcomes": counts,
            "n_map_dependent": n_dep, "n_success_map_dependent": n_dep_ok,
            "success_rate_map_dependent": n_dep_ok / n_dep if n_dep else float("nan")}
