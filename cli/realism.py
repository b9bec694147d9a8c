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
``realism.md``, ``realism.json``, ``realism_bev.png`` and ``realism_camera.jpg`` to --out.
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
    import json
    from pathlib import Path

    from superfusion.evaluation import realism
    from superfusion.runtime.errors import InputError
    from superfusion.runtime.files import write_atomic
    from superfusion.runtime.jsonable import jsonable

    sims = list(args.sim)
    names = args.names or (["simulated"] if len(sims) == 1 else [Path(x).name for x in sims])
    if len(names) != len(sims):
        raise InputError("--names", f"{len(sims)} names, one per --sim dataroot", " ".join(names))
    real = realism.dataset_stats(args.real, args.version, args.frames, progress=True, intervals=True)
    stats = [realism.dataset_stats(x, args.version, args.frames, progress=True, weather=args.sim_weather,
                                   per_scene=args.per_scene) for x in sims]
    scenes = [sc for st in stats for sc in st.pop("scene_summaries", [])]
    tables = [(n, realism.compare(real, st)) for n, st in zip(names, stats)]
    if len(sims) == 1:
        table = realism.markdown(tables[0][1])
    else:
        table = realism.markdown_multi(tables)
    print(f"real: {real['frames']} frames of {args.real}; " + "; ".join(
        f"{n}: {st['frames']} frames of {x}" for n, st, x in zip(names, stats, sims))
        + (f" (only its {', '.join(args.sim_weather)} scenes)" if args.sim_weather else "") + "\n")
    print(table)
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
    scene_rows = realism.scene_table(real, scenes) if args.per_scene else None
    scene_md = realism.scene_markdown(scene_rows, len(scenes)) if scene_rows is not None else ""
    if scene_rows is not None:
        print(f"\nthe real scene among the {len(scenes)} simulated scenes, each on its own:\n\n{scene_md}")
        short = [f"{sc['scene']} ({sc['frames']})" for sc in scenes if sc["frames"] < realism.SCENE_MIN_FRAMES]
        if short:
            print(f"\nnote: {len(short)} scenes have fewer than {realism.SCENE_MIN_FRAMES} of the compared key "
                  f"frames, so no spreads of their own: {', '.join(short[:5])}{' ...' if len(short) > 5 else ''}")
    if args.out:
        out = Path(args.out)
        write_atomic(out / "realism.md", table + "\n", fsync=False)
        doc = {"real": real, "sim": stats[-1], "rows": tables[-1][1]}
        if len(sims) > 1:
            doc["sims"] = [{"name": n, "dataroot": str(x), "stats": st, "rows": rows}
                           for (n, rows), st, x in zip(tables, stats, sims)]
        if scene_rows is not None:
            doc["scene_table"] = {"scenes": scenes, "rows": scene_rows}
            write_atomic(out / "realism_scenes.md", scene_md + "\n", fsync=False)
        write_atomic(out / "realism.json", json.dumps(jsonable(doc), indent=1), fsync=False)
        pics = realism.pictures(args.real, sims[-1], out, args.version)
        if scene_rows is not None:
            import cv2

            ok, buf = cv2.imencode(".png", realism.scene_picture(scene_rows, scenes))
            pics["scenes"] = write_atomic(out / "realism_scenes.png", buf.tobytes(), fsync=False)
        print(f"wrote {out / 'realism.md'}, {out / 'realism.json'}, " + ", ".join(str(p) for p in pics.values()))
    return 0
