"""The viewer's frames over a dataset: the ``service.viewer.FrameSource`` that
``superfusion view`` gives the map viewer (camera, LiDAR and GT of the run's dataset),
here so that the service reads the dataset without importing the reader.
"""
from __future__ import annotations

from pathlib import Path


class DatasetFrames:
    """``service.viewer.FrameSource`` over the nuScenes-format dataset a run mapped."""

    def __init__(self, dataroot: str | Path, version: str):
        from superfusion.datasets.nuscenes import NuScenesReader

        self.reader = NuScenesReader(dataroot, version)

    def camera(self, token: str) -> tuple[bytes, str]:
        path = self.reader.path(self.reader.key_sample_data(token, "CAM_FRONT"))
        media = "image/png" if path.suffix.lower() == ".png" else "image/jpeg"
        return path.read_bytes(), media

    def frame(self, token: str):
        from superfusion.runtime.errors import DatasetError

        frame = self.reader.frame(token, skip_missing_sweeps=True)
        try:
            gt = self.reader.map_elements(token)
        except DatasetError:  # no map expansion for this location
            gt = None
        return frame, gt

    def gt_global(self, location: str, box: tuple[float, float, float, float]):
        import numpy as np

        from superfusion.runtime.errors import DatasetError

        try:
            return self.reader.map_expansion(location).elements_in_patch(np.eye(4), box)
        except DatasetError:
            return None
