"""The one results writer of the bench scripts (scripts run as ``python bench/<name>.py``,
so this folder is on their import path): every bench/results/*.json is written here."""
from __future__ import annotations

import json
import os
from pathlib import Path


def write_results(path: str | Path, out: dict, indent: int = 1, say: bool = True) -> None:
    """Stamp the load average at the end into ``out`` ("loadavg_end", the writer's one
    standard key: on a shared machine the figures are read with it), write it as JSON to
    ``path`` (folders made) and, with ``say``, print where."""
    out["loadavg_end"] = os.getloadavg()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(out, indent=indent))
    if say:
        print(f"wrote {path}")
