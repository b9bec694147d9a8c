"""The paper's comparisons on the project's benchmark: tables, spreads and claims.

Input: each scored run's ``results.json`` (``superfusion evaluate --model``: vector IoU /
AP / planning of the predicted maps, and under "modality" the network's raster IoU with
both sensors, without camera, without LiDAR), grouped {variant: {seed: results}}.
Output: ``fidelity(...)`` -> the dict of ``docs/results/fidelity.json`` and
``markdown(...)`` -> the tables of ``docs/results.md``: every cell the mean over seeds
with its min-max, the paper's number beside it, and each of the paper's claims judged
"reproduced" / "not reproduced" / "not resolvable at this noise" (the seed ranges of the
two sides overlap, the gap of the means is within the benchmark's seed noise, or a side
has a single seed; ``compare``).

IoU in the tables is the network's semantic IoU (the paper's Table I measures the
segmentation output), in percent; AP is of the vectorised map under the project's
protocol ("superfusion") and the public code's ("superfusion-public"), docs/metrics.md,
averaged over each protocol's Chamfer thresholds.
"""
from __future__ import annotations

import math

from superfusion.runtime.types import CLASS_IDS

#: the paper's distance intervals and classes, the columns of its tables (data about the
#: paper, not the project's extent or class table: a run on another extent or with more
#: classes is compared on these cells only)
INTERVALS = ("0-30", "30-60", "60-90", "all")
CLASS_NAMES = ("divider", "ped_crossing", "boundary")
if not set(CLASS_NAMES) <= set(CLASS_IDS):
    raise ImportError(f"evaluation.fidelity: the paper's classes {CLASS_NAMES} are not all in the class table "
                      f"{tuple(CLASS_IDS)}")

#: the paper's rows for our variants: Table I (IoU), Table II (AP, the public protocol),
#: Table IV (average IoU of the ablations), Table V (average IoU of the module
#: alternatives), Table VI (planning success, %)
PAPER_NAMES = {"camera_only": "LSS", "lidar_only": "PointPillars", "hdmapnet_fusion": "HDMapNet",
               "bevfusion": "BEVFusion (MIT)", "superfusion": "SuperFusion"}
_T1 = {  # divider, ped, boundary per interval (0-30, 30-60, 60-90, average)
    "camera_only": [(35.1, 16.0, 33.1), (28.5, 6.5, 26.7), (22.2, 2.7, 20.7), (28.9, 9.4, 27.2)],
    "lidar_only": [(41.5, 26.4, 53.6), (18.4, 9.1, 25.1), (4.4, 1.7, 6.2), (23.7, 14.5, 30.7)],
    "hdmapnet_fusion": [(44.3, 28.9, 55.4), (26.9, 10.4, 31.0), (18.1, 5.3, 18.3), (30.5, 16.6, 35.7)],
    "bevfusion": [(45.9, 31.2, 57.0), (30.6, 13.7, 34.3), (22.4, 5.0, 21.7), (33.9, 18.8, 38.8)],
    "superfusion": [(47.9, 37.4, 58.4), (35.6, 22.8, 39.4), (29.2, 12.2, 28.1), (38.0, 26.2, 42.7)],
}
_T2 = {
    "camera_only": [(24.0, 9.9, 39.3), (23.9, 5.7, 38.1), (19.2, 2.2, 26.2), (22.5, 6.2, 34.8)],
    "lidar_only": [(24.6, 18.7, 49.3), (15.9, 7.8, 36.8), (4.1, 1.9, 9.2), (15.6, 10.1, 32.7)],
    "hdmapnet_fusion": [(30.5, 20.0, 54.5), (23.7, 9.2, 46.3), (15.2, 4.2, 26.4), (23.6, 11.7, 43.1)],
    "bevfusion": [(29.7, 22.5, 53.6), (25.1, 11.5, 46.1), (17.9, 4.8, 26.9), (24.7, 13.6, 42.8)],
    "superfusion": [(33.2, 26.4, 58.0), (30.7, 18.4, 52.7), (24.1, 10.7, 38.2), (29.7, 19.2, 50.1)],
}
_T4 = {"no_depth_supervision": (25.4, 13.3, 30.8), "no_depth_prior": (34.3, 20.5, 39.3),
       "no_lidar_prediction": (33.4, 17.6, 38.6), "no_cross_attention": (32.4, 15.2, 37.6),
       "no_bev_alignment": (33.4, 21.8, 39.1), "superfusion": (38.0, 26.2, 42.7)}
