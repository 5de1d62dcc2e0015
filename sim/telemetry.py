"""What each UAV reports: GLOBAL_POSITION_INT and QUEUE_STATUS events from the true state, sans-IO.

Positions are converted for the whole swarm at once: one vectorised
:func:`pymap3d.enu2geodetic` call costs about as much as two scalar
:meth:`mavroute.geo.LocalFrame.to_geodetic` calls, and it gives the same rounded fix (a test
checks that). At N = 250 and 10 Hz this is the difference between 0.4 s and 5 ms of CPU per
second.
"""

from __future__ import annotations

import math

import numpy as np
import pymap3d

from mavroute.geo import LocalFrame
from mavroute.link.events import GpsReport, PositionReport

_WGS84 = pymap3d.Ellipsoid.from_name("wgs84")
HEADING_UNKNOWN = 65535  # GLOBAL_POSITION_INT.hdg when not moving


def geodetic_fixes(frame: LocalFrame, positions_m: np.ndarray) -> np.ndarray:
    """MAVLink fixes of ENU positions: an (n, 3) int64 array of (lat_e7, lon_e7, alt_mm).

    ``alt_mm`` is MSL when the frame's origin altitude is MSL, as GLOBAL_POSITION_INT wants.

    Examples
    --------
    >>> frame = LocalFrame(47.3977419, 8.5455938, 488.0)
    >>> geodetic_fixes(frame, np.array([[0.0, 100.0, 10.0]])).tolist()
    [[473986413, 85455938, 498001]]
    """
    p = np.asarray(positions_m, dtype=float).reshape(-1, 3)
    lat_deg, lon_deg, alt_m = pymap3d.enu2geodetic(
        p[:, 0], p[:, 1], p[:, 2], frame.lat_deg, frame.lon_deg, frame.alt_m, ell=_WGS84,
        deg=True)
    fixes = np.column_stack([np.asarray(lat_deg) * 1e7, np.asarray(lon_deg) * 1e7,
                             np.asarray(alt_m) * 1e3])
    return np.round(fixes).astype(np.int64)


def position_report(sysid: int, compid: int, boot_ms: int, fix, position_m,
                    velocity_mps) -> PositionReport:
    """GLOBAL_POSITION_INT of one UAV.

    ``fix`` is its (lat_e7, lon_e7, alt_mm); ``relative_alt_mm`` is the ENU height above the
    origin. MAVLink velocities are NED in cm/s, so ENU (east, north, up) maps to
    (vy, vx, -vz); the heading is the course over ground, unknown when hovering.
    """
    ve, vn, vu = (float(v) for v in velocity_mps)
    heading = (round(math.degrees(math.atan2(ve, vn)) * 100) % 36000
               if ve or vn else HEADING_UNKNOWN)
    return PositionReport(sysid, compid, boot_ms & 0xFFFFFFFF, int(fix[0]), int(fix[1]),
                          int(fix[2]), relative_alt_mm=round(float(position_m[2]) * 1000),
                          vx_cms=round(vn * 100), vy_cms=round(ve * 100),
                          vz_cms=round(-vu * 100), hdg_cdeg=heading)


GPS_FIX_TYPE_3D_FIX = 3


def gps_report(sysid: int, compid: int, time_usec: int, fix, sigma_m: float) -> GpsReport:
    """GPS_RAW_INT of one UAV whose receiver's 1-sigma error per axis is ``sigma_m``: a 3D
    fix at ``fix`` (lat_e7, lon_e7, alt_mm) with h_acc and v_acc of that sigma (eph and epv
    unknown)."""
    acc_mm = max(1, round(sigma_m * 1000))
    return GpsReport(sysid, compid, time_usec, GPS_FIX_TYPE_3D_FIX, int(fix[0]), int(fix[1]),
                     int(fix[2]), h_acc_mm=acc_mm, v_acc_mm=acc_mm)
