"""Geodetic <-> local ENU conversion about an origin (the search area's south-west corner):
the one definition the companion and the simulator both use."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

# WGS-84 radii; a local tangent plane is accurate to centimetres over a 6 km area.
_WGS84_A_M = 6378137.0
_WGS84_E2 = 6.69437999014e-3


@dataclass(frozen=True)
class GeoOrigin:
    """Latitude/longitude of the ENU origin (south-west corner of the search area)."""

    lat_deg: float
    lon_deg: float
    alt_amsl_m: float = 0.0

    def _radii_m(self) -> tuple[float, float]:
        s = math.sin(math.radians(self.lat_deg))
        w = math.sqrt(1.0 - _WGS84_E2 * s * s)
        meridian = _WGS84_A_M * (1.0 - _WGS84_E2) / (w**3)
        prime_vertical = _WGS84_A_M / w
        return meridian, prime_vertical

    def to_enu_m(self, lat_deg: np.ndarray, lon_deg: np.ndarray) -> np.ndarray:
        """(..., 2) east/north metres of geodetic points."""
        r_n, r_e = self._radii_m()
        north = np.radians(np.asarray(lat_deg) - self.lat_deg) * r_n
        east = np.radians(np.asarray(lon_deg) - self.lon_deg) * r_e * math.cos(
            math.radians(self.lat_deg)
        )
        return np.stack([east, north], axis=-1)

    def to_lat_lon_deg(self, pos_enu_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Latitude and longitude in degrees of (..., 2) ENU points."""
        r_n, r_e = self._radii_m()
        pos = np.asarray(pos_enu_m, dtype=np.float64)
        lat = self.lat_deg + np.degrees(pos[..., 1] / r_n)
        lon = self.lon_deg + np.degrees(pos[..., 0] / (r_e * math.cos(math.radians(self.lat_deg))))
        return lat, lon


# ArduPilot's flat earth (AP_Common/Location: RADIUS_OF_EARTH, LOCATION_SCALING_FACTOR): a
# sphere, not WGS-84, so its local NED positions stand 0.3 % apart from ours at mid latitudes
# (3 m at 1 km north of the origin); LOCAL_POSITION_NED relates to GLOBAL_POSITION_INT by it.
ARDUPILOT_EARTH_RADIUS_M = 6378100.0


def ardupilot_north_east_m(lat_deg: np.ndarray, lon_deg: np.ndarray, origin_lat_deg: np.ndarray,
                           origin_lon_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """North and east metres of points from an origin as ArduPilot measures them
    (Location::get_distance_NE: longitude scaled by the cosine of the mean latitude)."""
    lat, olat = np.asarray(lat_deg, np.float64), np.asarray(origin_lat_deg, np.float64)
    dlon = (np.asarray(lon_deg, np.float64) - origin_lon_deg + 180.0) % 360.0 - 180.0
    north = np.radians(lat - olat) * ARDUPILOT_EARTH_RADIUS_M
    east = np.radians(dlon) * ARDUPILOT_EARTH_RADIUS_M * np.cos(np.radians((lat + olat) / 2))
    return north, east


# PX4's local frame is an azimuthal equidistant projection about its EKF origin on a sphere
# of 6371 km (its MapProjection, CONSTANTS_RADIUS_OF_EARTH): the recorded PX4's
# LOCAL_POSITION_NED is its GLOBAL_POSITION_INT under it to 4 mm (median; 0.27 m on
# ArduPilot's sphere, over 700 m).
PX4_EARTH_RADIUS_M = 6371000.0


def px4_north_east_m(lat_deg: np.ndarray, lon_deg: np.ndarray, origin_lat_deg: np.ndarray,
                     origin_lon_deg: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """North and east metres of points from an origin as PX4 projects them (azimuthal
    equidistant: distance and bearing from the origin on the sphere are kept)."""
    lat, lon = np.radians(lat_deg), np.radians(lon_deg)
    lat0, lon0 = np.radians(origin_lat_deg), np.radians(origin_lon_deg)
    cos_dlon = np.cos(lon - lon0)
    cos_c = np.clip(np.sin(lat0) * np.sin(lat) + np.cos(lat0) * np.cos(lat) * cos_dlon,
                    -1.0, 1.0)
    c = np.arccos(cos_c)  # the angle at the earth's centre between point and origin
    with np.errstate(invalid="ignore", divide="ignore"):
        scale = np.where(c > 0.0, c / np.sin(c), 1.0) * PX4_EARTH_RADIUS_M
    north = scale * (np.cos(lat0) * np.sin(lat) - np.sin(lat0) * np.cos(lat) * cos_dlon)
    east = scale * np.cos(lat) * np.sin(lon - lon0)
    return north, east
