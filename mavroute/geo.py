"""Geodetic (MAVLink degE7, mm) <-> local East-North-Up metres around an origin.

The service places each UAV's GLOBAL_POSITION_INT fix in a local ENU frame whose origin is
``--origin lat,lon,alt`` (or the first fix), so that the channel model can use metres.

The conversion is the exact WGS84 one: geodetic -> ECEF -> rotation into the origin's ENU
axes, the same formulas as :func:`pymap3d.geodetic2enu` with pymap3d's WGS84 constants.
:meth:`LocalFrame.to_enu` evaluates them with the origin's ECEF position and rotation
precomputed, because the service converts every position report (tens of thousands a
second) and a full ``pymap3d.geodetic2enu`` call costs about 15 us; a test checks that both
agree to a micrometre. :meth:`LocalFrame.to_geodetic` (rare: simulators) calls
:func:`pymap3d.enu2geodetic` directly.

MAVLink's ``alt`` is above mean sea level while the ellipsoid conversion wants height above
the ellipsoid. The difference (the geoid undulation) is constant to centimetres over a
swarm's few kilometres, so using MSL altitude for both the origin and the points leaves the
relative ENU positions exact to that level.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import pymap3d

__all__ = ["LocalFrame", "parse_origin"]

_WGS84 = pymap3d.Ellipsoid.from_name("wgs84")
_A_M = _WGS84.semimajor_axis
_E2 = 1.0 - (_WGS84.semiminor_axis / _A_M) ** 2  # first eccentricity squared

LAT_LIMIT_DEG = 90.0
LON_LIMIT_DEG = 180.0
ALT_MIN_M = -1_000.0
ALT_MAX_M = 50_000.0


def _ecef_m(lat_rad: float, lon_rad: float, alt_m: float) -> tuple[float, float, float]:
    """WGS84 geodetic (radians, metres) to ECEF metres."""
    sin_lat = math.sin(lat_rad)
    cos_lat = math.cos(lat_rad)
    n_m = _A_M / math.sqrt(1.0 - _E2 * sin_lat * sin_lat)  # prime vertical radius
    r_m = (n_m + alt_m) * cos_lat
    return r_m * math.cos(lon_rad), r_m * math.sin(lon_rad), (n_m * (1.0 - _E2) + alt_m) * sin_lat


@dataclass(frozen=True)
class LocalFrame:
    """A local ENU frame (x east, y north, z up, metres) with its origin on WGS84.

    Parameters
    ----------
    lat_deg, lon_deg : float
        Origin latitude (-90..90) and longitude (-180..180) in degrees.
    alt_m : float
        Origin altitude in metres (MSL, as MAVLink reports it), -1 km..+50 km.

    Raises
    ------
    ValueError
        For a non-finite or out-of-range coordinate.

    Examples
    --------
    >>> frame = LocalFrame(47.3977419, 8.5455938, 488.0)
    >>> max(abs(v) for v in frame.to_enu(473977419, 85455938, 488000)) < 1e-6
    True
    >>> fix = frame.to_geodetic(0.0, 100.0, 10.0)   # 100 m north, 10 m up
    >>> fix
    (473986413, 85455938, 498001)
    >>> x, y, z = frame.to_enu(*fix)
    >>> abs(x) < 0.01, round(y, 2), round(z, 2)
    (True, 100.0, 10.0)
    """

    lat_deg: float
    lon_deg: float
    alt_m: float
    _origin_ecef_m: tuple[float, float, float] = field(init=False, repr=False, compare=False)
    _rotation: tuple[float, ...] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        _check_origin(self.lat_deg, self.lon_deg, self.alt_m)
        lat = math.radians(self.lat_deg)
        lon = math.radians(self.lon_deg)
        object.__setattr__(self, "_origin_ecef_m", _ecef_m(lat, lon, self.alt_m))
        sin_lat, cos_lat, sin_lon, cos_lon = math.sin(lat), math.cos(lat), math.sin(lon), math.cos(lon)
        object.__setattr__(self, "_rotation", (sin_lat, cos_lat, sin_lon, cos_lon))

    @classmethod
    def from_e7(cls, lat_e7: int, lon_e7: int, alt_mm: int) -> "LocalFrame":
        """A frame whose origin is a MAVLink fix (degE7, degE7, mm), e.g. the first one."""
        return cls(lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3)

    def to_enu(self, lat_e7: int, lon_e7: int, alt_mm: int) -> tuple[float, float, float]:
        """Local ENU metres of a MAVLink fix.

        Parameters
        ----------
        lat_e7, lon_e7 : int
            Latitude and longitude in degE7 (GLOBAL_POSITION_INT ``lat``/``lon``).
        alt_mm : int
            Altitude in millimetres, MSL (GLOBAL_POSITION_INT ``alt``).

        Returns
        -------
        tuple of float
            ``(x_m, y_m, z_m)``: east, north, up.
        """
        x0, y0, z0 = self._origin_ecef_m
        x, y, z = _ecef_m(math.radians(lat_e7 * 1e-7), math.radians(lon_e7 * 1e-7), alt_mm * 1e-3)
        dx, dy, dz = x - x0, y - y0, z - z0
        sin_lat, cos_lat, sin_lon, cos_lon = self._rotation
        t = cos_lon * dx + sin_lon * dy
        east = -sin_lon * dx + cos_lon * dy
        north = -sin_lat * t + cos_lat * dz
        up = cos_lat * t + sin_lat * dz
        return east, north, up

    def to_geodetic(self, x_m: float, y_m: float, z_m: float) -> tuple[int, int, int]:
        """MAVLink fix (degE7, degE7, mm, rounded) of local ENU metres, via pymap3d.

        Parameters
        ----------
        x_m, y_m, z_m : float
            East, north and up in metres.

        Returns
        -------
        tuple of int
            ``(lat_e7, lon_e7, alt_mm)``. Rounding to degE7 moves a point by at most ~1 cm.
        """
        lat_deg, lon_deg, alt_m = pymap3d.enu2geodetic(
            x_m, y_m, z_m, self.lat_deg, self.lon_deg, self.alt_m, ell=_WGS84, deg=True
        )
        return round(float(lat_deg) * 1e7), round(float(lon_deg) * 1e7), round(float(alt_m) * 1e3)


def _check_origin(lat_deg: float, lon_deg: float, alt_m: float) -> None:
    """Raise ValueError naming the bad coordinate of an origin."""
    for name, value, low, high in (
        ("latitude", lat_deg, -LAT_LIMIT_DEG, LAT_LIMIT_DEG),
        ("longitude", lon_deg, -LON_LIMIT_DEG, LON_LIMIT_DEG),
        ("altitude", alt_m, ALT_MIN_M, ALT_MAX_M),
    ):
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value):
            raise ValueError(f"origin {name} must be a finite number, got {value!r}")
        if not low <= value <= high:
            raise ValueError(f"origin {name} {value} is outside {low:g}..{high:g}")


def parse_origin(text: str) -> LocalFrame:
    """Parse ``--origin lat,lon,alt`` (degrees, degrees, metres MSL) into a frame.

    Parameters
    ----------
    text : str
        Three comma-separated numbers, e.g. ``"47.3977,8.5456,488"``.

    Returns
    -------
    LocalFrame

    Raises
    ------
    ValueError
        If there are not three numbers or one is out of range; the message quotes the
        text and says what to give.

    Examples
    --------
    >>> parse_origin("47.3977,8.5456,488")
    LocalFrame(lat_deg=47.3977, lon_deg=8.5456, alt_m=488.0)
    """
    parts = [part.strip() for part in str(text).split(",")]
    if len(parts) != 3:
        raise ValueError(f"--origin {text!r}: give lat,lon,alt (degrees, degrees, metres), e.g. 47.3977,8.5456,488")
    values = []
    for name, part in zip(("lat", "lon", "alt"), parts):
        try:
            values.append(float(part))
        except ValueError:
            raise ValueError(f"--origin {text!r}: {name} {part!r} is not a number") from None
    try:
        return LocalFrame(*values)
    except ValueError as exc:
        raise ValueError(f"--origin {text!r}: {exc}") from None
