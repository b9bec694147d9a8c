"""``superfusion realism``: how close a simulated dataset is to real sensor data.

    superfusion realism --real ../shared/real-nuscenes --sim data/sim --out realism/
    superfusion realism --real ../shared/real-nuscenes --sim data/old data/new --names physics-1 physics-2

With several --sim dataroots the table gets a column (ratio, verdict) per dataroot and the
pictures show the last one. ``--per-scene`` adds a second table: for each judged row, the
real value placed among the simulated scenes' own values (every --sim dataroot's scenes
pooled; min / median / max, the share of scenes below the real value), written as
``realism_scenes.md`` and ``realism_scenes.png``. One real scene against a handful of
simulated ones: a row can miss its band because the scenes differ, and this says whether
the real scene looks like one of them.

The real column comes with its 90 % interval (a block bootstrap over the real key frames:
how far one real scene pins each statistic); a row out of its band whose simulated value
lies within the band around that interval reads "FAIL (within the real noise)".

Computes the LiDAR, camera and terrain statistics of ``superfusion.evaluation.realism``
on both dataroots, prints the table (with sim / real and a verdict per row) and writes
``realism.md``, ``realism.json``, ``realism_bev.png`` and ``realism_camera.jpg`` to --out
(the work: ``superfusion.jobs.realism``).
"""
from __future__ import annotations

import argparse


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--real", required=True, help="a real nuScenes-format dataroot (partial tables are fine)")
    p.add_argument("--sim", required=True, nargs="+", help="one or more simulated dataroots")
    p.add_argument("--names", nargs="+", default=None, help="column names of the --sim dataroots")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--frames", type=int, default=40, help="key frames per dataroot (spread over it)")
    p.add_argument("--out", default=None, help="output folder (default: print only)")
    p.add_argument("--sim-weather", nargs="+", default=None, metavar="WEATHER",
                   help="compare only the simulated scenes of these weathers (clear, overcast, dusk, ...; the "
                        "real scene's conditions), as the simulator names them in scene.json")
    p.add_argument("--per-scene", action="store_true",
                   help="also place the real value of each row among the simulated scenes' own values (the "
                        "scenes of every --sim dataroot pooled; raise --frames to use all of their key frames)")


def run(args) -> int:
    from superfusion.evaluation.realism import SCENE_MIN_FRAMES
    from superfusion.jobs.realism import compare_datasets, write_comparison

    c = compare_datasets(args.real, args.sim, args.names, version=args.version, frames=args.frames,
                         sim_weather=args.sim_weather, per_scene=args.per_scene)
    real, stats, names, sims, tables, scenes = c["real"], c["stats"], c["names"], c["sims"], c["tables"], c["scenes"]
    print(f"real: {real['frames']} frames of {args.real}; " + "; ".join(
        f"{n}: {st['frames']} frames of {x}" for n, st, x in zip(names, stats, sims))
        + (f" (only its {', '.join(args.sim_weather)} scenes)" if args.sim_weather else "") + "\n")
    print(c["table"])
    for n, st in zip(names, stats):
        rs, ss = real.get("scene_seconds", float("nan")), st.get("scene_seconds", float("nan"))
        if rs == rs and ss == ss and not 0.5 <= ss / max(rs, 1e-9) <= 2.0:
            print(f"\nnote: {n}'s scenes span {ss:.1f} s of the compared frames, the real ones {rs:.1f} s: "
                  "the within-scene spreads compare like with like only for scenes of about the real length "
                  f"(simulate about {int(round(rs * 2)) + 1} key frames a scene)")
    for n, rows in tables:
        fails = [r["label"] for r in rows if r["verdict"] == "FAIL"]
        noise = [r["label"] for r in rows if r.get("noise")]
        print(f"\n{n}: {len(rows) - len(fails)} of {len(rows)} rows within their bands"
              + (f"; off: {fails}" if fails else "")
              + (f"; of these within the band around the real value's 90 % interval (one real scene's noise): {noise}"
                 if noise else ""))
    if c["scene_rows"] is not None:
        print(f"\nthe real scene among the {len(scenes)} simulated scenes, each on its own:\n\n{c['scene_md']}")
        short = [f"{sc['scene']} ({sc['frames']})" for sc in scenes if sc["frames"] < SCENE_MIN_FRAMES]
        if short:
            print(f"\nnote: {len(short)} scenes have fewer than {SCENE_MIN_FRAMES} of the compared key "
                  f"frames, so no spreads of their own: {', '.join(short[:5])}{' ...' if len(short) > 5 else ''}")
    if args.out:
        written = write_comparison(c, args.real, args.out, args.version)
        print("wrote " + ", ".join(str(p) for p in written))
    return 0