_T5 = {"align_dynamic": (33.8, 19.8, 38.8), "align_conv": (33.5, 22.9, 39.1),
       "depth_encoder_bin": (31.2, 18.5, 36.1), "depth_encoder": (34.6, 20.5, 38.5),
       "depth_channel_bin": (31.3, 16.5, 37.0), "superfusion": (38.0, 26.2, 42.7)}
#: Table V's rows in our variants' words: (module, the paper's name of the alternative)
TABLE5_ROWS = {"align_dynamic": ("alignment", "DynamicAlign (BEVFusion-PKU)"),
               "align_conv": ("alignment", "ConvAlign (BEVFusion-MIT)"),
               "depth_encoder_bin": ("depth prior", "depth encoder (bin)"),
               "depth_encoder": ("depth prior", "depth encoder"),
               "depth_channel_bin": ("depth prior", "depth channel (bin)"),
               "superfusion": ("both", "BEVAlign + depth channel (SuperFusion)")}
PAPER_PLANNING = {"hdmapnet_fusion": 45.0, "bevfusion": 49.0, "superfusion": 72.0}


def _paper_table(rows: dict) -> dict:
    out = {}
    for v, per_interval in rows.items():
        cells: dict = {c: {} for c in (*CLASS_NAMES, "mean")}
        for interval, vals in zip(INTERVALS, per_interval):
            for c, x in zip(CLASS_NAMES, vals):
                cells[c][interval] = x
            cells["mean"][interval] = round(sum(vals) / len(vals), 2)
        out[v] = cells
    return out


def _average_rows(rows: dict) -> dict:
    """{variant: (divider, ped, boundary)} -> {variant: {class: IoU, "mean": IoU}}."""
    return {v: {**dict(zip(CLASS_NAMES, vals)), "mean": round(sum(vals) / len(vals), 2)} for v, vals in rows.items()}


PAPER = {"table1_iou": _paper_table(_T1), "table1_ap": _paper_table(_T2),
         "table4_iou": _average_rows(_T4), "table5_iou": _average_rows(_T5), "table6": PAPER_PLANNING}


# -- reading one run's results ------------------------------------------------------------------
def _pct(x) -> float | None:
    if isinstance(x, dict):  # an AP cell per Chamfer threshold: its mean over the thresholds
        x = x.get("mean")
    return None if x is None or not math.isfinite(float(x)) else 100.0 * float(x)


def _cells(per_class: dict) -> dict:
    """{class or mean: {interval: fraction}} -> the same in percent (missing -> None)."""
    return {c: {k: _pct(per_class.get(c, {}).get(k)) for k in INTERVALS} for c in (*CLASS_NAMES, "mean")}


def run_numbers(results: dict) -> dict:
    """One run's numbers in percent: iou (network raster IoU, both sensors), iou_no_camera,
    iou_no_lidar, vector_iou, ap (project protocol), ap_public, planning, planning_map."""
    mod = results.get("modality") or {}
    ap = results.get("ap", {})
    plan = results.get("planning") or {}
    return {
        "iou": _cells(mod["both"]) if "both" in mod else None,
        "iou_no_camera": _cells(mod["no_camera"]) if "no_camera" in mod else None,
        "iou_no_lidar": _cells(mod["no_lidar"]) if "no_lidar" in mod else None,
        "vector_iou": _cells(results.get("iou", {})),
        "ap": _cells(ap.get("superfusion", {})),
        "ap_public": _cells(ap.get("superfusion-public", {})),
        "planning": _pct(plan.get("success_rate")),
        "planning_map": _pct(plan.get("success_rate_map_dependent")),
    }


# -- aggregating seeds --------------------------------------------------------------------------
CELL_KEYS = ("iou", "iou_no_camera", "iou_no_lidar", "vector_iou", "ap", "ap_public")
SCALAR_KEYS = ("planning", "planning_map")


def variant_entry(seed_results: dict) -> dict:
    """{seed: results.json} of one variant -> its fidelity entry."""
    return merge_records([{"seeds": [int(s)], "numbers": run_numbers(r)} for s, r in seed_results.items()])


