"""nuScenes map metres <-> WGS84 longitude / latitude, for GeoJSON that GIS tools place right.

Each nuScenes location's map frame is anchored at a published reference point, the map's
south-west corner (latitude, longitude below, as the nuScenes devkit's pose-export script
lists them), with x pointing east and y north. A point (x, y) metres lies at distance
hypot(x, y) along the bearing atan2(x, y) (clockwise from north) from the reference; the
great-circle destination formula on a sphere of the WGS84 equatorial radius turns that into
longitude / latitude (under a centimetre from an ellipsoidal solution over a few km). The
simulator writes its worlds under the same location names, so simulated maps land on the
same streets of the globe as real ones.
"""
from __future__ import annotations

import numpy as np

from .errors import InputError

#: location -> (latitude, longitude) of its map's south-west corner, degrees
MAP_ORIGINS = {
    "boston-seaport": (42.336849169438615, -71.05785369873047),
    "singapore-onenorth": (1.2882100868743724, 103.78475189208984),
    "singapore-hollandvillage": (1.2993652317780957, 103.78217697143555),
    "singapore-queenstown": (1.2782562240223188, 103.76741409301758),
}
EARTH_RADIUS_M = 6378137.0
#: decimal places of written longitudes / latitudes (1e-8 deg ~ 1 mm)
DEGREE_DECIMALS = 8


def _origin(location: str) -> tuple[float, float]:
    if location not in MAP_ORIGINS:
        raise InputError("location", f"one of {sorted(MAP_ORIGINS)} (a nuScenes map location)", repr(location))
    lat, lon = MAP_ORIGINS[location]
    return np.radians(lat), np.radians(lon)


def to_wgs84(location: str, xy) -> np.ndarray:
    """(N, 2) map metres (x east, y north) of ``location`` -> (N, 2) [longitude, latitude]
    degrees, GeoJSON's axis order."""
    lat1, lon1 = _origin(location)
    xy = np.asarray(xy, np.float64).reshape(-1, 2)
    d = np.hypot(xy[:, 0], xy[:, 1]) / EARTH_RADIUS_M
    theta = np.arctan2(xy[:, 0], xy[:, 1])
    lat2 = np.arcsin(np.sin(lat1) * np.cos(d) + np.cos(lat1) * np.sin(d) * np.cos(theta))
    lon2 = lon1 + np.arctan2(np.sin(theta) * np.sin(d) * np.cos(lat1), np.cos(d) - np.sin(lat1) * np.sin(lat2))
    return np.column_stack([np.degrees(lon2), np.degrees(lat2)])


def from_wgs84(location: str, lonlat) -> np.ndarray:
    """The inverse of ``to_wgs84``: (N, 2) [longitude, latitude] degrees -> map metres."""
    lat1, lon1 = _origin(location)
    ll = np.radians(np.asarray(lonlat, np.float64).reshape(-1, 2))
    lon2, lat2 = ll[:, 0], ll[:, 1]
    dlon = lon2 - lon1
    a = np.sin((lat2 - lat1) / 2) ** 2 + np.cos(lat1) * np.cos(lat2) * np.sin(dlon / 2) ** 2
    d = 2 * np.arcsin(np.sqrt(np.clip(a, 0, 1)))
    theta = np.arctan2(np.sin(dlon) * np.cos(lat2), np.cos(lat1) * np.sin(lat2) - np.sin(lat1) * np.cos(lat2) * np.cos(dlon))
    r = d * EARTH_RADIUS_M
    return np.column_stack([r * np.sin(theta), r * np.cos(theta)])


def lonlat_list(location: str, xy) -> list:
    """``to_wgs84`` rounded for writing: [[lon, lat], ...]."""
    return np.round(to_wgs84(location, xy), DEGREE_DECIMALS).tolist()
