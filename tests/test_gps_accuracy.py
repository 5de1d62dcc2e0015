"""The receivers' accuracy: GPS_RAW_INT decoded per UAV (h_acc, else eph; unknown; absurd),
and ``--link-hysteresis auto``, each link's hysteresis 5 times the larger 1-sigma of its ends."""

import argparse

import numpy as np
import pytest
from handplaced import FRAME, T0, addr, position
from pymavlink.dialects.v20 import common

from mavroute.control.engine import ServiceConfig
from mavroute.control.nodes import NodeTable
from mavroute.ids import slot
from mavroute.link import _common
from mavroute.link.codec import Codec
from mavroute.link.events import UINT16_UNKNOWN, UINT32_UNKNOWN, GpsReport
from mavroute.settings import setting_of
from mavroute.topology import NetworkParams, linked

FIX = (470000000, 80000000, 100000)


def gps(sysid=3, h_acc_mm=0, eph=UINT16_UNKNOWN, fix_type=3):
    return GpsReport(sysid, 1, 123, fix_type, *FIX, eph=eph, h_acc_mm=h_acc_mm)


def through_codec(event):
    """``event`` encoded by a UAV's codec and decoded by the service's: (events, drops)."""
    service = Codec(250, 1)
    return service.receive(Codec(event.sysid, 1).encode(event), "uav"), service.drops


def test_the_message_is_common_xmls_field_for_field_and_byte_for_byte():
    ours, theirs = _common.MAVLink_gps_raw_int_message, common.MAVLink_gps_raw_int_message
    for name in ("id", "msgname", "fieldnames", "ordered_fieldnames", "fieldtypes",
                 "array_lengths", "crc_extra", "native_format"):
        assert getattr(ours, name) == getattr(theirs, name), name
    data = Codec(3, 1).encode(gps(h_acc_mm=850, eph=120))
    (message,) = common.MAVLink(None).parse_buffer(data)  # a stock pymavlink reads ours
    assert (message.get_type(), message.h_acc, message.eph, message.lat) == \
        ("GPS_RAW_INT", 850, 120, FIX[0])


@pytest.mark.parametrize("event, sigma_m", [
    (gps(h_acc_mm=850, eph=120), 0.85),          # h_acc wins
    (gps(eph=120), 1.2),                         # no h_acc: eph, read as cm
    (gps(h_acc_mm=UINT32_UNKNOWN, eph=250), 2.5),
    (gps(), None),                               # neither known
    (gps(h_acc_mm=UINT32_UNKNOWN), None),
    (gps(h_acc_mm=850, fix_type=1), None),       # no fix: no accuracy
])
def test_the_accuracy_decoded_is_h_acc_else_eph_else_unknown(event, sigma_m):
    (decoded,), drops = through_codec(event)
    assert decoded == event and not drops
    assert decoded.sigma_m == sigma_m


def test_a_sender_without_the_extension_gives_eph():
    """A MAVLink 2 GPS_RAW_INT that ends before the extensions (an older autopilot): h_acc is
    0, so eph is the accuracy."""
    message = common.MAVLink_gps_raw_int_message(123, 3, *FIX, 150, 65535, 0, 0, 12)
    mav = common.MAVLink(None, srcSystem=3, srcComponent=1)
    data = bytearray(message.pack(mav))
    base = 30  # the payload before alt_ellipsoid
    data[1] = base
    data = bytes(data[:10 + base])
    crc = common.x25crc(data[1:])
    crc.accumulate(bytes([message.crc_extra]))
    (decoded,) = Codec(250, 1).receive(data + crc.crc.to_bytes(2, "little"), "uav")
    assert decoded.h_acc_mm == 0 and decoded.sigma_m == 1.5


def test_an_absurd_accuracy_is_a_counted_drop():
    events, drops = through_codec(gps(h_acc_mm=5_000_000))  # 5 km
    assert events == [] and drops == {"impossible_value": 1}


def table(h_m="auto"):
    return NodeTable(NetworkParams(link_hysteresis_m=h_m), origin=FRAME, node_timeout_s=5.0,
                     max_speed_mps=None)


