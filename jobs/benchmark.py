"""The fixed simulated benchmark of ``benchmarks/*.json`` (``superfusion benchmark``): build
its worlds, the train command of each arm, score finished runs, report the tables.

A definition names its worlds (``superfusion simulate`` seeds and flags), the splits
(scene lists of a world), one training recipe for every arm and the arms (variants) and
seeds of the study. ``train`` runs that recipe for one arm into ``<runs>/<variant>-s<seed>``
(``--time-limit-min`` and ``--resume`` carry a run across sessions). ``score`` takes a
FINISHED run's last checkpoint (no selection), exports it (fp32 ONNX), maps the held-out
TEST world with it and evaluates the maps and the network (``evaluate --model``: IoU with
both sensors, without camera, without LiDAR) into ``<run>/test/``; without ``--variant``
it scores every finished, unscored run. ``score --world W`` scores on another world of the
definition instead, into ``<run>/<W>/`` (the model exported for the test world is reused);
without ``--variant`` on a stress world it scores the full model and the ablation of the
module that world stresses (``evaluation.fidelity.STRESS_CLAIMS``: BEV alignment under a
2-degree calibration error, the depth prior at dusk). ``report`` gathers the scored runs
into the paper's tables (``evaluation.fidelity``) between the markers of the definition's
Markdown file (``results_paths``: docs/results.md for sim-v2) and into ``fidelity.json`` of
its results folder, the stress worlds as tables of their own; every run's numbers are kept
in that folder's ``runs.json``, so the tables outlive the checkpoints (a run lost with its
machine still counts, a new seed adds to it; a run of an arm with a seed beyond the
definition's, ``<variant>-s<N>`` in the runs folder, counts as its seeds do).
"""
from __future__ import annotations

import json
from pathlib import Path

DEFAULT_DEF = "benchmarks/sim-v2.json"


def load_definition(path: str | Path | None = None) -> dict:
    """The benchmark definition (JSON), from ``path`` or the repository's default."""
    from superfusion.runtime.errors import InputError

    if path is None:
        here = Path(__file__).resolve().parents[1] / DEFAULT_DEF
        path = here if here.is_file() else Path(DEFAULT_DEF)
    path = Path(path)
    if not path.is_file():
        raise InputError("--def", "a benchmark definition JSON file", str(path))
    d = json.loads(path.read_text())
    for key in ("name", "worlds", "splits", "recipe", "arms"):
        if key not in d:
            raise InputError(f"{path}: {key}", "a benchmark definition entry", "missing")
    d["_path"] = str(path)
    return d


#: the Markdown file whose tables ``report`` rewrites unless the definition names its own
DEFAULT_RESULTS_MD = "docs/results.md"


def results_paths(d: dict, results_md: str | Path | None = None) -> tuple[Path, Path]:
    """(the Markdown file whose tables ``report`` rewrites, the folder of its fidelity.json
    and runs.json) for definition ``d``. A definition may name its own
    (``"results": {"markdown": ..., "folder": ...}``, paths from the current directory), so
    that two definitions' runs never mix (both call their held-out world "test"); without
    one: ``results_md`` (default docs/results.md) and the ``results/`` folder beside it."""
    own = d.get("results", {})
    md = Path(results_md if results_md is not None else own.get("markdown", DEFAULT_RESULTS_MD))
    return md, Path(own["folder"]) if "folder" in own else md.parent / "results"


def world_root(root: str | Path, name: str) -> Path:
    return Path(root) / name


def build(d: dict, root: str | Path, worlds: list[str] | None = None, workers: int = 2, log=print,
          progress: bool = True) -> list[str]:
    """Simulate the worlds of a definition under ``root``; a world whose stamp matches its
    definition is kept. Returns the names simulated now."""
    from superfusion.datasets.sim.simulate import simulate
    from superfusion.runtime.errors import InputError
    from superfusion.runtime.files import write_atomic

    names = worlds or list(d["worlds"])
    done = []
    for name in names:
        if name not in d["worlds"]:
            raise InputError("--worlds", f"names among {sorted(d['worlds'])}", name)
        w = d["worlds"][name]
        out = world_root(root, name)
        stamp = out / "benchmark-world.json"
        want = {"benchmark": d["name"], "world": name, **w}
        # a world is its parameters: another definition naming the same ones (sim-v5's are sim-v4's) reuses it
        same = stamp.is_file() and _world_params(json.loads(stamp.read_text())) == _world_params(want)
        if same and (out / "v1.0-mini" / "sample.json").is_file():
            log(f"{name}: up to date in {out}")
            continue
        kw = _simulate_kwargs(w.get("args", []))
        log(f"{name}: simulating {w['scenes']} scenes x {w['samples']} key frames, seed {w['seed']} {kw} -> {out}")
        simulate(out, n_scenes=int(w["scenes"]), n_samples=int(w["samples"]), seed=int(w["seed"]), workers=workers,
                 physics=int(w.get("physics", 1)), progress=progress, **kw)
        write_atomic(stamp, json.dumps(want, indent=1))
        done.append(name)
    return done


