"""Versions of the simulator's sensor and terrain model.

A benchmark pins the version it was built with, so it can be rebuilt bit for bit after
the simulator grows. Version 1 is the first simulator (flat world, returns-only LiDAR with
float intensities, a clean camera saved at JPEG quality 90); version 2 is calibrated
against real nuScenes with ``superfusion realism`` (docs/realism.md): terrain with grades,
crown and undulation; a LiDAR that stores every firing as the real files do, loses the
lowest beams to its own mount, detects surfaces by reflectivity, incidence and range, and
reports integer 0-255 intensities; a camera with sensor noise before its processing, lens
blur, lower saturation, worn paint and JPEG quality 80. Version 3 keeps version 2 and
corrects the rows it still missed on held-out worlds: a smooth carriageway (the verges'
roughness reached metres onto the road and shook the car's pitch and roll by 1-2 degrees
from one key frame to the next), gentler grades, cross-fall and roll sway, ground detected a
little more often at grazing incidence (the real sensor keeps about one ground return at
50-90 m a sweep), and a camera whose far road is as contrasted as the real one: less haze
at range and vehicles with lights and number plates (in real images the bright details of cars ahead dominate the far road).
Version 4 keeps version 3 and adds traffic: about 1.5 more moving vehicles per lane and
100 m of the main road and a queue of one or two cars ahead of the one the ego follows
(``world.extra_traffic``), since the far road of real images is full of cars.
Version 5 keeps version 4 and processes the camera image as a real image processor does:
it denoises (half the noise of physics 2 is left), then sharpens the luminance (an unsharp
mask, amount 1.0 at sigma 1.5 px) and keeps less colour (0.42 instead of 0.5), and the haze
is thinner (0.2 of physics 2's density); the far road's thin markings and cars were too
faint (their contrast 0.6 x real) and the image too flat. Its LiDAR reports the diffuse
returns' intensities 1.2 x brighter (they were ~0.84 x real on the calibration world).
Version 6 keeps version 5 with weathered kerbs: their albedo in the camera is 0.7 x (0.46
instead of 0.66, brighter than the paint before); in the real images the brightest pixels
of the road 10-30 m ahead are paint and car lights, in physics 5's they were the kerb's
bright strip (that band's contrast was 1.3-1.6 x real on every world).
Version 7 keeps version 6 with a LiDAR whose written calibration is 5 x more accurate than
the cameras' (0.05-0.1 deg, 0.5-1 cm: the LiDAR is the rig's reference; the cameras keep their
0.25-0.5 deg error, so the fusion's misalignment stays) and fewer ground returns at the
shallowest grazing angles (the sigmoid's width 0.3 instead of 0.5 deg). The LiDAR's 0.25-0.5
deg error of physics 2-6 tilted the whole sweep: at 80 m it moved the ground by 0.35-0.7 m,
out of the real sensor's far-ground band in most frames, and it added its own pitch and roll to
the terrain's.
Version 8 keeps version 7 with a car that pitches more on its suspension: the pitch sway's
amplitudes 3 x (0.09-0.3 deg per term) at twice the frequencies (0.3-1.2 Hz, the body's
pitch modes; same random draws), and ground returns that thin out from a steeper grazing
angle (half detected at 3.1 instead of 2.4 deg, the sigmoid's width 0.55). In the real scene
the near ground's pitch changes by a median 0.27 deg from one key frame to the next, in
physics 7's 20-second scenes by 0.08-0.16; and where the real sweep's ground ring at 30-50 m
lies 0.2-0.5 m off the ego frame's ground in about half the frames (the car's pitch), the
physics-7 ring stayed on it and was detected more often: twice the real ground returns there.
Version 9 keeps version 8 with a car that rolls less with the road's edge and more on its
suspension: the verges' roughness reaches 0.8 instead of 1.0 m onto the road (Gaussian
sigma), the cross-fall is 0.7 x physics 8's and the roll sway's amplitudes 2 x (same random
draws). In physics 8 the car's roll came mostly from the rough verge under its kerb-side
wheels, so a scene's roll spread depended on how close its drive ran to the road's edge:
0.46-1.86 deg between scenes, and a world of three scenes fell out of the real band
(1.10 deg) on one side or the other.
Version 10 keeps version 9 with divided roads whose carriageways each fall from the median
to their outer edge (one cross-fall across the carriageway, the usual design of a divided
road) instead of being crowned in their middle. With the crown in the middle, a car in the
inner lane had it on its right and one in the outer lane on its left, so the ground plane
ahead rolled one way or the other by lane, and worlds of ten scenes spread their roll over
all frames to 1.5-1.6 x the real scene's on three of six fresh worlds; the within-scene
roll is unchanged.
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
PHYSICS_MODELS = {p.version: p for p in (_P1, _P2, _P3, _P4, _P5, _P6, _P7, _P8, _P9, _P10)}
PHYSICS_VERSIONS = tuple(sorted(PHYSICS_MODELS))
#: the default for new datasets
PHYSICS = max(PHYSICS_VERSIONS)
