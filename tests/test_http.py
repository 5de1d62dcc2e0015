"""``serve --http``: the state view, /api/state, /metrics, /events and ``mavroute status``."""

import asyncio
import json
import re
import socket
import subprocess
import sys
import urllib.error
import urllib.request

import pytest

from fakes import GCS, LAYOUT, LISTEN_ANY, Harness, free_tcp_port, optimum, run, until
from mavroute.cli import main
from mavroute.control.engine import Engine, ServiceConfig
from mavroute.control.view import RecomputeLog, render_metrics, state_view
from mavroute.argtypes import parse_http_address
from mavroute.link.codec import Codec
from mavroute.link.events import AttackNotice, PositionReport
from mavroute.ops_cli import format_status

pytestmark = pytest.mark.loopback


def get(port, path, timeout=10):
    with urllib.request.urlopen(f"http://127.0.0.1:{port}{path}", timeout=timeout) as r:
        return r.status, r.headers.get("Content-Type"), r.read()


async def aget(port, path):
    return await asyncio.to_thread(get, port, path)


def test_state_view_of_an_engine_without_traffic_is_empty_and_json():
    view = state_view(Engine(ServiceConfig(flows=((1, 5),))), now=0.0)
    assert view["nodes"] == [] and view["links"] == [] and view["attacked"] == []
    assert view["flows"] == [{"source": 1, "destination": 5, "path": None, "delay_s": None,
                              "optimal_delay_s": None, "computed": False, "reachable": False}]
    assert view["route_version"] == 0 and view["next_hops"] == {"5": {}}
    json.dumps(view, allow_nan=False)


def test_state_view_marks_attacked_and_timed_out_uavs_and_cuts_their_links():
    engine = Engine(ServiceConfig(node_timeout_s=5.0))
    for sysid, north_m in ((1, 0), (2, 100), (3, 200)):
        codec = Codec(sysid, 1)
        lat = 473977420 + round(north_m / 111_319.49 * 1e7)
        engine.receive(codec.encode(PositionReport(sysid, 1, 0, lat, 85455940, 500_000)),
                       ("127.0.0.1", 1000 + sysid), 0.0)
    view = state_view(engine, now=1.0)
    assert [n["id"] for n in view["nodes"]] == [1, 2, 3]
    assert round(view["nodes"][1]["y"]) == 100 and view["nodes"][1]["z"] == 0.0
    assert view["links"] == [[1, 2], [1, 3], [2, 3]]
    engine.nodes.mark_attacked(2)
    view = state_view(engine, now=1.0)
    assert view["attacked"] == [2] and view["links"] == [[1, 3]]
    assert [n["attacked"] for n in view["nodes"]] == [False, True, False]
    view = state_view(engine, now=10.0)  # all silent past the timeout: a fault, shown as such
    assert [n["timed_out"] for n in view["nodes"]] == [True, True, True]
    assert view["links"] == [] and not any(n["live"] for n in view["nodes"])
    assert engine.nodes.live_sysids(1.0) == [1, 2, 3]  # the view expired nobody


def test_recompute_log_histogram_is_cumulative():
    log = RecomputeLog(buckets_s=(0.01, 1.0))
    for v, took in enumerate((0.001, 0.5, 0.5, 3.0), start=1):
        log.record(v, took, now=100.0 + v)
    assert log.cumulative() == [(0.01, 1), (1.0, 3), (float("inf"), 4)]
    assert log.count == 4 and log.sum_s == pytest.approx(4.001) and log.time_of(2) == 102.0
    with pytest.raises(ValueError):
        RecomputeLog(buckets_s=(1.0, 0.5))


@pytest.mark.parametrize("text, expected", [
    ("127.0.0.1:8080", ("127.0.0.1", 8080)), (":9000", ("127.0.0.1", 9000)),
    ("8081", ("127.0.0.1", 8081)), ("[::1]:80", ("::1", 80)), ("0.0.0.0:0", ("0.0.0.0", 0))])
def test_parse_http_address(text, expected):
    assert parse_http_address(text) == expected


@pytest.mark.parametrize("text", ["127.0.0.1:http", "127.0.0.1:70000", "::1:80", "[]:80", "x:"])
def test_bad_http_address_is_exit_2_with_the_reason(text, capsys):
    with pytest.raises(SystemExit) as exc:
        main(["serve", "--http", text])
    assert exc.value.code == 2
    assert "--http" in capsys.readouterr().err


