"""The dialect's MAVLink 2 extensions interoperate (ROUTE_NEXT_HOP's multipath fields and
QUEUE_STATUS's queued_work_us): with pymavlink built from the new XML, and with a receiver
built from the XML before the extensions (kept here as test data)."""

from __future__ import annotations

import importlib.util
import re
from pathlib import Path

import pytest

from mavroute.link.codec import Codec
from mavroute.link.events import FLAG_RECOVERED, QueueReport, RouteNextHop, RouteUpdate

REPO = Path(__file__).resolve().parent.parent
XML = REPO / "mavroute" / "link" / "mavroute.xml"
PEER = ("127.0.0.1", 14551)

# ROUTE_NEXT_HOP as mavroute.xml defined it before the extension (d84b6f1): what UAVs built
# from the old dialect decode with.
OLD_ROUTE_NEXT_HOP = """\
    <message id="61500" name="ROUTE_NEXT_HOP">
      <description>Service to UAV: the next hop that target_system uses to reach destination.</description>
      <field type="uint64_t" name="time_usec" units="us">Time the route was computed (UNIX epoch).</field>
      <field type="uint32_t" name="route_version">Route table version; grows on every recompute. Receivers drop older versions.</field>
      <field type="uint32_t" name="est_delay_us" units="us">Estimated remaining delay from target_system to destination.</field>
      <field type="uint8_t" name="target_system">System that applies this route (the receiver).</field>
      <field type="uint8_t" name="target_component">Component that applies this route; 0 for all.</field>
      <field type="uint8_t" name="destination">Destination sysid of the flow.</field>
      <field type="uint8_t" name="next_hop">Sysid to forward to; 0 when there is no route.</field>
      <field type="uint8_t" name="hops_to_go">Hops remaining from target_system to destination.</field>
      <field type="uint8_t" name="flags" enum="MAVROUTE_ROUTE_FLAGS" display="bitmask">Route flags: bit 0 RECOVERED (changed because of an attack), bit 1 UNREACHABLE.</field>
    </message>
"""

# QUEUE_STATUS before queued_work_us (5c2db9e).
OLD_QUEUE_STATUS = """\
    <message id="61504" name="QUEUE_STATUS">
      <description>UAV to service: the sender's forwarding queue (eta and l_p of the paper's delay model).</description>
      <field type="uint16_t" name="queued_packets">Packets waiting in the sender's queue (eta).</field>
      <field type="uint16_t" name="packet_bytes" units="bytes">Packet length used by the sender (l_p).</field>
    </message>
"""

SPLIT = RouteUpdate(3, 0, 9, 4, 2, 12_345, 7, FLAG_RECOVERED, 1_700_000_000_000_000,
                    alternates=(5, 6), weights=(55, 150, 50))