def fly(nodes, distances_m, sigma_mm=None, gap_s=0.1):
    """UAVs 1 and 2 ``distances_m`` apart in turn (each with GPS_RAW_INT h_acc ``sigma_mm``
    per UAV when given); the link after each."""
    seen = []
    for k, x in enumerate(distances_m):
        now = T0 + gap_s * k
        for sysid, xyz in ((1, (0.0, 0.0, 100.0)), (2, (x, 0.0, 100.0))):
            nodes.observe_position(position(sysid, xyz), addr(sysid), now)
            if sigma_mm is not None:
                nodes.observe_accuracy(gps(sysid, h_acc_mm=sigma_mm[sysid]), addr(sysid), now)
        seen.append(bool(nodes.links(now)[slot(1), slot(2)]))
    return seen


@pytest.mark.parametrize("sigma_mm, kept", [
    ({1: 1000, 2: 50}, [True, True, True, False]),   # h = 5 m, from UAV 1's 1 m
    ({1: 50, 2: 1000}, [True, True, True, False]),   # the larger either way
    ({1: 50, 2: 50}, [True, False, False, False]),   # h = 0.25 m
    (None, [True, False, False, False]),             # none reported: the rule as written
])
def test_auto_hysteresis_is_five_times_the_larger_sigma_of_the_two_ends(sigma_mm, kept):
    nodes = table()
    assert fly(nodes, (499.0, 503.0, 504.9, 505.2), sigma_mm) == kept
    if sigma_mm is not None:
        assert nodes.gps_sigma_m(1) == sigma_mm[1] / 1000
        assert nodes.node(2).gps_sigma_m == sigma_mm[2] / 1000


def test_a_fixed_hysteresis_ignores_the_reported_accuracy():
    assert fly(table(2.0), (499.0, 501.5, 503.0), {1: 1000, 2: 1000}) == [True, True, False]


def test_a_link_with_auto_hysteresis_comes_only_well_inside_the_range():
    nodes = table()
    assert fly(nodes, (450.0, 497.0, 494.0), {1: 1000, 2: 1000}) == [True, True, True]
    nodes = table()
    fly(nodes, (550.0,), {1: 1000, 2: 1000})
    assert fly(nodes, (497.0, 494.0), {1: 1000, 2: 1000}) == [False, True]


def test_the_hop_report_check_uses_the_pairs_own_hysteresis():
    auto = NetworkParams(link_hysteresis_m="auto")
    assert linked(504.0, auto, (1.0, 0.0)) and not linked(504.0, auto, (0.0, 0.0))
    assert not linked(506.0, auto, (1.0, 1.0))


def test_auto_is_the_serve_default_and_a_number_is_checked_as_before():
    assert ServiceConfig().link_hysteresis_m == "auto"
    assert ServiceConfig().network_params().link_hysteresis_m == "auto"
    assert ServiceConfig(link_hysteresis_m=5.0).network_params().link_hysteresis_m == 5.0
    for bad in ("often", -1.0, 300.0):
        with pytest.raises(ValueError, match="--link-hysteresis"):
            ServiceConfig(link_hysteresis_m=bad)
    check = setting_of(ServiceConfig, "link_hysteresis_m").check  # the flag's and TOML's
    assert check("auto") == "auto" and check("2.5") == 2.5
    with pytest.raises(argparse.ArgumentTypeError):
        check("1e9")


def test_the_live_view_shows_each_uavs_accuracy():
    from mavroute.control.engine import Engine
    from mavroute.control.view import state_view

    engine = Engine(ServiceConfig(origin=FRAME, heartbeat_s=0))
    for sysid, h_acc in ((1, 1200), (2, 0)):
        engine.receive(Codec(sysid, 1).encode(position(sysid, (sysid * 100.0, 0.0, 100.0))),
                       addr(sysid), T0)
        engine.receive(Codec(sysid, 1).encode(gps(sysid, h_acc_mm=h_acc)), addr(sysid), T0)
    rows = {row["id"]: row for row in state_view(engine, T0)["nodes"]}
    assert rows[1]["gps_sigma_m"] == 1.2 and rows[2]["gps_sigma_m"] is None


def test_the_geometry_computed_in_the_worker_has_the_same_hysteresis():
    """A job whose geometry is not cached computes it off the event loop with the accuracy
    copied into its inputs: the same held link as the node table's own."""
    nodes = table()
    fly(nodes, (499.0,), {1: 1000, 2: 1000})
    now = T0 + 1.0
    nodes.observe_position(position(2, (503.0, 0.0, 100.0)), addr(2), now)
    inputs = nodes.delay_inputs(now)
    assert inputs.geometry is None and inputs.sigma_m.tolist() == [1.0, 1.0]
    assert np.isfinite(inputs.intact_delay_s()[slot(1), slot(2)])
