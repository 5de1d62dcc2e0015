"""Geodetic <-> local ENU: agreement with pymap3d, round trip, axes, origin parsing."""

from __future__ import annotations

import doctest
import math
import random

import pymap3d
import pytest

import mavroute.geo as geo_module
from mavroute.geo import LocalFrame, parse_origin

ZURICH = LocalFrame(47.3977419, 8.5455938, 488.0)


def test_origin_maps_to_zero():
    assert max(abs(v) for v in ZURICH.to_enu(473977419, 85455938, 488000)) < 1e-6


def test_to_enu_agrees_with_pymap3d_geodetic2enu_everywhere():
    rng = random.Random(7)
    for _ in range(500):
        origin = LocalFrame(rng.uniform(-89.9, 89.9), rng.uniform(-180, 180), rng.uniform(-400, 4000))
        lat_e7 = round((origin.lat_deg + rng.uniform(-0.05, 0.05)) * 1e7)
        lon_e7 = round(max(-180, min(180, origin.lon_deg + rng.uniform(-0.05, 0.05))) * 1e7)
        alt_mm = rng.randint(-1_000_000, 50_000_000)
        ours = origin.to_enu(lat_e7, lon_e7, alt_mm)
        reference = pymap3d.geodetic2enu(
            lat_e7 * 1e-7, lon_e7 * 1e-7, alt_mm * 1e-3, origin.lat_deg, origin.lon_deg, origin.alt_m
        )
        assert max(abs(a - b) for a, b in zip(ours, reference)) < 1e-6


def test_axes_are_east_north_up():
    east = ZURICH.to_enu(473977419, 85455938 + 1000, 488000)
    north = ZURICH.to_enu(473977419 + 1000, 85455938, 488000)
    up = ZURICH.to_enu(473977419, 85455938, 498000)
    assert east[0] > 7 and abs(east[1]) < 0.01
    assert north[1] > 11 and abs(north[0]) < 0.01
    assert up[2] == pytest.approx(10.0, abs=1e-6)


def test_round_trip_is_exact_to_a_decimetre_across_a_kilometre():
    worst_m = 0.0
    for x in range(-1000, 1001, 100):
        for y in range(-1000, 1001, 100):
            for z in (-50.0, 0.0, 120.0, 500.0):
                fix = ZURICH.to_geodetic(float(x), float(y), z)
                back = ZURICH.to_enu(*fix)
                worst_m = max(worst_m, math.dist(back, (x, y, z)))
    assert worst_m < 0.1
    assert worst_m < 0.02  # degE7 and mm quantisation: about a centimetre


def test_geodetic_round_trip_returns_the_same_degE7_fix():
    for fix in [(473977419, 85455938, 488000), (473986403, 85470000, 600000), (-338688000, 1512093000, 20000)]:
        frame = LocalFrame.from_e7(473977419, 85455938, 488000) if fix[0] > 0 else LocalFrame(-33.87, 151.21, 0.0)
        assert frame.to_geodetic(*frame.to_enu(*fix)) == fix


def test_from_e7_uses_the_fix_as_origin():
    frame = LocalFrame.from_e7(473977419, 85455938, 488000)
    assert (frame.lat_deg, frame.lon_deg, frame.alt_m) == pytest.approx((47.3977419, 8.5455938, 488.0))


def test_parse_origin_reads_lat_lon_alt():
    assert parse_origin("47.3977, 8.5456, 488") == LocalFrame(47.3977, 8.5456, 488.0)
    assert parse_origin("-33.87,151.21,-10.5").alt_m == -10.5


@pytest.mark.parametrize(
    "text, message",
    [
        ("47.3977,8.5456", "give lat,lon,alt"),
        ("47.3977,8.5456,488,1", "give lat,lon,alt"),
        ("", "give lat,lon,alt"),
        ("north,8.5,488", "lat 'north' is not a number"),
        ("47,8,", "alt '' is not a number"),
        ("nan,8.5,488", "latitude must be a finite number"),
        ("91,8.5,488", "latitude 91.0 is outside -90..90"),
        ("47,181,488", "longitude 181.0 is outside -180..180"),
        ("47,8,60000", "altitude 60000.0 is outside -1000..50000"),
        ("47,inf,0", "longitude must be a finite number"),
    ],
)
def test_parse_origin_errors_quote_the_text_and_say_what_to_give(text, message):
    with pytest.raises(ValueError, match="--origin") as info:
        parse_origin(text)
    assert message in str(info.value) and repr(text) in str(info.value)


def test_local_frame_rejects_bad_origins():
    with pytest.raises(ValueError, match="latitude"):
        LocalFrame(-90.5, 0.0, 0.0)
    with pytest.raises(ValueError, match="finite"):
        LocalFrame(0.0, 0.0, float("nan"))


def test_docstring_examples_hold():
    result = doctest.testmod(geo_module, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0
