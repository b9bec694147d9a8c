"""JSON-ready copies of results: NaN / inf become null ("no data"), numpy scalars plain numbers."""
from __future__ import annotations

import math

import numpy as np


def jsonable(obj):
    """``obj`` with non-finite floats as None and numpy scalars as Python numbers (recursing
    into dicts, lists and tuples); JSON has no NaN."""
    if isinstance(obj, np.generic):
        obj = obj.item()
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [jsonable(v) for v in obj]
    return obj