def merge_records(records: list[dict]) -> dict:
    """One arm's records -> its fidelity entry. A record is one scored seed,
    {"seeds": [s], "numbers": run_numbers(results)}, or an aggregate of several seeds carried
    from an earlier report, {"seeds": [..], "entry": <a fidelity entry>} (its per-seed
    numbers are gone). The seeds must not repeat. Every cell: the mean over all seeds (an
    aggregate counts with its number of seeds; its mean is rounded to 0.01, so a merged mean
    can be off by that much), the min and max over all of them. With per-seed records only
    this is the plain mean and range over the seeds."""
    seeds = [int(s) for r in records for s in r["seeds"]]
    if len(set(seeds)) != len(seeds):
        raise ValueError(f"seeds repeat across the records: {sorted(seeds)}")

    def parts(value, spread, n):  # one cell of one record -> (sum, min, max, seeds) or None
        if value is None:
            return None
        lo, hi = (value, value) if spread is None else spread
        return float(value) * n, float(lo), float(hi), n

    def total(ps) -> tuple[float, float, float] | None:
        ps = [q for q in ps if q is not None]
        if not ps:
            return None
        return (round(sum(q[0] for q in ps) / sum(q[3] for q in ps), 2), round(min(q[1] for q in ps), 2),
                round(max(q[2] for q in ps), 2))

    def body(r: dict) -> dict:  # a seed's numbers or an aggregate's entry: the same cell layout
        return r["numbers"] if "numbers" in r else r["entry"]

    def cell(r: dict, key: str, c: str | None = None, k: str | None = None):
        if "numbers" in r:
            v = r["numbers"].get(key)
            v = v if c is None or v is None else v[c][k]
            return parts(v, None, 1)
        e = r["entry"]
        v, sp = e.get(key), e.get(key + "_spread")
        if c is not None:
            v = None if v is None else v.get(c, {}).get(k)
            sp = None if sp is None else sp.get(c, {}).get(k)
        return parts(v, sp, len(r["seeds"]))

    ordered = sorted(records, key=lambda r: min(int(s) for s in r["seeds"]))
    entry: dict = {"seeds": sorted(seeds)}
    for key in CELL_KEYS:
        mean: dict = {}
        spread: dict = {}
        for c in (*CLASS_NAMES, "mean"):
            mean[c], spread[c] = {}, {}
            for k in INTERVALS:
                t = total([cell(r, key, c, k) for r in ordered])
                mean[c][k], spread[c][k] = (None, None) if t is None else (t[0], [t[1], t[2]])
        if any(body(r).get(key) for r in ordered):
            entry[key], entry[key + "_spread"] = mean, spread
    for key in SCALAR_KEYS:
        t = total([cell(r, key) for r in ordered])
        if t is not None:
            entry[key], entry[key + "_spread"] = t[0], [t[1], t[2]]
    return entry


def cells_of(numbers: dict):
    """((key, class, interval) or (key,), value) of every cell of a seed's numbers or an
    entry's means."""
    for key in CELL_KEYS:
        for c, row in (numbers.get(key) or {}).items():
            for k, v in row.items():
                yield (key, c, k), v
    for key in SCALAR_KEYS:
        yield (key,), numbers.get(key)


def max_change(a: dict, b: dict) -> float:
    """The largest difference between two sets of numbers (or entries' means), cell by cell."""
    ca, cb = dict(cells_of(a)), dict(cells_of(b))
    return max((abs(cb[k] - v) for k, v in ca.items() if v is not None and cb.get(k) is not None), default=0.0)


def ends_matched(entry: dict, numbers: dict) -> tuple[int, int]:
    """(cells of ``numbers`` equal to an end of ``entry``'s range to its 0.01 rounding, cells
    compared): a seed inside an aggregate matches in every cell."""
    same = total = 0
    for key, v in cells_of(numbers):
        if v is None:
            continue
        sp = entry.get(key[0] + "_spread")
        for part in key[1:]:
            sp = None if sp is None else sp.get(part)
        if sp is None:
            continue
        total += 1
        same += min(abs(v - sp[0]), abs(v - sp[1])) <= 0.005 + 1e-9
    return same, total


# -- claims -------------------------------------------------------------------------------------
REPRODUCED, NOT_REPRODUCED, UNRESOLVED = "reproduced", "not reproduced", "not resolvable at this noise"


def _range(entry: dict, key: str, cls: str, interval: str) -> tuple[float, float, int, float] | None:
    """(min, max, seeds, mean) of a cell over seeds, None where missing."""
    s = (entry.get(key + "_spread") or {}).get(cls, {}).get(interval)
    if s is None:
        return None
    mean = (entry.get(key) or {}).get(cls, {}).get(interval)
    return (float(s[0]), float(s[1]), len(entry.get("seeds", [])),
            float(mean) if mean is not None else 0.5 * (float(s[0]) + float(s[1])))


