"""Sensor data -> the network's input tensors.

The numpy work is ``runtime.inputs.network_inputs`` (re-exported here), the one path
shared by training, the export's parity checks and the ONNX engine; ``to_tensors``
only wraps its arrays for torch.
"""
from __future__ import annotations

import numpy as np

from superfusion.runtime.inputs import network_inputs

__all__ = ["network_inputs", "to_tensors"]


def to_tensors(arrays: dict[str, np.ndarray]):
    """dict of arrays -> dict of torch tensors (shared memory)."""
    import torch

    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
