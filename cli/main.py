"""``superfusion <command>``: each command lives in ``superfusion.cli.<command>`` with
``add_arguments(parser)`` and ``run(args) -> int``; those modules import their heavy
dependencies inside ``run`` so that e.g. ``serve`` never loads torch."""
from __future__ import annotations

import argparse
import importlib
import sys

COMMANDS = {
    "simulate": "write a synthetic driving world in nuScenes format",
    "train": "train the SuperFusion network (needs the train extra)",
    "export": "export a checkpoint to ONNX and check parity (needs the train extra)",
    "predict": "batch offline map generation over a nuScenes-format dataset",
    "evaluate": "score predictions: IoU / AP per distance interval, planning success",
    "serve": "run the REST service (with the map viewer at /viewer/)",
    "view": "the map viewer in the browser over a predict output folder",
    "demo": "simulate a short drive, map it with the bundled model, score it",
    "benchmark": "the fixed simulated benchmark: build its worlds, train its arms",
    "realism": "compare a simulated dataset's LiDAR and camera statistics with real data",
    "bench": "time the pipeline per stage and the inference backends side by side on a dataset's frames",
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="superfusion", description="Long-range HD maps from a front camera and a LiDAR.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, help_text in COMMANDS.items():
        try:
            mod = importlib.import_module(f"superfusion.cli.{name}")
        except ModuleNotFoundError as e:
            if e.name != f"superfusion.cli.{name}":
                raise
            continue  # command not built yet
        p = sub.add_parser(name, help=help_text, description=help_text)
        mod.add_arguments(p)
        p.set_defaults(_module=mod)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "command", None):
        parser.print_help()
        return 2
    from superfusion.runtime.errors import SuperfusionError

    try:
        return int(args._module.run(args) or 0)
    except SuperfusionError as e:
        print(f"superfusion {args.command}: error: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