def seed_noise(ranges: "list[tuple[float, ...] | None]") -> float:
    """The benchmark's seed-to-seed noise of one cell: the mean min-max range over seeds of
    every arm with at least ``MIN_SEEDS`` seeds there (0 where none has). One arm's range
    from two seeds can be zero by chance (two seeds with the same planning score); the
    pooled range is what a gap must beat."""
    rs = []
    for r in ranges:
        if r is None:
            continue
        lo, hi, *rest = r
        if not rest or rest[0] >= MIN_SEEDS:
            rs.append(float(hi) - float(lo))
    return float(sum(rs) / len(rs)) if rs else 0.0


#: seeds a side needs before a claim is judged at all (one run says nothing about the noise)
MIN_SEEDS = 2


def compare(a: tuple[float, ...] | None, b: tuple[float, ...] | None, margin: float = 0.0,
            noise: float = 0.0) -> str | None:
    """Is a above b by more than ``margin``? Seed ranges (min, max[, seeds[, mean]]; the mean
    defaults to the midpoint): a's worst above b's best plus the margin AND a's mean above
    b's by more than the margin plus ``noise`` (``seed_noise``) -> reproduced; a's best at
    or below b's worst plus the margin AND a's mean at least ``noise`` below b's plus the
    margin -> not reproduced; else, or with fewer than ``MIN_SEEDS`` seeds on a side,
    unresolved. None where a side has no runs."""
    if a is None or b is None:
        return None
    (a_lo, a_hi, *a_x), (b_lo, b_hi, *b_x) = a, b
    if min(a_x[0] if a_x else MIN_SEEDS, b_x[0] if b_x else MIN_SEEDS) < MIN_SEEDS:
        return UNRESOLVED
    gap = (a_x[1] if len(a_x) > 1 else 0.5 * (a_lo + a_hi)) - (b_x[1] if len(b_x) > 1 else 0.5 * (b_lo + b_hi))
    if a_lo > b_hi + margin and gap > margin + noise:
        return REPRODUCED
    if a_hi <= b_lo + margin and gap <= margin - noise:
        return NOT_REPRODUCED
    return UNRESOLVED


def _combine(verdicts: list[str | None]) -> str | None:
    v = [x for x in verdicts if x is not None]
    if not v:
        return None
    if all(x == REPRODUCED for x in v):
        return REPRODUCED
    if any(x == NOT_REPRODUCED for x in v):
        return NOT_REPRODUCED
    return UNRESOLVED