def _world_params(stamp: dict) -> dict:
    """A world stamp without the name of the benchmark that built it."""
    return {k: v for k, v in stamp.items() if k != "benchmark"}


def _simulate_kwargs(args: list[str]) -> dict:
    """The ``simulate`` keyword arguments of a world's extra command-line flags."""
    from superfusion.runtime.errors import InputError

    known = {"--calib-error-deg": ("calib_error_deg", float), "--calib-error-m": ("calib_error_m", float),
             "--weather": ("weather", str), "--sweeps": ("sweeps_per_sample", int)}
    kw, i = {}, 0
    while i < len(args):
        if args[i] not in known or i + 1 >= len(args):
            raise InputError("world args", f"pairs of {sorted(known)}", " ".join(args))
        name, typ = known[args[i]]
        kw[name] = typ(args[i + 1])
        i += 2
    return kw


def train_argv(d: dict, root: str | Path, runs: str | Path, variant: str, seed: int,
               time_limit_min: float | None = None, resume: bool = False, progress: bool = True,
               extra: tuple[str, ...] | list[str] = ()) -> list[str]:
    """The ``superfusion train`` arguments of one arm and seed; ``extra``: more train flags
    after the recipe's (a factor of a study, e.g. another camera trunk or training world;
    a flag given twice takes its later value)."""
    r, tr, va = d["recipe"], d["splits"]["train"], d["splits"]["val"]
    if tr["world"] != va["world"]:
        from superfusion.runtime.errors import InputError

        raise InputError("splits", "train and val in one world (one dataroot)", f"{tr['world']} / {va['world']}")
    argv = ["train", "--preset", r["preset"], "--variant", variant, "--recipe", r.get("recipe", "default"),
            "--precision", r.get("precision", "auto"), "--dataroot", str(world_root(root, tr["world"])),
            "--train-scenes", *tr["scenes"], "--val-scenes", *va["scenes"], "--val-stride", str(va.get("stride", 1)),
            "--epochs", str(r["epochs"]), "--batch-size", str(r["batch_size"]), "--workers", str(r.get("workers", 2)),
            "--threads", str(r.get("threads", 1)), "--seed", str(seed), "--checkpoint-every", "100",
            "--cache-dir", str(Path(runs) / "cache"),  # one sample cache for every arm (its key covers the settings)
            "--out", str(Path(runs) / f"{variant}-s{seed}")]
    if r.get("camera_trunk"):  # the recipe's camera trunk, for every arm (a lidar_only config only names it)
        argv += ["--camera-trunk", str(r["camera_trunk"])]
    if r.get("image_crop"):  # the band of the source image kept before the resize (docs/training.md)
        argv += ["--image-crop", *(str(float(x)) for x in r["image_crop"])]
    if r.get("white_balance"):  # the white-balance jitter of the training images (export.augment)
        argv += ["--white-balance", str(r["white_balance"])]
    if r.get("horizon_blur"):  # the image rows above the far end of the map blurred (docs/training.md)
        argv += ["--horizon-blur", str(r["horizon_blur"])]
    if time_limit_min:
        argv += ["--time-limit-min", str(time_limit_min)]
    if resume:
        argv.append("--resume")
    if not progress:
        argv.append("--no-progress")
    return argv + list(extra)


def finished(d: dict, runs: str | Path, variant: str, seed: int) -> bool:
    return (Path(runs) / f"{variant}-s{seed}" / f"val_epoch_{int(d['recipe']['epochs'])}.json").is_file()


#: the backend every run is scored with (``superfusion predict --backend``)
SCORE_BACKEND = "ort"


