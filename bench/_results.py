"""What the bench scripts share: writing their results JSON (scripts run as
``python bench/<name>.py``, so this folder is on their import path)."""
from __future__ import annotations

import json
import os
from pathlib import Path


def write_results(path: str | Path, out: dict) -> None:
    """Stamp the load average at the end into ``out``, write it as JSON to ``path``
    (folders made) and say where."""
    out["loadavg_end"] = os.getloadavg()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(out, indent=1))
    print(f"wrote {path}")