def claims(t1: dict, t4: dict, t6: dict, t5: dict | None = None) -> list[dict]:
    """The paper's orderings, each judged on the seed ranges (see ``compare``)."""
    t5 = t5 or {}
    out = []

    def add(text, verdict, detail=""):
        out.append({"claim": text, "verdict": verdict or "no runs yet", "detail": detail})

    sf = t1.get("superfusion")
    baselines = [v for v in ("camera_only", "lidar_only", "hdmapnet_fusion", "bevfusion") if v in t1]
    arms = {**t5, **t4, **t1}
    noise = {k: seed_noise([_range(e, "iou", "mean", k) for e in arms.values()]) for k in INTERVALS}

    for k in INTERVALS:
        if sf is None or not baselines:
            add(f"SuperFusion has the best mean IoU at {k} m", None)
            continue
        best = max(baselines, key=lambda v: (t1[v].get("iou") or {}).get("mean", {}).get(k) or -1)
        add(f"SuperFusion has the best mean IoU at {k} m" if k != "all" else "SuperFusion has the best mean IoU overall",
            _combine([compare(_range(sf, "iou", "mean", k), _range(t1[v], "iou", "mean", k), noise=noise[k])
                      for v in baselines]),
            f"best baseline {best}: {t1[best]['iou']['mean'][k]:.1f} vs {sf['iou']['mean'][k]:.1f}"
            if t1[best].get("iou") and sf.get("iou") else "")
    fusion_baselines = [v for v in ("hdmapnet_fusion", "bevfusion") if v in t1]
    if sf is not None and fusion_baselines + [v for v in ("camera_only", "lidar_only") if v in t1]:
        cands = [v for v in baselines]
        best = max(cands, key=lambda v: (t1[v].get("iou") or {}).get("mean", {}).get("60-90") or -1)
        paper_margin = PAPER["table1_iou"]["superfusion"]["mean"]["60-90"] - max(
            PAPER["table1_iou"][v]["mean"]["60-90"] for v in PAPER_NAMES if v != "superfusion")
        add(f"SuperFusion's 60-90 m mean IoU beats the best baseline by at least the paper's margin "
            f"(+{paper_margin:.1f} points)",
            compare(_range(sf, "iou", "mean", "60-90"), _range(t1[best], "iou", "mean", "60-90"), paper_margin,
                    noise["60-90"]),
            f"margin over {best}: {sf['iou']['mean']['60-90'] - t1[best]['iou']['mean']['60-90']:+.1f} points"
            if sf.get("iou") and t1[best].get("iou") else "")
    for fusion in fusion_baselines:
        for single in ("camera_only", "lidar_only"):
            if single in t1:
                add(f"{fusion} beats {single} in mean IoU overall",
                    compare(_range(t1[fusion], "iou", "mean", "all"), _range(t1[single], "iou", "mean", "all"),
                            noise=noise["all"]))
    if "camera_only" in t1 and "lidar_only" in t1:
        add("LiDAR-only beats camera-only at 0-30 m (paper: +8.1 points mean IoU)",
            compare(_range(t1["lidar_only"], "iou", "mean", "0-30"), _range(t1["camera_only"], "iou", "mean", "0-30"),
                    noise=noise["0-30"]))
        add("camera-only beats LiDAR-only at 60-90 m (paper: +11.1 points mean IoU)",
            compare(_range(t1["camera_only"], "iou", "mean", "60-90"), _range(t1["lidar_only"], "iou", "mean", "60-90"),
                    noise=noise["60-90"]))
    full = t4.get("superfusion") or sf
    for v in ("no_depth_supervision", "no_depth_prior", "no_lidar_prediction", "no_cross_attention", "no_bev_alignment"):
        if v in t4 and full is not None:
            add(f"removing {v[3:].replace('_', ' ')} lowers the mean IoU ({v} below the full model)",
                compare(_range(full, "iou", "mean", "all"), _range(t4[v], "iou", "mean", "all"), noise=noise["all"]))
    for v, (module, name) in TABLE5_ROWS.items():
        if v in t5 and v != "superfusion" and full is not None:
            ours = "BEVAlign" if module == "alignment" else "the depth channel with raw depths"
            add(f"{ours} beats {name} in mean IoU ({v} below the full model)",
                compare(_range(full, "iou", "mean", "all"), _range(t5[v], "iou", "mean", "all"), noise=noise["all"]))
    order = [v for v in ("superfusion", "bevfusion", "hdmapnet_fusion") if v in t6]

    def plan(v: str) -> tuple | None:
        s = t6.get(v, {}).get("planning_spread")
        return None if s is None else (*s, len(t1.get(v, {}).get("seeds", [])), t6[v]["planning"])

    plan_noise = seed_noise([plan(v) for v in t6])
    for hi, lo in zip(order, order[1:]):
        a, b = plan(hi), plan(lo)
        add(f"planning success: {hi} above {lo} (paper: {PAPER_PLANNING[hi]:.0f} % vs {PAPER_PLANNING[lo]:.0f} %)",
            compare(a, b, noise=plan_noise),
            "" if a is None or b is None else f"{t6[hi]['planning']:.1f} vs {t6[lo]['planning']:.1f} %")
    return out


#: what each stress world tests: the ablation whose module should matter most there
STRESS_CLAIMS = {"stress_calibration": ("no_bev_alignment", "BEV alignment",
                                        "a 2-degree camera calibration error"),
                 "stress_dusk": ("no_depth_prior", "the LiDAR depth prior", "dusk light")}


def fidelity(table1_runs: dict, table4_runs: dict, benchmark: str, stress_runs: dict | None = None,
             table5_runs: dict | None = None) -> dict:
    """docs/results/fidelity.json: {"table1": {variant: entry}, "table4": {variant: entry},
    "table5": {variant: entry} (the module alternatives),
    "table6": {variant: {"planning", "planning_map", spreads}}, "modality": {variant: drop %},
    "stress": {world: {variant: entry}}, "claims": [...], "paper": PAPER, "benchmark": ...}.
    ``stress_runs`` {world: {variant: {seed: results}}}: the same arms scored on a stress
    world (``superfusion benchmark score --world``)."""
    def entries(runs):
        return {v: variant_entry(r) for v, r in (runs or {}).items() if r}

    stress = {w: entries(arms) for w, arms in (stress_runs or {}).items()}
    return from_entries(entries(table1_runs), entries(table4_runs), benchmark, stress, entries(table5_runs))


