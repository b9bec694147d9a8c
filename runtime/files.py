"""Atomic file writes: a crash leaves either the old file or the whole new one.

Every writer of the project's outputs (batch predictions, checkpoints, caches, JSON,
depth images) goes through ``atomic_path``: it hands out a temporary name beside the
target (``.<name>.<pid>.tmp``), and renames it over the target only when the block
finished without an exception; on an exception the temporary file is removed.
"""
from __future__ import annotations

import contextlib
import os
from pathlib import Path
from typing import Iterator


def temp_name(path: str | Path) -> Path:
    """The temporary name ``atomic_path`` uses for ``path`` in this process."""
    path = Path(path)
    return path.with_name(f".{path.name}.{os.getpid()}.tmp")


@contextlib.contextmanager
def atomic_path(path: str | Path, fsync: bool = False) -> Iterator[Path]:
    """``with atomic_path(p) as tmp: write tmp`` -> ``p`` appears whole, or not at all.
    With ``fsync`` the data is flushed to disk before the rename."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = temp_name(path)
    try:
        yield tmp
        if fsync:
            with open(tmp, "rb") as f:
                os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_atomic(path: str | Path, data: bytes | str, fsync: bool = True) -> Path:
    """Write ``data`` (text is UTF-8) to ``path`` atomically; returns the path."""
    path = Path(path)
    with atomic_path(path, fsync=fsync) as tmp:
        tmp.write_bytes(data.encode() if isinstance(data, str) else data)
    return path


def safe_name(name: str) -> str:
    """A scene name or sample token as a file name: letters, digits, '.', '_' and '-'
    only, no leading dot (so "../x" cannot write outside the output folder)."""
    import re

    s = re.sub(r"[^A-Za-z0-9._-]", "_", str(name)).lstrip(".")
    return s or "_"
