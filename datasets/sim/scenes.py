"""Scene names and locations for simulated datasets.

The devkit's splits are hard-coded lists of scene names, so a simulated scene takes a
real nuScenes scene name (the tables live in ``datasets.splits``, which the reader
owns): the ten mini scenes first (train and val interleaved so that a small dataset has
both splits), then further names of the official train and val lists. The name carries
its world's seed (``scene-0061-s5``, ``datasets.splits.sim_scene_name``), so that two
simulated worlds share no scene name; the splits and the reader still place it by the
official name it carries.
"""
from __future__ import annotations

from superfusion.datasets.splits import EXTRA_TRAIN, EXTRA_VAL, LOCATIONS, MINI, sim_scene_name

__all__ = ["LOCATIONS", "MINI", "scene_plan"]

def scene_plan(n_scenes: int, seed: int | None = None) -> list[tuple[str, str, str]]:
    """(name, location, split) of the first ``n_scenes`` simulated scenes: the mini scenes,
    then 4 train names per val name from the official lists; with ``seed``, each name as
    the world of that seed calls it (``scene-0061-s5``)."""
    from superfusion.runtime.errors import InputError

    extra = []
    ti = vi = 0
    while len(extra) < max(0, n_scenes - len(MINI)):
        if len(extra) % 5 == 4 and vi < len(EXTRA_VAL):
            name, split = EXTRA_VAL[vi], "val"
            vi += 1
        elif ti < len(EXTRA_TRAIN):
            name, split = EXTRA_TRAIN[ti], "train"
            ti += 1
        elif vi < len(EXTRA_VAL):
            name, split = EXTRA_VAL[vi], "val"
            vi += 1
        else:
            raise InputError("n_scenes", f"at most {len(MINI) + len(EXTRA_TRAIN) + len(EXTRA_VAL)}", str(n_scenes))
        extra.append((f"scene-{name}", LOCATIONS[len(extra) % len(LOCATIONS)], split))
    plan = list(MINI[:n_scenes]) + extra
    if seed is None:
        return plan
    return [(sim_scene_name(name, seed), location, split) for name, location, split in plan]

#: public names of the extra official scene lists (number parts)
EXTRA_TRAIN = EXTRA_TRAIN
EXTRA_VAL = EXTRA_VAL
