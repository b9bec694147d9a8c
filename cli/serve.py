"""``superfusion serve``: the REST service under uvicorn."""
from __future__ import annotations

import argparse
import os


def add_arguments(p: argparse.ArgumentParser) -> None:
    from superfusion.runtime.registry import cli_choices

    p.add_argument("--model", required=True, help="path of the .onnx model")
    p.add_argument("--host", default="127.0.0.1")
    p.add_argument("--port", type=int, default=8000)
    p.add_argument("--workers", type=int, default=1, help="worker processes (each loads the model)")
    p.add_argument("--threads", type=int, default=1, help="onnxruntime intra-op threads per inference")
    p.add_argument("--backend", choices=cli_choices("serve"), default="auto",
                   help="inference backend; auto (default): the fastest of onnxruntime and OpenVINO's (where "
                        "it is installed) whose argmax agrees with onnxruntime's on the bundled example frame, "
                        "timed on this CPU; the choice is cached (--backend-cache), GET /v1/model says it")
    p.add_argument("--backend-cache", default=None, metavar="DIR|off",
                   help="folder where --backend auto keeps its choice and timings per model file, CPU, runtime "
                        "versions and thread count, so that the next start skips the trial; off: measure at "
                        "every start (default: $SUPERFUSION_CACHE_DIR, else $XDG_CACHE_HOME/superfusion, else "
                        "~/.cache/superfusion)")
    p.add_argument("--max-concurrency", type=int, default=2, help="inferences at once per worker")
    p.add_argument("--log-level", default="info")
    p.add_argument("--max-header-bytes", type=int, default=None,
                   help="request line + headers of at most this many bytes, else 431 (default 65536)")
    p.add_argument("--header-timeout", type=float, default=None, metavar="S",
                   help="a request's headers must arrive within S seconds, else 408 and the connection closes "
                        "(default 10)")
    p.add_argument("--body-min-rate", type=float, default=None, metavar="BYTES_PER_S",
                   help="after a 10 s grace, an upload must arrive at this average rate, else 408 (default 16384)")
    p.add_argument("--max-connections", type=int, default=None,
                   help="open connections per worker; more get 503 at once (default 512)")
    p.add_argument("--drives-dir", default=None, metavar="DIR",
                   help="turn on the drive routes (/v1/drives: one global map per drive, growing frame by frame); "
                        "each drive's map is kept under DIR, shared by the workers, and resumed after a restart")
    p.add_argument("--drive-max-open", type=int, default=None, help="open drives at once, more get 429 (default 64)")
    p.add_argument("--drive-max-frames", type=int, default=None, help="frames per drive, more get 413 (default 20000)")
    p.add_argument("--drive-max-tiles", type=int, default=None,
                   help="64 m map tiles per drive, more get 413 (default 4096)")
    p.add_argument("--drive-idle", type=float, default=None, metavar="S",
                   help="delete a drive that has had no frame for S seconds (default 3600)")
    p.add_argument("--drive-reorder-window", type=float, default=None, metavar="S",
                   help="accept frames up to S seconds older than a drive's newest (by their timestamp); "
                        "older ones get 409 (default 30)")
    p.add_argument("--allow-no-auth", action="store_true",
                   help="serve on a non-loopback address WITHOUT a bearer token (SUPERFUSION_API_TOKEN unset); "
                        "refused otherwise")


def _loopback(host: str) -> bool:
    import ipaddress

    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


def run(args) -> int:
    from superfusion.runtime.errors import InputError, ModelError

    if not os.path.isfile(args.model):
        raise ModelError(f"--model: no such file {args.model!r}")
    from superfusion.service.settings import tokens_from_env

    try:  # any of the three token variables turns auth on (a tokens file that cannot be read: an error)
        token = os.environ.get("SUPERFUSION_API_TOKEN") or bool(tokens_from_env())
    except ValueError as e:
        raise InputError("SUPERFUSION_API_TOKENS_FILE", "a readable file of bearer tokens, one a line", str(e)) from None
    if not token and not _loopback(args.host):
        if not args.allow_no_auth:
            raise InputError("--host", "a loopback address, or SUPERFUSION_API_TOKEN (or _TOKENS, _TOKENS_FILE) "
                             "set, or --allow-no-auth",
                             f"{args.host} without a token (anyone who reaches it could use the service)")
        print("WARNING: superfusion serve listens on {0} WITHOUT authentication (--allow-no-auth); set "
              "SUPERFUSION_API_TOKEN (or SUPERFUSION_API_TOKENS / SUPERFUSION_API_TOKENS_FILE) to require a "
              "bearer token".format(args.host), flush=True)
    import uvicorn

    os.environ["SUPERFUSION_MODEL"] = os.path.abspath(args.model)
    os.environ["SUPERFUSION_THREADS"] = str(args.threads)
    os.environ["SUPERFUSION_BACKEND"] = args.backend
    if args.backend_cache is not None:
        os.environ["SUPERFUSION_CACHE_DIR"] = args.backend_cache  # (read by runtime.engine.backend_cache_dir)
    os.environ["SUPERFUSION_MAX_CONCURRENCY"] = str(args.max_concurrency)
    if args.drives_dir:
        os.makedirs(args.drives_dir, exist_ok=True)
        os.environ["SUPERFUSION_DRIVES_DIR"] = os.path.abspath(args.drives_dir)
    limits = {"--max-header-bytes": ("SUPERFUSION_MAX_HEADER_BYTES", args.max_header_bytes),
              "--header-timeout": ("SUPERFUSION_HEADER_TIMEOUT_S", args.header_timeout),
              "--body-min-rate": ("SUPERFUSION_BODY_MIN_BYTES_PER_S", args.body_min_rate),
              "--max-connections": ("SUPERFUSION_MAX_CONNECTIONS", args.max_connections),
              "--drive-max-open": ("SUPERFUSION_DRIVE_MAX_OPEN", args.drive_max_open),
              "--drive-max-frames": ("SUPERFUSION_DRIVE_MAX_FRAMES", args.drive_max_frames),
              "--drive-max-tiles": ("SUPERFUSION_DRIVE_MAX_TILES", args.drive_max_tiles),
              "--drive-idle": ("SUPERFUSION_DRIVE_IDLE_S", args.drive_idle),
              "--drive-reorder-window": ("SUPERFUSION_DRIVE_REORDER_WINDOW_S", args.drive_reorder_window)}
    for flag, (name, value) in limits.items():
        if value is not None:
            if value <= 0:
                raise InputError(flag, "a positive number", str(value))
            os.environ[name] = str(value)  # (read by service.settings.TransportLimits.from_env in each worker)
    # the h11 protocol with header size / time, body rate and connection limits (service.transport),
    # not httptools, which bounds no header
    uvicorn.run("superfusion.service.main:app_from_env", factory=True, host=args.host, port=args.port,
                workers=args.workers, log_level=args.log_level, http="superfusion.service.transport:LimitedH11Protocol",
                timeout_keep_alive=5)
    return 0
