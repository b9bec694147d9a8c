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


def split_scenes(split: str) -> list[str]:
    """Scene names of an official split (``mini_train``, ``mini_val``, ``train``, ``val``, ...)."""
    if split in MINI_SPLITS:
        return list(MINI_SPLITS[split])
    if split in DEVKIT_SPLITS:
        try:
            from nuscenes.utils.splits import create_splits_scenes  # optional dependency
        except ImportError:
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