def from_entries(t1: dict, t4: dict, benchmark: str, stress: dict | None = None, t5: dict | None = None) -> dict:
    """``fidelity`` from the arms' entries ({variant: entry}, ``merge_records``) instead of
    their runs: what ``superfusion benchmark report`` calls with the runs it finds and the
    records it carries."""
    t4, t5 = dict(t4), dict(t5 or {})
    if "superfusion" in t1:
        t4.setdefault("superfusion", t1["superfusion"])
        if t5:
            t5.setdefault("superfusion", t1["superfusion"])
    t6 = {v: {k: e[k] for k in ("planning", "planning_spread", "planning_map", "planning_map_spread") if k in e}
          for v, e in t1.items()}
    modality = {}
    for v, e in {**t1, **t4, **t5}.items():
        if e.get("iou") and e.get("iou_no_camera") and e.get("iou_no_lidar"):
            modality[v] = {f"drop_without_{s}": {k: _drop(e["iou"]["mean"][k], e[f"iou_no_{s}"]["mean"][k])
                                                 for k in INTERVALS} for s in ("camera", "lidar")}
    stress = {w: a for w, a in (stress or {}).items() if a}
    return {"table1": t1, "table4": t4, "table5": t5, "table6": t6, "modality": modality, "stress": stress,
            "claims": claims(t1, t4, t6, t5) + stress_claims(stress), "paper": PAPER, "benchmark": benchmark}


def stress_claims(stress: dict) -> list[dict]:
    """On each stress world: the full model above the ablation of the module built for that
    condition (mean network IoU overall), judged as ``compare`` judges the others."""
    out = []
    for world, arms in stress.items():
        if world not in STRESS_CLAIMS or "superfusion" not in arms:
            continue
        ablation, module, condition = STRESS_CLAIMS[world]
        if ablation not in arms:
            continue
        noise = seed_noise([_range(e, "iou", "mean", "all") for e in arms.values()])
        verdict = compare(_range(arms["superfusion"], "iou", "mean", "all"), _range(arms[ablation], "iou", "mean", "all"),
                          noise=noise)
        full, abl = arms["superfusion"].get("iou"), arms[ablation].get("iou")
        out.append({"claim": f"with {condition} ({world}), removing {module} lowers the mean IoU",
                    "verdict": verdict or "no runs yet",
                    "detail": f"{full['mean']['all']:.1f} vs {abl['mean']['all']:.1f}" if full and abl else ""})
    return out


def _drop(both: float | None, without: float | None) -> float | None:
    if both is None or without is None or both <= 0:
        return None
    return round(100.0 * (both - without) / both, 1)


# -- Markdown -----------------------------------------------------------------------------------
def _cell(entry: dict, key: str, cls: str, k: str) -> str:
    m = (entry.get(key) or {}).get(cls, {}).get(k)
    s = (entry.get(key + "_spread") or {}).get(cls, {}).get(k)
    if m is None:
        return "-"
    if s is None or len(entry.get("seeds", [])) < 2:
        return f"{m:.1f}"
    return f"{m:.1f} ({s[0]:.1f}-{s[1]:.1f})"


def _table(rows: dict, key: str, paper: dict | None, names: dict) -> list[str]:
    head = ["| method | seeds | " + " | ".join(f"{k} m" if k != "all" else "all" for k in INTERVALS) + " |",
            "|---|---|" + "---:|" * len(INTERVALS)]
    lines = head
    for v, e in rows.items():
        lines.append(f"| {names.get(v, v)} | {len(e['seeds'])} | "
                     + " | ".join(_cell(e, key, "mean", k) for k in INTERVALS) + " |")
        if paper and v in paper:
            lines.append(f"| *paper: {PAPER_NAMES.get(v, v)}* | | "
                         + " | ".join(f"*{paper[v]['mean'][k]:.1f}*" for k in INTERVALS) + " |")
    return lines


