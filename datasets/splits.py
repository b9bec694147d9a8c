"""Scene-name splits.

The official nuScenes splits are fixed lists of scene names. The two mini splits are
written here (they are what the simulator's scene names follow); the full-size splits
(train, val, test, train_detect, train_track, ...) come from the nuScenes devkit when it
is installed, since the project does not vendor ~1000 scene names. A custom split is any
list of scene names (``NuScenesReader.sample_tokens(scenes=[...])``) or a text file with
one scene name per line (``load_split_file``).
"""
from __future__ import annotations

from pathlib import Path

from superfusion.runtime.errors import DatasetError

MINI_SPLITS: dict[str, tuple[str, ...]] = {
    "mini_train": ("scene-0061", "scene-0553", "scene-0655", "scene-0757",
                   "scene-0796", "scene-1077", "scene-1094", "scene-1100"),
    "mini_val": ("scene-0103", "scene-0916"),
}

DEVKIT_SPLITS = ("train", "val", "test", "train_detect", "train_track")


def known_scene_splits() -> dict[str, set[str]]:
    """The official train / val membership of the scene names this project knows without
    the devkit: the mini scenes and the names the simulator gives its scenes."""
    known = {"train": set(MINI_SPLITS["mini_train"]), "val": set(MINI_SPLITS["mini_val"])}
    try:
        from . import sim_scenes
    except ImportError:
        return known
    for name, _location, split in getattr(sim_scenes, "MINI", ()):
        known.setdefault(split, set()).add(name)
    for attr, split in (("_EXTRA_TRAIN", "train"), ("_EXTRA_VAL", "val")):
        known[split] |= {n if n.startswith("scene-") else f"scene-{n}" for n in getattr(sim_scenes, attr, ())}
    return known


def split_scenes(split: str, available: list[str] | None = None) -> list[str]:
    """Scene names of an official split (``mini_train``, ``mini_val``, ``train``, ``val``, ...).

    The full-size splits come from the nuScenes devkit when it is installed. Without it,
    ``train`` / ``val`` still work when every scene in ``available`` (the dataset's scene
    names) is a name whose split is known here (mini scenes, simulated datasets)."""
    if split in MINI_SPLITS:
        return list(MINI_SPLITS[split])
    if split in DEVKIT_SPLITS:
        try:
            from nuscenes.utils.splits import create_splits_scenes  # optional dependency
        except ImportError:
            known = known_scene_splits()
            if split in ("train", "val") and available is not None:
                everything = known["train"] | known["val"]
                if all(n in everything for n in available):
                    return [n for n in available if n in known[split]]
            raise DatasetError(
                f"split '{split}': the full nuScenes splits need the nuscenes-devkit "
                "(pip install nuscenes-devkit); or pass scenes=[...] / a split file"
            ) from None
        return list(create_splits_scenes(verbose=False)[split])
    raise DatasetError(
        f"split '{split}': expected one of {sorted(MINI_SPLITS) + list(DEVKIT_SPLITS)}, "
        "or use a custom list of scene names"
    )


def load_split_file(path: str | Path) -> list[str]:
    """Scene names from a text file, one per line ('#' starts a comment)."""
    p = Path(path)
    if not p.is_file():
        raise DatasetError(f"split file not found: {p}")
    names = []
    for line in p.read_text().splitlines():
        line = line.split("#", 1)[0].strip()
        if line:
            names.append(line)
    return names
