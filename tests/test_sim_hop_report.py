"""ROUTE_HOP_REPORT records of the simulated UAVs (sim/hop_report.py)."""

from mavroute.link.events import HopReport
from sim.hop_report import UINT32_MAX, encode_hop_report, hop_report
from sim.modes import ShortestPath
from sim.world import FieldConfig, FieldWorld, FixedLinks, HopRecord

def test_every_forwarded_hop_becomes_a_report_with_sysids():
    world = FieldWorld(FixedLinks(3, [(0, 1), (1, 2)], loss_probability=0.0), ShortestPath(),
                       FieldConfig(keep_hops=True))
    world.send(0, 2, at_s=0.0)
    world.send(1, 2, at_s=0.5)
    world.run_until(10.0)
    reports = [hop_report(h, ids=(11, 12, 13), epoch_usec=1_000_000) for h in world.hops]
    assert sorted((r.sysid, r.next_hop, r.destination, r.delay_us, r.lost) for r in reports) \
        == [(11, 12, 13, 1_000_000, 0), (12, 13, 13, 1_000_000, 0),
            (12, 13, 13, 1_500_000, 0)]   # the relayed packet waited 0.5 s at 12
    assert max(r.time_usec for r in reports) == 1_000_000 + 2_500_000


def test_a_lost_hop_reports_lost_with_zero_delay():
    hop = HopRecord(3.0, 0, 1, 1, 5, 0.5, 1.0, 0.0, True)
    r = hop_report(hop, ids=(1, 2))
    assert (r.lost, r.delay_us) == (1, 0)


def test_delay_saturates_at_uint32():
    hop = HopRecord(1e4, 0, 1, 1, 0, 5000.0, 1.0, 0.0, False)
    assert hop_report(hop, ids=(1, 2)).delay_us == UINT32_MAX


def test_report_goes_through_the_codec():
    from mavroute.link.codec import Codec

    record = HopReport(sysid=7, compid=1, time_usec=123_456, delay_us=789, destination=9,
                       next_hop=8, lost=0)
    data = encode_hop_report(Codec(sysid=7, compid=1), record)
    events = Codec(sysid=245, compid=191).receive(data, "peer")
    (event,) = [e for e in events if type(e).__name__ == "HopReport"]
    assert (event.sysid, event.time_usec, event.delay_us, event.destination, event.next_hop,
            event.lost) == (7, 123_456, 789, 9, 8, 0)
