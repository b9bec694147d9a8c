"""``superfusion import-checkpoint``: turn another implementation's trained weights into an
ordinary project checkpoint (then ``export``, ``predict``, ``serve``, ``bench`` take it).

Sources: ``superfusion-public``, the authors' released SuperFusion checkpoint (``model.pt``
of github haomo-ai/SuperFusion), into the ``public`` architecture (export/public.py). Their
file is read on the CPU with ``torch.load(weights_only=True)``; none of their code, nor
torch-scatter or inplace_abn, is needed."""
from __future__ import annotations

import argparse
import json

SOURCES = ("superfusion-public",)


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("checkpoint", help="the file to import (for superfusion-public: their runs/model.pt)")
    p.add_argument("--from", dest="source", required=True, choices=SOURCES,
                   help="what the file is: superfusion-public = the authors' released SuperFusion")
    p.add_argument("--out", required=True, help="where to write the project checkpoint, e.g. runs/public/model.pt")


def run(args: argparse.Namespace) -> int:
    from superfusion.export.public_import import import_checkpoint

    summary = import_checkpoint(args.checkpoint, args.out)
    dropped = summary["dropped"]
    print(f"imported {summary['imported']} tensors ({summary['parameters']:,} parameters) of "
          f"{summary['source_entries']} entries from {args.checkpoint}"
          + (f" (their epoch {summary['epoch']})" if summary["epoch"] is not None else ""))
    print(f"dropped {len(dropped)} entries their forward never uses or that follow from the config: "
          + json.dumps(sorted({d.rsplit('.', 2)[0] if 'up1_direction' in d else d for d in dropped})))
    print(f"wrote {summary['out']}; next: superfusion export --checkpoint {summary['out']} --out MODEL.onnx")
    return 0
