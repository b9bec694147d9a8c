"""``superfusion request``: one frame of a nuScenes-format dataset as a ready REST request.

``superfusion request --dataroot D --out DIR [--sample TOKEN] [--sweeps N | --model M]``
writes into DIR the parts ``POST /v1/map`` takes and the curl command that sends them
(``superfusion.jobs.request``: its docstring lists the files).
"""
from __future__ import annotations

import argparse
from pathlib import Path

from superfusion.jobs.request import DEFAULT_SWEEPS, DEFAULT_URL


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--dataroot", required=True, help="nuScenes-format dataset folder")
    p.add_argument("--version", default="v1.0-mini")
    p.add_argument("--sample", default=None,
                   help="sample token (default: the dataset's first sample with --sweeps earlier sweeps)")
    p.add_argument("--out", required=True, help="folder to write the request into (created)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--sweeps", type=int, default=None,
                   help=f"earlier LiDAR sweeps to send (default {DEFAULT_SWEEPS}, the bundled model's)")
    g.add_argument("--model", default=None, help="send as many earlier sweeps as this .onnx model was trained with")
    p.add_argument("--url", default=DEFAULT_URL, help=f"the service in the printed curl line (default {DEFAULT_URL})")


def run(args) -> int:
    from superfusion.jobs.request import curl_line, model_sweeps, write_request

    sweeps = model_sweeps(args.model) if args.model else (DEFAULT_SWEEPS if args.sweeps is None else args.sweeps)
    req = write_request(args.dataroot, args.out, version=args.version, sample=args.sample, sweeps=sweeps)
    print(f"request: sample {req['token']} ({req['sweeps']} earlier sweeps) -> {req['out']}")
    for w in req["warnings"]:
        print(f"warning: {w}")
    print(f"send it (from {req['out']}; or sh {Path(req['out']) / 'curl.sh'}):")
    print(curl_line(req["parts"], args.url))
    return 0
