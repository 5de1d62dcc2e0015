"""`mavroute replay`: the service's ingestion and routing over a log, in log time."""

import asyncio
import json
import subprocess
import sys
import time

import pytest
from fakes import FRAME, LAYOUT, QUEUES, REAL_LOG, needs_real_log, optimum

from mavroute import cli
from mavroute.link.codec import Codec
from mavroute.link.events import AttackNotice, FlowRequest, PositionReport, QueueReport
from mavroute.link.tlog import TlogWriter
from mavroute.replay import replay
from mavroute.sendlog import send_log
from mavroute.service import RoutingService, ServiceConfig
from mavroute.topology import build_topology


T0_US = 1_700_000_000_000_000


def write_log(path, seconds=2.0, rate_hz=5, attack_at_s=None, flow=None):
    """A tlog of the hand-placed swarm reporting at ``rate_hz``, optionally an attack."""
    codecs = {s: Codec(s, 1) for s in LAYOUT}
    gcs = Codec(250, 190)
    with TlogWriter(path) as log:
        if flow is not None:
            log.write(gcs.encode(FlowRequest(250, 190, *flow, 1)), T0_US)
        steps = int(seconds * rate_hz)
        for k in range(steps):
            t_us = T0_US + int(k * 1e6 / rate_hz)
            for sysid, xyz in LAYOUT.items():
                c = codecs[sysid]
                log.write(c.encode(PositionReport(sysid, 1, k, *FRAME.to_geodetic(*xyz))), t_us)
                log.write(c.encode(QueueReport(sysid, 1, QUEUES[sysid], 512)), t_us)
            if attack_at_s is not None and k == int(attack_at_s * rate_hz):
                log.write(gcs.encode(AttackNotice(250, 190, t_us, 1, 3, 1)), t_us + 1)
    return path


def config(**kw):
    kw.setdefault("origin", FRAME)
    return ServiceConfig(**kw)


def run_cli(capsys, *argv):
    code = cli.main(["replay", *map(str, argv)])
    out, err = capsys.readouterr()
    return code, out, err


def test_replay_routes_a_log_like_the_service_would(tmp_path):
    log = write_log(tmp_path / "swarm.tlog")
    summary = replay(log, config(flows=((1, 5), (7, 4))), fast=True)
    assert summary.nodes == sorted(LAYOUT)
    assert summary.messages == 2 * 10 * len(LAYOUT) and summary.decoded == summary.messages
    assert summary.dropped == {}
    flows = {(f["source"], f["destination"]): f for f in summary.flows}
    assert flows[(1, 5)]["path"] == optimum(1, 5) and flows[(1, 5)]["reachable"]
    assert flows[(7, 4)]["path"] == optimum(7, 4)
    assert flows[(1, 5)]["delay_s"] > 0 and summary.recomputes >= 1


def test_replay_applies_attack_notices_and_flow_requests_from_the_log(tmp_path):
    log = write_log(tmp_path / "attack.tlog", attack_at_s=1.0, flow=(1, 5))
    summary = replay(log, config(), fast=True)
    assert summary.attacks == [3]
    [flow] = summary.flows
    assert flow["path"] == optimum(1, 5, attacked=[3]) and 3 not in flow["path"]


def test_replay_json_summary_has_every_field(tmp_path, capsys):
    log = write_log(tmp_path / "swarm.tlog")
    code, out, err = run_cli(capsys, log, "--fast", "--json", "--flow", "1:5",
                             "--origin", "47,8,100")
    assert code == 0, err
    summary = json.loads(out)
    assert set(summary) >= {"messages", "decoded", "dropped", "nodes", "attacks", "flows",
                            "recomputes"}
    assert summary["flows"] == [{"source": 1, "destination": 5, "path": optimum(1, 5),
                                 "delay_s": pytest.approx(summary["flows"][0]["delay_s"]),
                                 "reachable": True}]
    assert "route v" in err  # the recompute log lines


def test_truncated_last_record_is_counted_as_dropped(tmp_path):
    log = write_log(tmp_path / "cut.tlog")
    data = log.read_bytes()
    log.write_bytes(data[:-7])
    summary = replay(log, config(flows=((1, 5),)), fast=True)
    assert summary.dropped.get("truncated") == 1
    assert summary.messages == 2 * 10 * len(LAYOUT)
    assert summary.decoded == summary.messages - 1


