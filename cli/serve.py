"""``superfusion serve``: the REST service under uvicorn."""
from __future__ import annotations

import argparse
import os


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--model", required=True, help="path of the .onnx model")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--workers", type=int, default=1, help="worker processes (each loads the model)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads per inference")
    p.add_argument("--max-concurrency", type=int, default=2, help="inferences at once per worker")
    p.add_argument("--log-level", default="info")


def run(args) -> int:
    from superfusion.runtime.errors import ModelError

    if not os.path.isfile(args.model):
        raise ModelError(f"--model: no such file {args.model!r}")
    import uvicorn

    os.environ["SUPERFUSION_MODEL"] = os.path.abspath(args.model)
    os.environ["SUPERFUSION_THREADS"] = str(args.threads)
    os.environ["SUPERFUSION_MAX_CONCURRENCY"] = str(args.max_concurrency)
    uvicorn.run("superfusion.service.main:app_from_env", factory=True, host=args.host, port=args.port,
                workers=args.workers, log_level=args.log_level)
    return 0