def _gen_tool():
    spec = importlib.util.spec_from_file_location("mavroute_gen_dialect", REPO / "tools" / "gen_dialect.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def modules(tmp_path_factory):
    """(new, old): pymavlink modules mavgen builds from today's XML and from the one before."""
    gen = _gen_tool()
    tmp = tmp_path_factory.mktemp("multipath_dialect")
    text = XML.read_text()
    old_text, count = re.subn(r'    <message id="61500".*?</message>\n', OLD_ROUTE_NEXT_HOP, text,
                              flags=re.S)
    old_text, queue_count = re.subn(r'    <message id="61504".*?</message>\n', OLD_QUEUE_STATUS,
                                    old_text, flags=re.S)
    assert count == queue_count == 1 and "      <extensions/>" not in old_text
    (tmp / "old.xml").write_text(old_text)
    built = []
    for name, xml in (("new", XML), ("old", tmp / "old.xml")):
        gen.generate(xml, tmp / f"mavroute_{name}.py")
        built.append(gen.load_module(tmp / f"mavroute_{name}.py", f"mavroute_{name}"))
    return tuple(built)


def test_pymavlink_from_the_new_xml_decodes_the_next_hops_and_weights(modules):
    new, _ = modules
    (message,) = new.MAVLink(None).parse_buffer(Codec(245, 191).encode(SPLIT))
    assert (message.next_hop, message.next_hop_2, message.next_hop_3) == (4, 5, 6)
    assert (message.next_hop_weight, message.next_hop_2_weight, message.next_hop_3_weight) == \
        (55, 150, 50)
    assert (message.route_version, message.flags) == (7, FLAG_RECOVERED)


def test_a_receiver_built_from_the_previous_xml_gets_the_primary_next_hop(modules):
    _, old = modules
    receiver = old.MAVLink(None)
    (message,) = receiver.parse_buffer(Codec(245, 191).encode(SPLIT))
    assert message.get_type() == "ROUTE_NEXT_HOP"
    assert (message.target_system, message.destination, message.next_hop, message.hops_to_go,
            message.route_version, message.est_delay_us) == (3, 9, 4, 2, 7, 12_345)
    assert not hasattr(message, "next_hop_2")
    assert receiver.total_receive_errors == 0


def test_a_single_path_update_is_the_previous_dialects_packet_byte_for_byte(modules):
    _, old = modules
    single = RouteUpdate(3, 0, 9, 4, 2, 12_345, 7, FLAG_RECOVERED, 1_700_000_000_000_000)
    packer = old.MAVLink(None, 245, 191)
    theirs = old.MAVLink_route_next_hop_message(single.time_usec, 7, 12_345, 3, 0, 9, 4, 2,
                                                FLAG_RECOVERED).pack(packer)
    assert Codec(245, 191).encode(single) == theirs


def test_our_codec_decodes_both_the_old_and_the_new_senders(modules):
    new, old = modules
    ours = Codec(3, 1)
    old_sender = old.MAVLink(None, 245, 191)
    (hop,) = ours.receive(old_sender.route_next_hop_encode(5, 7, 1, 3, 0, 9, 4, 2, 0)
                          .pack(old_sender), PEER)
    assert (hop.hops, hop.weights, hop.split) == ((4,), (), (255,))
    new_sender = new.MAVLink(None, 245, 191)
    (hop,) = ours.receive(new_sender.route_next_hop_encode(5, 8, 1, 3, 0, 9, 4, 2, 0, 0, 5, 255)
                          .pack(new_sender), PEER)
    assert (hop.hops, hop.weights, hop.split) == ((4, 5), (0, 255), (0, 255))
    assert hop == RouteNextHop(245, 191, 5, 8, 1, 3, 0, 9, 4, 2, 0, False, (5,), (0, 255))


@pytest.mark.parametrize("extension", [
    (0, 0, 7, 0, 0),      # a weight for no hop
    (0, 0, 0, 5, 0),      # a third hop without a second
    (100, 5, 100, 0, 0),  # weights summing to neither 0 nor 255
    (0, 4, 255, 0, 0),    # the second hop is the primary again
    (0, 3, 255, 0, 0),    # a hop to the target itself
])
def test_an_impossible_split_is_dropped_and_counted(modules, extension):
    new, _ = modules
    sender = new.MAVLink(None, 245, 191)
    ours = Codec(3, 1)
    packet = sender.route_next_hop_encode(5, 7, 1, 3, 0, 9, 4, 2, 0, *extension).pack(sender)
    assert ours.receive(packet, PEER) == []
    assert ours.drops["impossible_value"] == 1


def test_an_update_that_does_not_fit_the_extension_is_refused_by_the_encoder():
    codec = Codec(245, 191)
    with pytest.raises(ValueError, match="at most 2 alternates"):
        codec.encode(RouteUpdate(3, 0, 9, 4, 2, 1, 7, alternates=(5, 6, 8)))
    with pytest.raises(ValueError, match="summing to 255"):
        codec.encode(RouteUpdate(3, 0, 9, 4, 2, 1, 7, alternates=(5,), weights=(100, 100)))


def test_queue_status_airtime_reaches_a_new_receiver_and_an_old_one_still_gets_the_queue(modules):
    new, old = modules
    report = QueueReport(3, 1, 12, 51_200, 73_500)
    (message,) = new.MAVLink(None).parse_buffer(Codec(3, 1).encode(report))
    assert (message.queued_packets, message.packet_bytes, message.queued_work_us) == \
        (12, 51_200, 73_500)
    receiver = old.MAVLink(None)
    (message,) = receiver.parse_buffer(Codec(3, 1).encode(report))
    assert (message.queued_packets, message.packet_bytes) == (12, 51_200)
    assert receiver.total_receive_errors == 0
    old_sender = old.MAVLink(None, 3, 1)
    (event,) = Codec(245, 191).receive(old_sender.queue_status_encode(12, 51_200)
                                       .pack(old_sender), PEER)
    assert event == QueueReport(3, 1, 12, 51_200, 0)   # airtime not given