def test_not_a_tlog_is_an_error_with_exit_2(tmp_path, capsys):
    text = tmp_path / "notes.tlog"
    text.write_text("this is not a telemetry log\n" * 10)
    code, out, err = run_cli(capsys, text, "--fast", "--json")
    assert code == 2 and out == ""
    assert "not a tlog" in err


def test_missing_file_is_an_error_with_exit_2(tmp_path, capsys):
    code, _, err = run_cli(capsys, tmp_path / "absent.tlog", "--fast")
    assert code == 2 and "absent.tlog" in err


def test_speed_replays_in_real_time_scaled(tmp_path):
    log = write_log(tmp_path / "timed.tlog", seconds=2.0)
    clock = [0.0]
    slept = []

    def sleep(s):
        slept.append(s)
        clock[0] += s

    replay(log, config(flows=((1, 5),)), speed=2.0, sleep=sleep, monotonic=lambda: clock[0])
    span_s = (2.0 - 1 / 5)  # first to last record
    assert sum(slept) == pytest.approx(span_s / 2, abs=0.01)


@needs_real_log
def test_real_log_says_clearly_that_the_paper_link_rule_gives_no_links(capsys):
    code, out, err = run_cli(capsys, REAL_LOG, "--fast", "--json", "--flow", "1:5")
    assert code == 0, err
    summary = json.loads(out)
    assert summary["nodes"] == [1, 2, 3, 4, 5]
    assert summary["messages"] > 17_000 and summary["decoded"] > 0
    assert summary["links"] == 0
    assert summary["flows"][0]["reachable"] is False
    assert "the graph has no links" in err and "O_min 30 m" in err and "--o-min" in err


@needs_real_log
def test_real_log_routes_with_a_smaller_o_min(capsys):
    code, out, err = run_cli(capsys, REAL_LOG, "--fast", "--json", "--o-min", "1",
                             "--o-max", "100", "--flow", "1:5", "-q")
    assert code == 0, err
    summary = json.loads(out)
    [flow] = summary["flows"]
    assert flow["reachable"] and flow["path"][0] == 1 and flow["path"][-1] == 5
    assert flow["delay_s"] > 0
    assert summary["links"] > 0
    assert "no links" not in err
    assert sum(summary["dropped"].values()) > 0  # real logs carry messages we do not use


def test_service_tlog_replays_to_the_same_routes(tmp_path):
    tlog = tmp_path / "recorded.tlog"
    flows = ((1, 5), (7, 4))

    async def record():
        service = RoutingService(ServiceConfig(listen="udpin:127.0.0.1:0", origin=FRAME,
                                               flows=flows, tlog=tlog, debounce_s=0.05,
                                               tick_s=0.01, status_s=0))
        await service.start()
        host, port = service.local_address
        endpoints = []
        try:
            for sysid, xyz in LAYOUT.items():
                c = Codec(sysid, 1)
                ep = await open_endpoint(host, port)
                endpoints.append(ep)
                ep.send(c.encode(PositionReport(sysid, 1, 0, *FRAME.to_geodetic(*xyz))))
                ep.send(c.encode(QueueReport(sysid, 1, QUEUES[sysid], 512)))
            await wait(lambda: service.router.flows[(1, 5)].path == optimum(1, 5))
            gcs = Codec(250, 190)
            ep = await open_endpoint(host, port)
            endpoints.append(ep)
            ep.send(gcs.encode(AttackNotice(250, 190, 0, 1, 3, 1)))
            await wait(lambda: service.router.nodes.attacked == {3}
                       and not service.router.busy and not service.router.due(time.time())
                       and 3 not in service.router.flows[(1, 5)].path)
            return {k: f.path for k, f in service.router.flows.items()}
        finally:
            for ep in endpoints:
                ep.close()
            await service.stop()

    live = asyncio.run(asyncio.wait_for(record(), 60))
    summary = replay(tlog, config(flows=flows), fast=True)
    replayed = {(f["source"], f["destination"]): f["path"] for f in summary.flows}
    assert replayed == live
    assert summary.attacks == [3]


