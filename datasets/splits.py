"""Scene-name splits.

The official nuScenes splits are fixed lists of scene names. The two mini splits are
written here (they are what the simulator's scene names follow); the full-size splits
(train, val, test, train_detect, train_track, ...) come from the nuScenes devkit when it
is installed, since the project does not vendor ~1000 scene names. A custom split is any
list of scene names (``NuScenesReader.sample_tokens(scenes=[...])``) or a text file with
one scene name per line (``load_split_file``).
"""
from __future__ import annotations

import re
from pathlib import Path

from superfusion.runtime.errors import DatasetError

MINI_SPLITS: dict[str, tuple[str, ...]] = {
    "mini_train": ("scene-0061", "scene-0553", "scene-0655", "scene-0757",
                   "scene-0796", "scene-1077", "scene-1094", "scene-1100"),
    "mini_val": ("scene-0103", "scene-0916"),
}

DEVKIT_SPLITS = ("train", "val", "test", "train_detect", "train_track")

# ---- scene names the project knows without the devkit ----------------------------------
# A simulated scene takes a real nuScenes scene name (the devkit's splits are hard-coded
# lists of names): the ten mini scenes first, then further names of the official train
# and val lists. The reader needs these for `train` / `val` without the devkit; the
# simulator (datasets/sim/scenes.py) takes its scene names from here.

LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")

#: the mini scenes, in the order the simulator uses them, with the location of the real scene
MINI = (
    ("scene-0061", "singapore-onenorth", "train"),
    ("scene-0103", "boston-seaport", "val"),
    ("scene-0553", "boston-seaport", "train"),
    ("scene-0655", "boston-seaport", "train"),
    ("scene-0916", "singapore-queenstown", "val"),
    ("scene-0757", "boston-seaport", "train"),
    ("scene-0796", "singapore-queenstown", "train"),
    ("scene-1077", "singapore-hollandvillage", "train"),
    ("scene-1094", "singapore-hollandvillage", "train"),
    ("scene-1100", "singapore-hollandvillage", "train"),
)

# further official train / val scene names (number part), excluding the mini ones
EXTRA_TRAIN = ( '0001', '0002', '0004', '0005', '0006', '0007', '0008', '0009', '0010', '0011', '0019', '0020',
'0021', '0022', '0023', '0024', '0025', '0026', '0027', '0028', '0029', '0030', '0031', '0032',
'0033', '0034', '0041', '0042', '0043', '0044', '0045', '0046', '0047', '0048', '0049', '0050',
'0051', '0052', '0053', '0054', '0055', '0056', '0057', '0058', '0059', '0060', '0062', '0063',
'0064', '0065', '0066', '0067', '0068', '0069', '0070', '0071', '0072', '0073', '0074', '0075',
'0076', '0120', '0121', '0122', '0123', '0124', '0125', '0126', '0127', '0128', '0129', '0130',
'0131', '0132', '0133', '0134', '0135', '0138', '0139', '0149', '0150', '0151', '0152', '0154',
'0155', '0157', '0158', '0159', '0160', '0161', '0162', '0163', '0164', '0165', '0166', '0167',
'0168', '0170', '0171', '0172', '0173', '0174', '0175', '0176', '0177', '0178', '0179', '0180',
'0181', '0182', '0183', '0184', '0185', '0187', '0188', '0190', '0191', '0192', '0193', '0194',
'0195', '0196', '0199', '0200', '0202', '0203', '0204', '0206', '0207', '0208', '0209', '0210',
'0211', '0212', '0213', '0214', '0218', '0219', '0220', '0222', '0224', '0225', '0226', '0227',
'0228', '0229', '0230', '0231', '0232', '0233', '0234', '0235', '0236', '0237', '0238', '0239',
'0240', '0241', '0242', '0243' )
EXTRA_VAL = ( '0003', '0012', '0013', '0014', '0015', '0016', '0017', '0018', '0035', '0036', '0038', '0039',
'0092', '0093', '0094', '0095', '0096', '0097', '0098', '0099', '0100', '0101', '0102', '0104',
'0105', '0106', '0107', '0108', '0109', '0110', '0221', '0268', '0269', '0270', '0271', '0272',
'0273', '0274', '0275', '0276' )




#: a simulated scene's name: the official scene name it takes its split from, then ``-s``
#: and the seed of its world, so that two simulated worlds share no scene name
SIM_SCENE_NAME = re.compile(r"(scene-\d{4})-s(\d+)")


def sim_scene_name(official: str, seed: int) -> str:
    """The name of a simulated scene: ``scene-0061`` of the world with seed 5 is ``scene-0061-s5``."""
    return f"{official}-s{int(seed)}"


def official_scene_name(name: str) -> str:
    """The official nuScenes scene name a (simulated) scene name carries: ``scene-0061-s5`` ->
    ``scene-0061``; any other name is its own."""
    m = SIM_SCENE_NAME.fullmatch(name)
    return m.group(1) if m else name


def _on_dataset(official: list[str] | tuple[str, ...], available: list[str] | None) -> list[str]:
    """A split's official scene names as the dataset calls them: each one replaced by the
    ``available`` scenes that carry it (a simulated world's ``scene-0061-s5``, in dataset
    order), kept as it is when none does."""
    if available is None:
        return list(official)
    carrying: dict[str, list[str]] = {}
    for n in available:
        carrying.setdefault(official_scene_name(n), []).append(n)
    return [n for o in official for n in carrying.get(o, [o])]


def known_scene_splits() -> dict[str, set[str]]:
    """The official train / val membership of the scene names this project knows without
    the devkit: the mini scenes and the names the simulator gives its scenes."""
    known = {"train": set(MINI_SPLITS["mini_train"]), "val": set(MINI_SPLITS["mini_val"])}
    for name, _location, split in MINI:
        known.setdefault(split, set()).add(name)
    known["train"] |= {f"scene-{n}" for n in EXTRA_TRAIN}
    known["val"] |= {f"scene-{n}" for n in EXTRA_VAL}
    return known


def split_scenes(split: str, available: list[str] | None = None) -> list[str]:
    """Scene names of an official split (``mini_train``, ``mini_val``, ``train``, ``val``, ...).

    The full-size splits come from the nuScenes devkit when it is installed. Without it,
    ``train`` / ``val`` still work when every scene in ``available`` (the dataset's scene
    names) is a name whose split is known here (mini scenes, simulated datasets). A
    simulated scene (``scene-0061-s5``) belongs to the splits of the official name it
    carries, and is returned under its own name."""
    if split in MINI_SPLITS:
        return _on_dataset(MINI_SPLITS[split], available)
    if split in DEVKIT_SPLITS:
        try:
            from nuscenes.utils.splits import create_splits_scenes  # pyright: ignore[reportMissingImports] - optional devkit
        except ImportError:
            known = known_scene_splits()
            if split in ("train", "val") and available is not None:
                everything = known["train"] | known["val"]
                if all(official_scene_name(n) in everything for n in available):
                    return [n for n in available if official_scene_name(n) in known[split]]
            raise DatasetError(
                f"split '{split}': the full nuScenes splits need the nuscenes-devkit "
                "(pip install nuscenes-devkit); or pass scenes=[...] / a split file"
            ) from None
        return _on_dataset(create_splits_scenes(verbose=False)[split], available)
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
