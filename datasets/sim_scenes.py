"""Scene names and locations for simulated datasets.

The devkit's splits are hard-coded lists of scene names, so a simulated scene takes a
real nuScenes scene name: the ten mini scenes first (train and val interleaved so that a
small dataset has both splits), then further names of the official train and val lists.
"""
from __future__ import annotations

LOCATIONS = ("singapore-onenorth", "singapore-hollandvillage", "singapore-queenstown", "boston-seaport")

#: the mini scenes, in the order used, with the location of the real scene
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
_EXTRA_TRAIN = ( '0001', '0002', '0004', '0005', '0006', '0007', '0008', '0009', '0010', '0011', '0019', '0020',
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
_EXTRA_VAL = ( '0003', '0012', '0013', '0014', '0015', '0016', '0017', '0018', '0035', '0036', '0038', '0039',
'0092', '0093', '0094', '0095', '0096', '0097', '0098', '0099', '0100', '0101', '0102', '0104',
'0105', '0106', '0107', '0108', '0109', '0110', '0221', '0268', '0269', '0270', '0271', '0272',
'0273', '0274', '0275', '0276' )


def scene_plan(n_scenes: int) -> list[tuple[str, str, str]]:
    """(name, location, split) of the first ``n_scenes`` simulated scenes: the mini scenes,
    then 4 train names per val name from the official lists."""
    from superfusion.runtime.errors import InputError

    extra = []
    ti = vi = 0
    while len(extra) < max(0, n_scenes - len(MINI)):
        if len(extra) % 5 == 4 and vi < len(_EXTRA_VAL):
            name, split = _EXTRA_VAL[vi], "val"
            vi += 1
        elif ti < len(_EXTRA_TRAIN):
            name, split = _EXTRA_TRAIN[ti], "train"
            ti += 1
        elif vi < len(_EXTRA_VAL):
            name, split = _EXTRA_VAL[vi], "val"
            vi += 1
        else:
            raise InputError("n_scenes", f"at most {len(MINI) + len(_EXTRA_TRAIN) + len(_EXTRA_VAL)}", str(n_scenes))
        extra.append((f"scene-{name}", LOCATIONS[len(extra) % len(LOCATIONS)], split))
    return list(MINI[:n_scenes]) + extra

#: public names of the extra official scene lists (number parts)
EXTRA_TRAIN = _EXTRA_TRAIN
EXTRA_VAL = _EXTRA_VAL
