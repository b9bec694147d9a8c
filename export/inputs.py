"""Sensor data -> the network's input tensors.

``network_inputs`` lives in ``runtime.inputs`` (torch-free, the ONNX engine feeds the
same arrays); ``to_tensors`` only wraps the arrays.
"""
from __future__ import annotations

import numpy as np

from superfusion.runtime.inputs import network_inputs

__all__ = ["network_inputs", "to_tensors"]


def to_tensors(arrays: dict[str, np.ndarray]):
    """dict of arrays -> dict of torch tensors (shared memory)."""
    import torch

    return {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in arrays.items()}