def _class_table(rows: dict, key: str) -> list[str]:
    lines = ["| method | " + " | ".join(f"{c} {k}" for c in CLASS_NAMES for k in ("0-30", "30-60", "60-90")) + " |",
             "|---|" + "---:|" * 9]
    for v, e in rows.items():
        lines.append(f"| {v} | " + " | ".join(_cell(e, key, c, k) for c in CLASS_NAMES for k in ("0-30", "30-60", "60-90"))
                     + " |")
    return lines


def _paper_average_table(rows: dict, names: dict) -> list[str]:
    """The paper's average-IoU rows (Tables IV and V) in italics, named by ``names``."""
    lines = ["", "| paper (average IoU) | divider | ped | boundary | mean |", "|---|---:|---:|---:|---:|"]
    for v, row in rows.items():
        lines.append(f"| *{names.get(v, v)}* | " + " | ".join(f"*{row[c]:.1f}*" for c in (*CLASS_NAMES, "mean")) + " |")
    return lines


def markdown(f: dict) -> str:
    """The tables and claims of ``fidelity`` as Markdown (the body of docs/results.md)."""
    names = {v: v for v in f["table1"]}
    out = ["### Table I: network IoU (%) on the held-out test world, mean over classes",
           "", "Cells: mean over seeds (min-max over seeds). Italic rows: the paper's nuScenes numbers.", ""]
    out += _table(f["table1"], "iou", f["paper"]["table1_iou"], names)
    out += ["", "Per class (network IoU %):", ""] + _class_table(f["table1"], "iou")
    out += ["", "### Table I (AP): vectorised map AP (%), project protocol; public-code protocol below", ""]
    out += _table(f["table1"], "ap", f["paper"]["table1_ap"], names)
    out += [""] + _table(f["table1"], "ap_public", None, names)
    out += ["", "### Table IV: ablations, network IoU (%)", ""]
    t4 = f["table4"]
    out += _table(t4, "iou", None, {v: v for v in t4})
    out += _paper_average_table(f["paper"]["table4_iou"], {})
    t5 = f.get("table5") or {}
    if t5:
        out += ["", "### Table V: module alternatives, network IoU (%)", ""]
        out += _table(t5, "iou", None, {v: f"{v} ({TABLE5_ROWS[v][1]})" if v in TABLE5_ROWS else v for v in t5})
        out += _paper_average_table(f["paper"]["table5_iou"], {v: name for v, (_, name) in TABLE5_ROWS.items()})
    out += ["", "### Table VI: planning success (%) on the predicted maps", "",
            "| method | seeds | all goals | map-dependent goals | paper |", "|---|---|---:|---:|---:|"]
    for v, e in f["table6"].items():
        def fmt(k):
            m, s = e.get(k), e.get(k + "_spread")
            return "-" if m is None else (f"{m:.1f}" if s is None or s[0] == s[1] else f"{m:.1f} ({s[0]:.1f}-{s[1]:.1f})")
        paper = PAPER_PLANNING.get(v)
        out.append(f"| {v} | {len(f['table1'][v]['seeds'])} | {fmt('planning')} | {fmt('planning_map')} | "
                   f"{'-' if paper is None else f'{paper:.0f}'} |")
    if f["modality"]:
        out += ["", "### Modality checks: relative drop of the mean network IoU (%)", "",
                "| method | no camera 0-30 | no camera 60-90 | no camera all | no LiDAR 0-30 | no LiDAR 60-90 | no LiDAR all |",
                "|---|---:|---:|---:|---:|---:|---:|"]
        for v, d in f["modality"].items():
            def g(s, k):
                x = d[f"drop_without_{s}"][k]
                return "-" if x is None else f"{x:.0f}"
            out.append(f"| {v} | {g('camera', '0-30')} | {g('camera', '60-90')} | {g('camera', 'all')} | "
                       f"{g('lidar', '0-30')} | {g('lidar', '60-90')} | {g('lidar', 'all')} |")
    for world, arms in f.get("stress", {}).items():
        what = STRESS_CLAIMS.get(world)
        kind = "Stress world" if what else "World"  # another held-out world (sim-v4: sim-v3's test world)
        out += ["", f"### {kind} `{world}`: network IoU (%)" + (f", {what[2]}" if what else ""), ""]
        out += _table(arms, "iou", None, {v: v for v in arms})
    out += ["", "### The paper's claims on this benchmark", "", "| claim | verdict | detail |", "|---|---|---|"]
    for c in f["claims"]:
        out.append(f"| {c['claim']} | **{c['verdict']}** | {c['detail']} |")
    return "\n".join(out) + "\n"
