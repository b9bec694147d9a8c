"""``superfusion benchmark``: the fixed simulated benchmark of ``benchmarks/*.json``.

    superfusion benchmark build --root data/bench                 # simulate every world (skips done ones)
    superfusion benchmark train --root data/bench --runs runs/bench --variant superfusion --seed 0
    superfusion benchmark commands                                # the train command of every arm and seed
    superfusion benchmark score --root data/bench --runs runs/bench [--variant V --seed S]   # finished runs on TEST
    superfusion benchmark score ... --world stress_calibration    # the same on a stress world
    superfusion benchmark report --runs runs/bench                # docs/results.md tables + docs/results/fidelity.json

What each action does, and what a definition holds: ``superfusion.jobs.benchmark``.
--train-args adds train flags to an arm (a factor of a study; give it its own --runs).
"""
from __future__ import annotations

import argparse
import shlex

from superfusion.jobs.benchmark import DEFAULT_DEF


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("action", choices=("build", "train", "commands", "score", "report"))
    p.add_argument("--def", dest="definition", default=None, help=f"benchmark definition (default {DEFAULT_DEF})")
    p.add_argument("--root", default="data/bench", help="folder of the simulated worlds")
    p.add_argument("--runs", default="runs/bench", help="folder of the training runs")
    p.add_argument("--worlds", nargs="+", default=None, help="build only these worlds")
    p.add_argument("--workers", type=int, default=2, help="simulate with this many processes")
    p.add_argument("--variant", default=None, help="train / score: the arm (train default: superfusion)")
    p.add_argument("--seed", type=int, default=None, help="train / score: the seed (train default: 0)")
    p.add_argument("--threads", type=int, default=1, help="score: onnxruntime threads")
    p.add_argument("--world", default=None, help="score: the world to score on (default: the test split's world)")
    p.add_argument("--results", default=None,
                   help="report: the Markdown file whose tables it rewrites (default: the definition's own; "
                        "docs/results.md for sim-v2)")
    p.add_argument("--time-limit-min", type=float, default=None)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--train-args", default="",
                   help="train: more `superfusion train` flags after the recipe's, one quoted string (a factor of "
                        "a study, e.g. \"--camera-trunk efficientnet-lite0\"; use its own --runs folder)")
    p.add_argument("--no-progress", action="store_true")


def run(args) -> int:
    from superfusion.jobs import benchmark as bm

    d = bm.load_definition(args.definition)
    if args.action == "score":
        todo = bm.score_todo(d, args.runs, args.variant, args.seed, args.world)
        for variant, seed in todo:
            bm.score(d, args.root, args.runs, variant, seed, args.threads, world=args.world,
                     progress=not args.no_progress)
        if not todo:
            print("score: no finished run yet")
        return 0
    if args.action == "report":
        bm.report(d, args.runs, args.results)
        return 0
    if args.action == "build":
        bm.build(d, args.root, args.worlds, args.workers, progress=not args.no_progress)
        return 0
    if args.action == "commands":
        for argv in bm.train_commands(d, args.root, args.runs):
            print("superfusion " + " ".join(argv))
        return 0
    from .main import main

    return main(bm.train_argv(d, args.root, args.runs, args.variant or "superfusion",
                              args.seed if args.seed is not None else 0, args.time_limit_min, args.resume,
                              not args.no_progress, shlex.split(args.train_args)))