def test_api_metrics_and_events_follow_an_attack():
    async def body():
        async with Harness(flows=((1, 5), (7, 4)), http=("127.0.0.1", 0)) as h:
            port = h.service.http.address[1]
            assert h.service.http.address[0] == "127.0.0.1"
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            await h.until_chain(7, 4, [7, 2, 4])
            status, kind, body = await aget(port, "/api/state")
            assert status == 200 and kind == "application/json"
            state = json.loads(body)
            assert {n["id"] for n in state["nodes"]} == set(LAYOUT)
            assert all(n["live"] and not n["attacked"] for n in state["nodes"])
            node1 = next(n for n in state["nodes"] if n["id"] == 1)
            assert (round(node1["x"]), round(node1["y"]), round(node1["z"])) == (0, 0, 100)
            assert [1, 3] in state["links"] and [4, 5] in state["links"]
            flows = {(f["source"], f["destination"]): f for f in state["flows"]}
            assert flows[(1, 5)]["path"] == [1, 3, 4, 5] and flows[(1, 5)]["delay_s"] > 0
            assert state["next_hops"]["5"] == {"1": 3, "3": 4, "4": 5}
            assert state["route_version"] >= 1 and state["counters"]["datagrams_in"] > 0
            assert state["recomputes"][0]["time_s"] is not None

            gcs = await h.ground()
            gcs.send(AttackNotice(GCS, 190, 0, 1, 3, 1))
            recovered = optimum(1, 5, attacked=[3])
            await h.until_chain(1, 5, recovered)
            await until(lambda: h.service.router.reports[-1].reason.startswith("attack"),
                        what="the attack's recompute")
            state = json.loads((await aget(port, "/api/state"))[2])
            assert state["attacked"] == [3]
            assert next(n for n in state["nodes"] if n["id"] == 3)["attacked"]
            assert not any(3 in pair for pair in state["links"])
            assert {(f["source"], f["destination"]): f["path"]
                    for f in state["flows"]}[(1, 5)] == recovered
            assert state["recomputes"][0]["reason"] == "attack on 3"
            assert state["counters"]["notices_accepted"] == 1

            status, kind, body = await aget(port, "/metrics")
            assert status == 200 and kind.startswith("text/plain; version=0.0.4")
            text = body.decode()
            assert re.search(r"^mavroute_notices_total\{result=\"accepted\"\} 1$", text, re.M)
            assert re.search(r"^mavroute_live_uavs 7$", text, re.M)
            assert re.search(r"^mavroute_flows 2$", text, re.M)
            assert "# TYPE mavroute_recompute_seconds histogram" in text
            count = int(re.search(r"^mavroute_recompute_seconds_count (\d+)$", text, re.M)[1])
            inf = int(re.search(r'^mavroute_recompute_seconds_bucket\{le="\+Inf"\} (\d+)$',
                                text, re.M)[1])
            assert count == inf == h.service.router.counters["recomputes"]
            for line in text.splitlines():
                assert line.startswith(("# HELP mavroute_", "# TYPE mavroute_", "mavroute_"))

            status, kind, page = await aget(port, "/")
            assert status == 200 and kind.startswith("text/html")
            assert b"EventSource" in page and b"http://" not in page.replace(
                b"http://www.w3.org/2000/svg", b"")  # nothing fetched from elsewhere
            with pytest.raises(urllib.error.HTTPError) as exc:
                await aget(port, "/nope")
            assert exc.value.code == 404

            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(b"GET /events HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            await writer.drain()
            head = await asyncio.wait_for(reader.readuntil(b"\r\n\r\n"), 10)
            assert b"text/event-stream" in head
            event = await asyncio.wait_for(reader.readuntil(b"\n\n"), 10)  # retry:
            event = await asyncio.wait_for(reader.readuntil(b"\n\n"), 10)
            assert event.startswith(b"event: state\ndata: ")
            assert json.loads(event.split(b"data: ", 1)[1])["attacked"] == [3]
            writer.close()

            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(b"garbage\r\n\r\n")
            assert (await asyncio.wait_for(reader.read(), 10)).startswith(b"HTTP/1.1 400")
            writer.close()
            reader, writer = await asyncio.open_connection("127.0.0.1", port)
            writer.write(b"POST / HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n")
            assert (await asyncio.wait_for(reader.read(), 10)).startswith(b"HTTP/1.1 405")
            writer.close()
            assert (await aget(port, "/api/state"))[0] == 200  # still serving
        with pytest.raises(OSError):
            get(port, "/api/state", timeout=2)  # stopped with the service

    run(body())


def test_metrics_render_without_a_service():
    text = render_metrics(Engine(), now=0.0)
    assert "mavroute_datagrams_in_total 0" in text
    assert 'mavroute_recompute_seconds_bucket{le="+Inf"} 0' in text


def test_serve_http_port_in_use_is_exit_2():
    with socket.socket() as busy:
        busy.bind(("127.0.0.1", 0))
        busy.listen()
        port = busy.getsockname()[1]
        proc = subprocess.run(
            [sys.executable, "-m", "mavroute.cli", "serve", "--listen", "udpin:127.0.0.1:0",
             "--http", f"127.0.0.1:{port}"], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert f"127.0.0.1:{port}" in proc.stderr and "Traceback" not in proc.stderr


def test_status_against_a_running_serve_and_when_unreachable(start_serve):
    port = free_tcp_port()
    serve = start_serve(*LISTEN_ANY, "--flow", "1:5", "--http", f"127.0.0.1:{port}",
                        "--status", "0")
    try:
        serve.wait_for("live view on")
        cmd = [sys.executable, "-m", "mavroute.cli", "status"]
        out = subprocess.run(cmd + ["--to", f"http://127.0.0.1:{port}"], capture_output=True,
                             text=True, timeout=60)
        assert out.returncode == 0, out.stderr
        assert "0 uavs live" in out.stdout and "1->5  unreachable" in out.stdout
        assert "attacked: none" in out.stdout and "drops: none" in out.stdout
        out = subprocess.run(cmd + ["--http", f"127.0.0.1:{port}", "--json"],
                             capture_output=True, text=True, timeout=60)
        assert out.returncode == 0
        state = json.loads(out.stdout)
        assert state["flows"][0]["source"] == 1 and "next_hops" in state
    finally:
        serve.stop()
    out = subprocess.run(cmd + ["--to", f"http://127.0.0.1:{port}", "--timeout", "2"],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 1
    assert "cannot reach" in out.stderr and "Traceback" not in out.stderr
    out = subprocess.run(cmd + ["--to", "udpout:127.0.0.1:14550"], capture_output=True,
                         text=True, timeout=60)
    assert out.returncode == 2 and "http://HOST:PORT" in out.stderr


def test_format_status_shows_tables_attacks_and_drops():
    text = format_status({
        "route_version": 4, "attacked": [3],
        "nodes": [{"id": i, "live": True, "timed_out": False} for i in (1, 2, 4, 5)]
                 + [{"id": 6, "live": False, "timed_out": True}],
        "flows": [{"source": 1, "destination": 5, "path": [1, 2, 4, 5], "delay_s": 4.5e-4},
                  {"source": 6, "destination": 5, "path": None, "delay_s": None,
                   "computed": True}],
        "next_hops": {"5": {"1": 2, "2": 4, "4": 5, "6": 0}},
        "drops": {"bad_crc": 2}, "counters": {"datagrams_in": 10},
        "recomputes": [{"route_version": 4, "reason": "attack on 3", "time_s": 0.0,
                        "compute_s": 0.003}]}, "http://x")
    assert "route v4, 4 uavs live, 1 attacked, 2 flows, timed out: 6" in text
    assert "1->5  1-2-4-5  450.0 us" in text and "6->5  unreachable" in text
    assert "to 5: 1->2, 2->4, 4->5, 6->none" in text
    assert "attacked: 3" in text and "drops: bad_crc 2" in text
    assert "v4 attack on 3 (3.0 ms)" in text


def test_metrics_and_the_status_line_list_the_same_notice_results():
    from mavroute.link.events import NOTICE_RESULTS
    from mavroute.service import RoutingService

    service = RoutingService(ServiceConfig(status_s=0))
    for n, result in enumerate(NOTICE_RESULTS, start=1):
        service.router.counters[f"notices_{result}"] = n
    metrics = dict(re.findall(r'^mavroute_notices_total\{result="(\w+)"\} (\d+)$',
                              render_metrics(service.engine, now=0.0), re.M))
    notices = re.search(r"\| notices ((?:\w+ \d+ ?)+) \|", service.status_line()).group(1)
    status = dict(zip(notices.split()[::2], notices.split()[1::2]))
    assert list(metrics) == list(status) == list(NOTICE_RESULTS)
    assert metrics == status == {r: str(n) for n, r in enumerate(NOTICE_RESULTS, start=1)}
    assert {"superseded", "impossible"} <= set(metrics)
    shown = format_status({"route_version": 1, "nodes": [], "attacked": [], "flows": [],
                           "next_hops": {}, "drops": {}, "recomputes": [],
                           "counters": {f"notices_{r}": 1 for r in NOTICE_RESULTS}})
    assert all(f"notices_{r} 1" in shown for r in NOTICE_RESULTS)