def test_replay_to_sends_the_log_to_a_running_service(tmp_path, capsys):
    log = write_log(tmp_path / "swarm.tlog", seconds=1.0)

    async def body():
        service = RoutingService(ServiceConfig(listen="udpin:127.0.0.1:0", origin=FRAME,
                                               flows=((1, 5),), debounce_s=0.05, tick_s=0.01,
                                               status_s=0))
        await service.start()
        try:
            host, port = service.local_address
            out = await send_log(log, f"udpout:{host}:{port}", fast=True)
            assert out == {"messages": 70, "sent": 70, "send_errors": 0,
                           "clock_jumps": 0}  # 5 Hz x 7 x 2
            await wait(lambda: service.codec.decoded["GLOBAL_POSITION_INT"] == 35)
            await wait(lambda: service.router.flows[(1, 5)].path == optimum(1, 5))
        finally:
            await service.stop()

    asyncio.run(asyncio.wait_for(body(), 60))


def test_replay_to_must_be_udpout(tmp_path, capsys):
    log = write_log(tmp_path / "swarm.tlog", seconds=0.2)
    code, _, err = run_cli(capsys, log, "--to", "udpin:127.0.0.1:0", "--fast")
    assert code == 2 and "udpout" in err


async def open_endpoint(host, port):
    from mavroute.link.transport import open_udp

    return await open_udp(f"udpout:{host}:{port}", lambda data, addr: None)


async def wait(predicate, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        await asyncio.sleep(0.005)


def test_replay_needs_neither_asyncio_nor_the_service():
    code = ("import sys, mavroute.replay; "
            "print(sorted(m for m in ('asyncio', 'mavroute.service', 'mavroute.link.transport') "
            "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         timeout=60, check=True)
    assert out.stdout.strip() == "[]"


def test_replay_reports_the_delay_of_the_final_positions_and_queues(tmp_path):
    """A queue that grows in the last record, too little to move the route, still shows in
    the summary's delay_s: the pushed path priced on the final state, not the recompute's."""
    log = write_log(tmp_path / "swarm.tlog")
    path = optimum(1, 5)
    relay = path[1]
    with TlogWriter(log, append=True) as out:
        out.write(Codec(relay, 1).encode(QueueReport(relay, 1, QUEUES[relay] + 1, 512)),
                  T0_US + 2_000_000)
    served = config(flows=((1, 5),))
    summary = replay(log, served, fast=True)
    (flow,) = summary.flows
    assert flow["path"] == path
    queues = {**QUEUES, relay: QUEUES[relay] + 1}
    ids = list(LAYOUT)
    params = served.network_params()  # the service's hop-cost model, not the paper's default
    topo = build_topology(ids, list(LAYOUT.values()), [queues[i] for i in ids], params)
    expected = sum(topo.delay_s[topo.index(a), topo.index(b)] for a, b in zip(path, path[1:]))
    assert flow["delay_s"] == pytest.approx(expected, rel=1e-4)  # fixes are degE7 and mm
    before = build_topology(ids, list(LAYOUT.values()), [QUEUES[i] for i in ids], params)
    assert flow["delay_s"] > sum(before.delay_s[before.index(a), before.index(b)]
                                 for a, b in zip(path, path[1:]))


def test_the_replay_stepper_routes_records_fed_one_at_a_time_without_a_file():
    """ReplayStepper is the replay's loop without the file and the pacing: at(stamp) then
    feed(packet) per record; a recompute runs when the outbox says so, each line reported."""
    from mavroute.replay import ReplayStepper

    lines = []
    stepper = ReplayStepper(config(flows=((1, 5),)), on_line=lines.append)
    with pytest.raises(ValueError, match="before at"):
        stepper.feed(b"")
    codecs = {s: Codec(s, 1) for s in LAYOUT}
    t0 = T0_US / 1e6
    for k in range(10):
        for sysid, xyz in LAYOUT.items():
            assert stepper.at(t0 + k * 0.2) == pytest.approx(t0 + k * 0.2)
            stepper.feed(codecs[sysid].encode(PositionReport(sysid, 1, k,
                                                             *FRAME.to_geodetic(*xyz))))
    assert stepper.at(t0 - 100.0) == pytest.approx(t0 + 1.8)  # a jump back: time stands still
    assert len(stepper.timeline.jumps) == 1
    end_s = stepper.finish()
    assert end_s > t0 + 1.8 and stepper.decoded == 10 * len(LAYOUT)
    flow = stepper.engine.flows()[0]
    assert flow.path == optimum(1, 5)
    assert lines and lines[0].startswith("route v") and "1->5" in lines[0]