def score(d: dict, root: str | Path, runs: str | Path, variant: str, seed: int, threads: int = 1,
          log=print, world: str | None = None, progress: bool = True) -> Path:
    """Score one finished run on the TEST world, or on ``world`` (see the module docstring);
    returns the results.json path. A run scored after its last checkpoint was written is
    not redone. The last checkpoint is exported as ``superfusion export --checkpoint C
    --no-parity`` does (``jobs.export.export_model``)."""
    from superfusion.runtime.errors import InputError

    from .batch import predict_dataset
    from .evaluate import evaluate_predictions
    from .export import export_model

    run = Path(runs) / f"{variant}-s{seed}"
    if not finished(d, runs, variant, seed):
        raise InputError("--variant/--seed", f"a finished run (val_epoch_{d['recipe']['epochs']}.json in {run})",
                         "a run that has not finished")
    test_world = d["splits"]["test"]["world"]
    world = world or test_world
    other = world != test_world  # a stress world: checked, scored beside the test world's scores
    if other and world not in d.get("worlds", {}):
        raise InputError("--world", f"one of the definition's worlds {sorted(d.get('worlds', {}))}", repr(world))
    out = run / (world if other else "test")
    results = out / "eval" / "results.json"
    ckpt = run / "checkpoint.pt"
    if results.is_file() and results.stat().st_mtime > ckpt.stat().st_mtime:
        log(f"{run.name}: scored already ({results})")
        return results
    test = world_root(root, world)
    if other and not (test / "benchmark-world.json").is_file():
        raise InputError("--world", f"a built world (superfusion benchmark build --worlds {world})", str(test))
    model = out / "model.onnx"
    exported = run / "test" / "model.onnx"  # the test world's export of the same checkpoint
    if other and exported.is_file() and exported.stat().st_mtime > ckpt.stat().st_mtime:
        model = exported
    else:
        log(f"{run.name}: exporting the last checkpoint -> {model}")
        export_model(model, checkpoint=str(ckpt), check_parity=False, log=log)
    # onnxruntime fp32, as the modality check: the scores must not depend on which backend
    # `auto` finds on the scoring machine (OpenVINO bf16 where AMX is, another elsewhere)
    predict_dataset(test, model, out / "pred", threads=threads, progress=False, log=log, backend=SCORE_BACKEND)
    evaluate_predictions(out / "pred" / "predictions.json", test, out=out / "eval", model=model, threads=threads, log=log,
                         progress=progress)
    return results


def score_todo(d: dict, runs: str | Path, variant: str | None = None, seed: int | None = None,
               world: str | None = None) -> list[tuple[str, int]]:
    """The (variant, seed) runs ``superfusion benchmark score`` scores: the one named, else
    every finished run; on a stress world (``evaluation.fidelity.STRESS_CLAIMS``) by default
    only the full model and the ablation of the module that world stresses."""
    from superfusion.evaluation.fidelity import STRESS_CLAIMS

    if variant:
        return [(variant, seed if seed is not None else 0)]
    wanted = {"superfusion", STRESS_CLAIMS[world][0]} if world in STRESS_CLAIMS else None
    return [(v, s) for _, v, s in arms(d) if finished(d, runs, v, s) and (wanted is None or v in wanted)]


def extra_seeds(d: dict, runs: str | Path) -> list[tuple[str, int]]:
    """(variant, seed) of the runs in ``runs`` of the study's arms with a seed beyond the
    definition's (a third seed where two are within the noise): they count in the tables
    as the definition's seeds do."""
    found = []
    for variant in dict.fromkeys(v for _, v, _ in arms(d)):
        for p in sorted(Path(runs).glob(f"{variant}-s*")):
            tail = p.name[len(variant) + 2:]
            if tail.isdigit() and int(tail) not in d["arms"]["seeds"]:
                found.append((variant, int(tail)))
    return found


def train_commands(d: dict, root: str | Path, runs: str | Path) -> list[list[str]]:
    """The ``superfusion train`` arguments of every arm and seed of the study, in table order."""
    return [train_argv(d, root, runs, variant, seed) for table in TABLES for variant in d["arms"].get(table, [])
            for seed in d["arms"]["seeds"]]


def arms(d: dict) -> list[tuple[str, str, int]]:
    """(table, variant, seed) of every arm of the study."""
    return [(t, v, int(s)) for t in TABLES for v in d["arms"].get(t, []) for s in d["arms"]["seeds"]]


