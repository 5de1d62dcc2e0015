"""The UAVs' GLOBAL_POSITION_INT from the true state (sim/telemetry.py)."""

import numpy as np

from mavroute.geo import LocalFrame
from sim.mobility import Area
from sim.telemetry import HEADING_UNKNOWN, geodetic_fixes, position_report

FRAME = LocalFrame(47.397742, 8.545594, 488.0)


def test_vectorised_fixes_equal_the_scalar_conversion():
    positions = Area().sample_m(np.random.default_rng(5), 200)
    fixes = geodetic_fixes(FRAME, positions)
    assert fixes.tolist() == [list(FRAME.to_geodetic(*p)) for p in positions]


def test_fixes_round_trip_to_the_true_enu_within_two_centimetres():
    positions = Area().sample_m(np.random.default_rng(6), 50)
    back = np.array([FRAME.to_enu(*f) for f in geodetic_fixes(FRAME, positions)])
    assert np.abs(back - positions).max() < 0.02


def test_altitude_is_msl_and_relative_altitude_is_above_the_origin():
    fix = geodetic_fixes(FRAME, [[0.0, 0.0, 135.0]])[0]
    report = position_report(3, 1, 1234, fix, [0.0, 0.0, 135.0], [0.0, 0.0, 0.0])
    assert report.alt_mm == 488_000 + 135_000
    assert report.relative_alt_mm == 135_000
    assert report.has_fix and report.sysid == 3 and report.time_boot_ms == 1234


def test_velocity_is_ned_centimetres_and_heading_is_the_course():
    fix = geodetic_fixes(FRAME, [[0.0, 0.0, 130.0]])[0]
    east = position_report(1, 1, 0, fix, [0, 0, 130], [5.0, 0.0, -1.0])
    assert (east.vx_cms, east.vy_cms, east.vz_cms, east.hdg_cdeg) == (0, 500, 100, 9000)
    hover = position_report(1, 1, 0, fix, [0, 0, 130], [0.0, 0.0, 0.0])
    assert hover.hdg_cdeg == HEADING_UNKNOWN
