"""Versions of the simulator's sensor and terrain model.

A benchmark pins the version it was built with, so it can be rebuilt bit for bit after
the simulator grows: each version is the previous one with a few ``Physics`` fields
changed (``_next``), and nothing of an older version ever changes. Version 1 is the first
simulator; version 2 on are calibrated against real nuScenes with ``superfusion realism``.
What each version changes, why, and the measurements behind it: docs/realism.md
("Physics versions", then one section per version).
"""
from __future__ import annotations

from dataclasses import dataclass, replace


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
    roll_scale: float = 1.0  # scales the terrain's cross-fall and the car's roll sway
    grade_scale: float = 1.0  # scales the terrain's grades (and so its vertical curvature)
    verge_blur_m: float = 4.0  # how far (Gaussian sigma, m) the verges' roughness reaches onto the road
    ground_graze_width: float = 0.45  # deg: width of the calibrated LiDAR's grazing-angle sigmoid
    ground_graze_centre: float = 2.8  # deg: grazing angle at which half the ground returns are detected
    vehicle_lights: bool = False  # head / tail lights and number plates on the vehicles (camera)
    haze_scale: float = 1.0  # haze density relative to the scene's look (camera)
    extra_traffic_per_100m: float = 0.0  # more vehicles per lane and 100 m of the main road (world.extra_traffic)
    isp_sharpen: float = 0.0  # the image processor's unsharp-mask amount (0: none; camera)
    isp_sharpen_sigma: float = 1.0  # px: its Gaussian's sigma
    isp_noise_scale: float = 1.0  # sensor noise left after the processor's denoising, relative to physics 2
    isp_saturation: float = 0.5  # the processor's saturation: the share of the colour (chroma) it keeps
    lidar_intensity_gain: float = 1.0  # scales the calibrated LiDAR's diffuse intensities (not the retro-reflectors')
    lidar_calib_scale: float = 1.0  # scales the LiDAR's written calibration error (the cameras' is unchanged)
    curb_albedo_scale: float = 1.0  # scales the kerbs' albedo in the camera (weathered concrete; the LiDAR's unchanged)
    pitch_sway_scale: float = 1.0  # scales the amplitude of the car's pitch sway (its suspension; terrain)
    pitch_sway_freq_scale: float = 1.0  # scales the frequencies of the car's pitch sway
    cross_fall_scale: float = 1.0  # scales the cross-fall again (on top of roll_scale)
    roll_sway_scale: float = 1.0  # scales the car's roll sway again (on top of roll_scale)
    outward_fall: bool = False  # a divided road's carriageways fall to their outer edges (else: crowned mid-carriageway)
    lidar_return_noise: float = 0.55  # log-sigma of each calibrated-LiDAR return's own intensity noise
    lidar_ground_texture: float = 0.0  # log-sigma of a ground-intensity factor fixed in the world (0: none)
    lidar_ground_texture_m: float = 1.0  # the lattice (m) that factor is drawn on, bilinear between its nodes
    #: share of the roadside frontage that is an open paved lot at road level (car parks, forecourts;
    #: ``world.open_lots``) instead of buildings and verge; no map element is drawn on a lot
    open_lot_share: float = 0.0
    #: log-sigma of a second ground-intensity factor fixed in the world, on the ground off the
    #: carriageway only (sidewalks, verges, medians, kerbs; not the road, not paint), on a
    #: coarser lattice: whole slabs and stretches of sidewalk bright or dark (0: none)
    lidar_side_texture: float = 0.0
    lidar_side_texture_m: float = 6.0  # the lattice (m) of that factor
    lidar_sidewalk_gain: float = 1.0  # scales the sidewalks' diffuse intensity median (LiDAR; the camera's unchanged)
    #: the asphalt's warmth in the camera: red up and blue down by this x U(0.3, 1.5) per scene
    #: (``world.asphalt_tint``; 0: the colourless grey of physics 2-13)
    asphalt_tint: float = 0.0
    #: hatched islands, hatched gores and lane arrows on the main road, about this many each per
    #: 100 m (``world.add_road_hatching``; no map element): stripes that are no crossing
    road_hatching_per_100m: float = 0.0
    #: share of the intersections without zebra crossings, painted or mapped (``world.generate_world``;
    #: the rest as it was): in physics 2-14 every intersection has them, so every training frame whose
    #: map shows a divider across the view also shows a crossing ahead (218 of 218 on sim-v4's trainval)
    bare_intersection_share: float = 0.0


