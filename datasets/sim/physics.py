"""Versions of the simulator's sensor and terrain model.

A benchmark pins the version it was built with, so it can be rebuilt bit for bit after
the simulator grows. Version 1 is the first simulator (flat world, returns-only LiDAR with
float intensities, a clean camera saved at JPEG quality 90); version 2 is calibrated
against real nuScenes with ``superfusion realism`` (docs/realism.md): terrain with grades,
crown and undulation; a LiDAR that stores every firing as the real files do, loses the
lowest beams to its own mount, detects surfaces by reflectivity, incidence and range, and
reports integer 0-255 intensities; a camera with sensor noise before its processing, lens
blur, lower saturation, worn paint and JPEG quality 80.
"""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class Physics:
    """What one version of the simulator models."""

    version: int
    terrain: bool  # grades, crown, undulation (else the ground is the plane z = 0)
    #: the calibrated LiDAR: every firing stored (no-returns near the origin, as real LIDAR_TOP
    #: files), the mount, detection by reflectivity x incidence / range, integer 0-255
    #: intensities with retro-reflectors (else: returns only, 97 % detection, floats 0-64)
    lidar_calibrated: bool
    camera_isp: bool  # noise before the processing, lens blur, saturation, worn paint
    jpeg_quality: int
    clutter: bool  # hedges and bushes along the verges


PHYSICS_MODELS = {
    1: Physics(1, terrain=False, lidar_calibrated=False, camera_isp=False, jpeg_quality=90, clutter=False),
    2: Physics(2, terrain=True, lidar_calibrated=True, camera_isp=True, jpeg_quality=80, clutter=True),
}
PHYSICS_VERSIONS = tuple(sorted(PHYSICS_MODELS))
#: the default for new datasets
PHYSICS = max(PHYSICS_VERSIONS)
