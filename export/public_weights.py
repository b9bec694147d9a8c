"""Seeded random weights for a state dict in the authors' layout, from numpy alone.

The parity fixtures (scripts/public_reference.py, run under the authors' code) and the
tests that check this project's ``public`` network against them (tests/test_public_model.py)
both need the SAME random weights, but the weights of the full network are ~300 MB, far
too much to store. Instead each tensor is drawn from its own numpy generator seeded by
(seed, crc32 of its name), so either side rebuilds it from the name and shape alone, in any
order, with any torch version.

This file imports nothing but numpy and the standard library, so a script can load it by
path (``importlib.util.spec_from_file_location``) without installing the project.

Draws, by what the name and shape say the tensor is:

- ``*.num_batches_tracked``: 0 (int64);
- ``*.running_mean``: normal(0, 0.1); ``*.running_var``: uniform(0.5, 1.5);
- a 1-D ``*.weight`` (a norm layer's scale): uniform(0.5, 1.5);
- a 1-D ``*bias`` (incl. ``in_proj_bias``): normal(0, 0.1);
- any other float tensor (conv / linear / attention weights): normal(0, 1 / sqrt(fan_in)),
  fan_in = the product of all dimensions but the first.
"""
from __future__ import annotations

import zlib

import numpy as np


def seeded_tensor(name: str, shape: tuple[int, ...], seed: int = 0, dtype: str = "float32") -> np.ndarray:
    """The tensor called ``name`` of ``shape`` (see the module docstring for the draws)."""
    shape = tuple(int(s) for s in shape)
    if name.endswith("num_batches_tracked") or dtype == "int64":
        return np.zeros(shape, dtype=np.int64)
    rng = np.random.default_rng([int(seed), zlib.crc32(name.encode("utf-8"))])
    leaf = name.rsplit(".", 1)[-1]
    if leaf == "running_mean":
        x = rng.normal(0.0, 0.1, shape)
    elif leaf == "running_var":
        x = rng.uniform(0.5, 1.5, shape)
    elif len(shape) == 1 and leaf == "weight":
        x = rng.uniform(0.5, 1.5, shape)
    elif len(shape) == 1 and leaf.endswith("bias"):
        x = rng.normal(0.0, 0.1, shape)
    else:
        fan_in = int(np.prod(shape[1:])) if len(shape) > 1 else 1
        x = rng.normal(0.0, 1.0 / np.sqrt(max(fan_in, 1)), shape)
    return x.astype(np.float32)


def seeded_state_dict(layout: list[tuple[str, tuple[int, ...], str]], seed: int = 0,
                      skip: tuple[str, ...] = ()) -> dict[str, np.ndarray]:
    """{name: array} for every (name, shape, dtype) of ``layout`` whose name does not start
    with one of ``skip`` (e.g. the authors' derived buffers ``lss.dx``, ``lss.frustum``)."""
    return {n: seeded_tensor(n, s, seed, d) for n, s, d in layout if not n.startswith(skip)}


def read_layout(path: str) -> list[tuple[str, tuple[int, ...], str]]:
    """The (name, shape, dtype) rows of a state-dict layout file: one tab-separated line each,
    ``name<TAB>(d0, d1, ...)<TAB>torch.float32`` (the format of the authors' key list)."""
    rows = []
    with open(path, encoding="utf-8") as f:
        for line in f:
            if not line.strip():
                continue
            name, shape, dtype = line.rstrip("\n").split("\t")
            dims = tuple(int(d) for d in shape.strip("()").replace(" ", "").split(",") if d)
            rows.append((name, dims, "int64" if "int64" in dtype else "float32"))
    return rows