def _next(prev: Physics, **changes) -> Physics:
    """The next version: ``prev`` with these fields changed (and its version number + 1)."""
    return replace(prev, version=prev.version + 1, **changes)


_P1 = Physics(1, terrain=False, lidar_calibrated=False, camera_isp=False, jpeg_quality=90, clutter=False)
_P2 = Physics(2, terrain=True, lidar_calibrated=True, camera_isp=True, jpeg_quality=80, clutter=True)
_P3 = _next(_P2, roll_scale=0.6, grade_scale=0.35, verge_blur_m=1.0, ground_graze_width=0.5, ground_graze_centre=2.4,
            vehicle_lights=True, haze_scale=0.5)
_P4 = _next(_P3, extra_traffic_per_100m=1.5)
_P5 = _next(_P4, haze_scale=0.2, isp_sharpen=1.0, isp_sharpen_sigma=1.5, isp_noise_scale=0.5, isp_saturation=0.42,
            lidar_intensity_gain=1.2)
_P6 = _next(_P5, curb_albedo_scale=0.7)
_P7 = _next(_P6, ground_graze_width=0.3, lidar_calib_scale=0.2)
_P8 = _next(_P7, ground_graze_width=0.55, ground_graze_centre=3.1, pitch_sway_scale=3.0, pitch_sway_freq_scale=2.0)
_P9 = _next(_P8, verge_blur_m=0.8, cross_fall_scale=0.7, roll_sway_scale=2.0)
_P10 = _next(_P9, outward_fall=True)
_P11 = _next(_P10, lidar_return_noise=0.05, lidar_ground_texture=0.7, lidar_ground_texture_m=1.5)
_P12 = _next(_P11, open_lot_share=0.35)
#: physics 11 (no lots) with the ground beside the road bright in long stretches, as real sidewalks
#: return whole ring arcs bright (the realism row ``side_bright_arcs_2m``)
_P13 = _next(_P12, open_lot_share=0.0, lidar_side_texture=0.9, lidar_side_texture_m=8.0, lidar_sidewalk_gain=1.3)
#: physics 13 with the asphalt a warm grey, as the real road (the realism row ``road_saturation_10_30``),
#: and stripes that are no crossing: hatched islands and gores, lane arrows (on trial)
_P14 = _next(_P13, asphalt_tint=0.17, road_hatching_per_100m=1.0)
#: physics 14 with 40 % of the intersections bare of zebras, as real junctions and roundabouts
#: often are (the real scene's false crossings at its roundabout lie on lane lines seen across the view)
_P15 = _next(_P14, bare_intersection_share=0.4)
PHYSICS_MODELS = {p.version: p for p in (_P1, _P2, _P3, _P4, _P5, _P6, _P7, _P8, _P9, _P10, _P11, _P12, _P13,
                                         _P14, _P15)}
PHYSICS_VERSIONS = tuple(sorted(PHYSICS_MODELS))
#: the default for new datasets: physics 13 (bright side ground in long stretches) took 28 %
#: of the real scene's false crossings off lidar_only models over three seeds, at no measured cost on
#: sim-v3's test world. Physics 12 (open lots) stays on trial: trained on, it did not take
#: them off outside the seed spread (docs/realism.md, "What physics 12 changes", "What physics
#: 13 changes")
PHYSICS = 13