def report(d: dict, runs: str | Path, results_md: str | Path | None = None, log=print) -> dict:
    """Gather every scored run into the tables: rewrites the part of ``results_md`` (default:
    the definition's, ``results_paths``) between its table markers (the prose around them
    stays) and writes ``fidelity.json`` into the definition's results folder. The runs'
    numbers are kept in that folder's ``runs.json`` too (one record per
    arm, seed and world, ``store_records``), and the records there whose runs are not in
    ``runs`` any more count as before: the tables never depend on checkpoints surviving."""
    import subprocess

    from superfusion.evaluation.fidelity import from_entries, markdown, merge_records
    from superfusion.runtime.errors import InputError
    from superfusion.runtime.files import write_atomic

    md_path, folder = results_paths(d, results_md)
    text = md_path.read_text() if md_path.is_file() else f"# Results on {d['name']}\n\n{TABLES_BEGIN}\n{TABLES_END}\n"
    if TABLES_BEGIN not in text or TABLES_END not in text:
        raise InputError("--results", f"a Markdown file with the markers {TABLES_BEGIN} and {TABLES_END}", str(md_path))
    store = folder / "runs.json"
    records = store_records(d, runs, json.loads(store.read_text())["worlds"] if store.is_file() else {}, log)
    test_world = d["splits"]["test"]["world"]
    tables: dict[str, dict] = {t: {} for t in TABLES}
    stress: dict[str, dict] = {}
    for table, variant in dict.fromkeys((t, v) for t, v, _ in arms(d)):
        for world, by_variant in records.items():
            recs = by_variant.get(variant)
            if not recs:
                continue
            target = tables[table] if world == test_world else stress.setdefault(world, {})
            target[variant] = merge_records(recs)
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True,
                                cwd=Path(__file__).resolve().parent, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        commit = "unknown"
    f = from_entries(tables["table1"], tables["table4"], benchmark=f"{Path(d['_path']).as_posix()} @ {commit}",
                     stress=stress, t5=tables["table5"])
    head, rest = text.split(TABLES_BEGIN, 1)
    _, tail = rest.split(TABLES_END, 1)
    n = sum(len(e["seeds"]) for t in tables.values() for e in t.values())
    n_stress = sum(len(e["seeds"]) for t in stress.values() for e in t.values())
    write_atomic(md_path, f"{head}{TABLES_BEGIN}\n<!-- {n} scored runs"
                          f"{f' (+ {n_stress} on stress worlds)' if n_stress else ''}, {f['benchmark']}; regenerate with "
                          f"`superfusion benchmark report` -->\n\n{markdown(f)}\n{TABLES_END}{tail}")
    folder.mkdir(parents=True, exist_ok=True)
    write_atomic(store, json.dumps({"about": RECORDS_ABOUT, "worlds": records}, indent=1, sort_keys=True))
    write_atomic(folder / "fidelity.json", json.dumps(f, indent=1, sort_keys=True))
    log(f"report: {n} scored runs -> {md_path} and {folder / 'fidelity.json'}")
    return f


RECORDS_ABOUT = ("superfusion benchmark report: every scored run's numbers (evaluation.fidelity.run_numbers, "
                 "percent), {world: {variant: [record]}}; a record is one seed ({seeds: [s], numbers}) or an "
                 "aggregate carried from an earlier report whose per-seed numbers are gone ({seeds, entry}); "
                 "source says where it came from")


def store_records(d: dict, runs: str | Path, kept: dict, log=print) -> dict:
    """The records of ``results/runs.json`` ``kept`` updated with the scored runs found in
    ``runs``: a run's seed not recorded yet is added; one recorded on its own (or carried as
    a one-seed aggregate) is replaced by the run (the log says by how much its numbers
    moved); one inside a carried aggregate of several seeds stays there, and the run is
    logged as a reproduction check of it (how many of its cells equal one end of the
    aggregate's range)."""
    from superfusion.evaluation.fidelity import ends_matched, max_change, run_numbers

    out = {w: {v: [dict(r) for r in recs] for v, recs in by.items()} for w, by in kept.items()}
    test_world = d["splits"]["test"]["world"]
    for variant, seed in dict.fromkeys([(v, s) for _, v, s in arms(d)] + extra_seeds(d, runs)):
        for world in (test_world, *stress_worlds(d)):
            p = Path(runs) / f"{variant}-s{seed}" / ("test" if world == test_world else world) / "eval" / "results.json"
            if not p.is_file():
                continue
            fresh = {"seeds": [seed], "numbers": run_numbers(json.loads(p.read_text())),
                     "source": f"{p.as_posix()}, scored {_date(p)}"}
            recs = out.setdefault(world, {}).setdefault(variant, [])
            old = next((r for r in recs if seed in r["seeds"]), None)
            name = f"{variant}-s{seed} on {world}"
            if old is None:
                recs.append(fresh)
            elif "numbers" in old or len(old["seeds"]) == 1:  # a one-seed aggregate is that seed's record
                moved = max_change(old.get("numbers") or old["entry"], fresh["numbers"])
                if moved:
                    log(f"report: {name} replaces its record; numbers moved by up to {moved:.2f} points")
                recs[recs.index(old)] = fresh
            else:
                same, total = ends_matched(old["entry"], fresh["numbers"])
                log(f"report: {name} checked against the carried aggregate of seeds {old['seeds']}: "
                    f"{same} of {total} cells equal an end of its range")
    return out


def _date(p: Path) -> str:
    import datetime

    return datetime.datetime.fromtimestamp(p.stat().st_mtime, datetime.timezone.utc).strftime("%Y-%m-%d")


def stress_worlds(d: dict) -> list[str]:
    """The definition's worlds that are neither the training nor the test world."""
    used = {d["splits"][k]["world"] for k in ("train", "val", "test") if k in d["splits"]}
    return [w for w in d.get("worlds", {}) if w not in used]


#: the definition's lists of arms: Table I (methods), IV (ablations), V (module alternatives)
TABLES = ("table1", "table4", "table5")
TABLES_BEGIN = "<!-- tables: superfusion benchmark report -->"
TABLES_END = "<!-- end of tables -->"
