"""The realism comparison job: the LiDAR, camera and terrain statistics of
``superfusion.evaluation.realism`` on a real dataroot and one or more simulated ones, the
tables comparing them, and the files ``superfusion realism --out`` writes.
"""
from __future__ import annotations

from pathlib import Path


def compare_datasets(real: str | Path, sims: list[str | Path], names: list[str] | None = None,
                     version: str = "v1.0-mini", frames: int = 40, sim_weather: list[str] | None = None,
                     per_scene: bool = False, progress: bool = True) -> dict:
    """The statistics of ``real`` (with its 90 % intervals) and of every simulated dataroot
    (only its ``sim_weather`` scenes when given), compared row by row. Returns {"real",
    "stats" (one per sim), "names", "sims", "tables" [(name, rows)], "table" (Markdown),
    "scenes" (per-scene summaries, pooled), "scene_rows" and "scene_md" (with ``per_scene``,
    else None and "")}."""
    from superfusion.evaluation import realism
    from superfusion.runtime.errors import InputError

    sims = list(sims)
    names = names or (["simulated"] if len(sims) == 1 else [Path(x).name for x in sims])
    if len(names) != len(sims):
        raise InputError("--names", f"{len(sims)} names, one per --sim dataroot", " ".join(names))
    real_stats = realism.dataset_stats(real, version, frames, progress=progress, intervals=True)
    stats = [realism.dataset_stats(x, version, frames, progress=progress, weather=sim_weather, per_scene=per_scene)
             for x in sims]
    scenes = [sc for st in stats for sc in st.pop("scene_summaries", [])]
    tables = [(n, realism.compare(real_stats, st)) for n, st in zip(names, stats)]
    table = realism.markdown(tables[0][1]) if len(sims) == 1 else realism.markdown_multi(tables)
    scene_rows = realism.scene_table(real_stats, scenes) if per_scene else None
    scene_md = realism.scene_markdown(scene_rows, len(scenes)) if scene_rows is not None else ""
    return {"real": real_stats, "stats": stats, "names": names, "sims": sims, "tables": tables, "table": table,
            "scenes": scenes, "scene_rows": scene_rows, "scene_md": scene_md}


def write_comparison(c: dict, real: str | Path, out: str | Path, version: str = "v1.0-mini") -> list[Path]:
    """Write ``compare_datasets``' result ``c`` to ``out``: realism.md, realism.json, the
    pictures (of the last simulated dataroot) and with the per-scene table
    realism_scenes.md / .png. Returns the paths written."""
    import json

    from superfusion.evaluation import realism
    from superfusion.runtime.files import write_atomic
    from superfusion.runtime.jsonable import jsonable

    out = Path(out)
    stats, tables, sims, scene_rows = c["stats"], c["tables"], c["sims"], c["scene_rows"]
    written = [write_atomic(out / "realism.md", c["table"] + "\n", fsync=False)]
    doc = {"real": c["real"], "sim": stats[-1], "rows": tables[-1][1]}
    if len(sims) > 1:
        doc["sims"] = [{"name": n, "dataroot": str(x), "stats": st, "rows": rows}
                       for (n, rows), st, x in zip(tables, stats, sims)]
    if scene_rows is not None:
        doc["scene_table"] = {"scenes": c["scenes"], "rows": scene_rows}
        write_atomic(out / "realism_scenes.md", c["scene_md"] + "\n", fsync=False)
    written.append(write_atomic(out / "realism.json", json.dumps(jsonable(doc), indent=1), fsync=False))
    pics = realism.pictures(real, sims[-1], out, version)
    if scene_rows is not None:
        from superfusion.postprocess.render import encode_png

        pics["scenes"] = write_atomic(out / "realism_scenes.png", encode_png(realism.scene_picture(scene_rows, c["scenes"])),
                                      fsync=False)
    return [*written, *(Path(p) for p in pics.values())]
