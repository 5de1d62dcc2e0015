"""`mavroute notice` and `mavroute flow` against a running service, over real loopback sockets.

The service runs in-process (tests/fakes.py's Harness) or as a real `mavroute serve`
subprocess driven by the real console script. Every wait is a condition with a deadline.
"""

import json
import socket
import subprocess
import time

import pytest
from fakes import (
    KEY,
    LISTEN_ANY,
    WAIT_S,
    Harness,
    Serve,
    fly_until_routed,
    mavroute,
    optimum,
    run,
    to,
    until,
)

from mavroute import cli
from mavroute.client import (
    NoticeExchange,
    retry_delay_s,
    send_flow,
    send_notice,
)
from mavroute.link.codec import Codec
from mavroute.link.events import (
    ACCEPTED,
    ACTION_ADD,
    ACTION_REMOVE,
    DUPLICATE,
    STATE_ATTACKED,
    STATE_RESTORED,
    AttackAck,
    AttackNotice,
)
from mavroute.link.transport import open_udp

pytestmark = pytest.mark.loopback

QUIET_SERVE = (*LISTEN_ANY, "--status", "0", "--node-timeout", "60")
"""A real service on a free port, without status lines, that forgets no UAV during a test."""


# --- the exchange, without sockets ---------------------------------------------------------

def test_every_retry_is_the_same_notice_in_a_new_packet():
    client, service = Codec(250, 190), Codec(245, 191)
    exchange = NoticeExchange(client, 3, STATE_ATTACKED, seq=4242, time_usec=1_000_000,
                              timeout_s=5.0)
    packets = [exchange.send(now=0.2 * k) for k in range(3)]
    notices = [e for p in packets for e in service.receive(p, "client")]
    assert notices == [AttackNotice(250, 190, 1_000_000, 4242, 3, STATE_ATTACKED)] * 3
    assert len(set(packets)) == 3  # new MAVLink packet sequence number each time
    assert exchange.sends == 3 and not exchange.done


def test_signed_retries_each_pass_the_services_replay_check():
    client, service = Codec(250, 190, signing_key=KEY), Codec(245, 191, signing_key=KEY)
    exchange = NoticeExchange(client, 3, STATE_ATTACKED, seq=1, time_usec=0)
    events = [e for _ in range(3) for e in service.receive(exchange.send(now=0.0), "client")]
    assert [(type(e).__name__, e.signed) for e in events] == [("AttackNotice", True)] * 3
    assert not service.drops


def test_only_the_ack_of_this_seq_and_uav_ends_the_exchange():
    client, service = Codec(250, 190), Codec(245, 191)
    exchange = NoticeExchange(client, 3, STATE_ATTACKED, seq=9, time_usec=0, timeout_s=2.0)
    exchange.send(now=10.0)
    for other in (AttackAck(250, 8, 3, ACCEPTED), AttackAck(250, 9, 4, ACCEPTED)):
        assert not exchange.receive(service.encode(other), "service", now=10.1)
    assert not exchange.expire(now=11.9)
    assert exchange.receive(service.encode(AttackAck(250, 9, 3, 3)), "service", now=10.2)
    assert exchange.result == "UNKNOWN_SYSTEM"


def test_duplicate_to_a_first_send_is_a_seq_collision_and_renews_the_seq():
    client, service = Codec(250, 190), Codec(245, 191)
    fresh = iter([500, 501])
    exchange = NoticeExchange(client, 3, STATE_ATTACKED, seq=9, time_usec=0,
                              renew_seq=lambda: next(fresh))
    exchange.send(now=0.0)
    assert not exchange.receive(service.encode(AttackAck(250, 9, 3, DUPLICATE)), "s", now=0.01)
    assert exchange.renewed == [9] and exchange.next_send_at() == 0.0  # due at once
    (notice,) = service.receive(exchange.send(now=0.01), "client")
    assert (notice.seq, notice.attacked_system, notice.state) == (500, 3, STATE_ATTACKED)
    exchange.send(now=0.3)  # a retry: now DUPLICATE may answer the first copy, applied
    assert exchange.receive(service.encode(AttackAck(250, 500, 3, DUPLICATE)), "s", now=0.31)
    assert exchange.result == "DUPLICATE" and exchange.sends == 3


def test_a_seq_chosen_by_the_caller_is_never_renewed():
    client, service = Codec(250, 190), Codec(245, 191)
    exchange = NoticeExchange(client, 3, STATE_ATTACKED, seq=9, time_usec=0)
    exchange.send(now=0.0)
    assert exchange.receive(service.encode(AttackAck(250, 9, 3, DUPLICATE)), "s", now=0.01)
    assert exchange.result == "DUPLICATE" and exchange.renewed == []


def test_an_unanswered_exchange_times_out_at_its_deadline():
    exchange = NoticeExchange(Codec(250, 190), 3, STATE_RESTORED, seq=1, time_usec=0,
                              timeout_s=1.0)
    exchange.send(now=5.0)
    assert exchange.next_send_at() == pytest.approx(5.0 + retry_delay_s(1))
    assert not exchange.expire(now=5.9)
    assert exchange.expire(now=6.0) and exchange.result == "timeout"


def test_retries_back_off_to_a_ceiling():
    delays = [retry_delay_s(n) for n in range(1, 10)]
    assert delays == sorted(delays) and 0.2 <= delays[0] and delays[-1] <= 0.5


# --- in-process service ------------------------------------------------------------------

def test_notice_about_a_known_uav_is_accepted_and_the_route_recovers():
    async def body():
        async with Harness(flows=((1, 5),)) as h:
            await h.fly()
            await h.until_chain(1, 5, [1, 3, 4, 5])
            result = await send_notice(to(h.service.local_address), 3, STATE_ATTACKED)
            assert (result.result, result.attacked_system, result.state) == \
                ("ACCEPTED", 3, "attacked")
            assert result.ok and result.sends >= 1 and result.rtt_s is not None
            assert h.service.router.nodes.attacked == {3}
            await h.until_chain(1, 5, optimum(1, 5, attacked=[3]))
            restored = await send_notice(to(h.service.local_address), 3, STATE_RESTORED)
            assert restored.result == "ACCEPTED" and restored.state == "restored"
            assert h.service.router.nodes.attacked == set()

    run(body())


def test_a_copy_of_an_applied_notice_is_duplicate_and_an_unknown_uav_is_refused():
    async def body():
        async with Harness(flows=((1, 5),)) as h:
            await h.fly()
            address = to(h.service.local_address)
            first = await send_notice(address, 3, STATE_ATTACKED, seq=77)
            again = await send_notice(address, 3, STATE_ATTACKED, seq=77)
            unknown = await send_notice(address, 99, STATE_ATTACKED)
            assert [first.result, again.result, unknown.result] == \
                ["ACCEPTED", "DUPLICATE", "UNKNOWN_SYSTEM"]
            assert again.ok and not unknown.ok
            assert h.service.router.nodes.attacked == {3}

    run(body())


def test_a_lost_notice_is_sent_again_until_acknowledged():
    """A fake service that ignores the first two copies: the third one is answered."""
    async def body():
        server_codec = Codec(245, 191)
        heard = []

        def on_datagram(data, addr):
            for event in server_codec.receive(data, addr):
                heard.append(event)
                if len(heard) == 3:
                    server.send(server_codec.encode(AttackAck(250, event.seq, event.attacked_system,
                                                              ACCEPTED)), addr)

        server = await open_udp("udpin:127.0.0.1:0", on_datagram)
        try:
            result = await send_notice(to(server.local_address), 5, STATE_ATTACKED, seq=123,
                                       timeout_s=WAIT_S)
        finally:
            server.close()
        assert result.result == "ACCEPTED" and result.sends >= 3  # 3 unless the ACK is slow
        assert len({(e.seq, e.time_usec, e.attacked_system, e.state) for e in heard}) == 1
        assert heard[0].seq == 123 and heard[0].time_usec == result.time_usec

    run(body())


def test_a_reused_seq_answered_duplicate_is_sent_again_as_a_new_notice():
    """A fake service that has seen the client's first seq before (a restarted client)."""
    async def body():
        server_codec = Codec(245, 191)
        heard = []

        def on_datagram(data, addr):
            for event in server_codec.receive(data, addr):
                result = DUPLICATE if not heard or event.seq == heard[0].seq else ACCEPTED
                heard.append(event)
                server.send(server_codec.encode(AttackAck(250, event.seq, event.attacked_system,
                                                          result)), addr)

        server = await open_udp("udpin:127.0.0.1:0", on_datagram)
        try:
            result = await send_notice(to(server.local_address), 5, STATE_RESTORED,
                                       timeout_s=WAIT_S)
        finally:
            server.close()
        assert result.result == "ACCEPTED" and set(result.renewed_seqs) == {heard[0].seq}
        assert result.seq != heard[0].seq and result.sends >= 2
        assert {(e.time_usec, e.attacked_system, e.state) for e in heard} == \
            {(result.time_usec, 5, STATE_RESTORED)}

    run(body())


def test_no_answer_is_a_timeout_after_several_sends():
    async def body():
        silent = await open_udp("udpin:127.0.0.1:0", lambda data, addr: None)
        try:
            result = await send_notice(to(silent.local_address), 3, STATE_ATTACKED,
                                       timeout_s=0.8)
        finally:
            silent.close()
        assert result.result == "timeout" and not result.ok
        assert result.sends >= 2 and result.rtt_s is None

    run(body())


def test_signing_unsigned_notice_rejected_signed_one_accepted():
    async def body():
        async with Harness(flows=((1, 5),), signing_key=KEY) as h:
            await h.fly()
            address = to(h.service.local_address)
            unsigned = await send_notice(address, 3, STATE_ATTACKED)
            assert unsigned.result == "REJECTED" and not unsigned.ok
            assert h.service.router.nodes.attacked == set()
            signed = await send_notice(address, 3, STATE_ATTACKED, signing_key=KEY)
            assert signed.result == "ACCEPTED"
            assert h.service.router.nodes.attacked == {3}

    run(body())


def test_with_a_key_an_unsigned_ack_does_not_count():
    async def body():
        async with Harness(flows=()) as h:  # the service does not sign
            await h.fly([3])
            result = await send_notice(to(h.service.local_address), 3, STATE_ATTACKED,
                                       signing_key=KEY, timeout_s=0.6)
            assert result.result == "timeout" and result.dropped.get("unsigned", 0) >= 1

    run(body())


def test_flow_add_is_routed_and_remove_stops_it():
    async def body():
        async with Harness(flows=()) as h:
            await h.fly()
            address = to(h.service.local_address)
            added = await send_flow(address, 7, 4, ACTION_ADD)
            assert added["sends"] == 3 and added["acknowledged"] is False
            await h.until_chain(7, 4, [7, 2, 4])
            assert list(h.service.router.flows) == [(7, 4)]
            await send_flow(address, 7, 4, ACTION_REMOVE)
            await until(lambda: not h.service.router.flows, what="the flow removed")
            assert h.service.router.counters["flows_added"] == 1  # the copies changed nothing

    run(body())


def test_a_signing_service_takes_only_signed_flows():
    async def body():
        async with Harness(flows=(), signing_key=KEY) as h:
            await h.fly()
            address = to(h.service.local_address)
            await send_flow(address, 7, 4, ACTION_ADD)
            await until(lambda: h.service.router.counters["flows_refused"] >= 3,
                        what="three refused copies")
            assert not h.service.router.flows
            await send_flow(address, 7, 4, ACTION_ADD, signing_key=KEY)
            await h.until_chain(7, 4, [7, 2, 4])

    run(body())


# --- the console script ------------------------------------------------------------------

def test_bad_arguments_exit_2_with_the_reason_last(capsys):
    """The reason is the last line, or the line before the hint that names --help."""
    cases = [
        (["notice", "--to", "udpout:127.0.0.1:9", "--attack", "0"], "--attack"),
        (["notice", "--to", "udpout:127.0.0.1:9", "--attack", "3", "--restore", "3"],
         "not allowed with"),
        (["notice", "--to", "udpout:127.0.0.1:9"], "one of the arguments --attack --restore"),
        (["notice", "--to", "udpin:127.0.0.1:9", "--attack", "3"], "udpout:HOST:PORT"),
        (["notice", "--to", "tcp:127.0.0.1:9", "--attack", "3"], "unknown scheme"),
        (["notice", "--to", "udpout:127.0.0.1:9", "--attack", "3", "--timeout", "0"],
         "--timeout"),
        (["notice", "--to", "udpout:127.0.0.1:9", "--attack", "3", "--sysid", "256"],
         "--sysid"),
        (["flow", "--to", "udpout:127.0.0.1:9", "--add", "3:3"], "two different"),
        (["flow", "--to", "udpout:127.0.0.1:9", "--remove", "3"], "S:D"),
        # one notice or flow change per command: a second one is refused, not the last taken
        (["notice", "--to", "udpout:127.0.0.1:9", "--restore", "4", "--restore", "10"],
         "--restore given twice"),
        (["flow", "--to", "udpout:127.0.0.1:9", "--add", "1:5", "--add", "2:6"],
         "--add given twice"),
    ]
    for argv, reason in cases:
        with pytest.raises(SystemExit) as exc:
            cli.main(argv)
        assert exc.value.code == 2, argv
        lines = capsys.readouterr().err.strip().splitlines()
        if lines[-1] == f"(run 'mavroute {argv[0]} --help' for every option)":
            lines.pop()
        last = lines[-1]
        assert last.startswith(f"mavroute {argv[0]}: error: ") and reason in last, (argv, last)


def test_an_unreadable_signing_key_is_a_usage_error(capsys, tmp_path):
    missing = tmp_path / "nope.key"
    assert cli.main(["notice", "--to", "udpout:127.0.0.1:9", "--attack", "3",
                     "--signing-key", str(missing)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "nope.key" in err[0]


def test_flow_to_a_closed_port_is_exit_1_and_says_nothing_was_sent(capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        closed = probe.getsockname()  # free again once closed: "port unreachable"
    assert cli.main(["flow", "--to", to(closed), "--add", "1:5"]) == 1
    out = capsys.readouterr().out
    assert out.startswith("not sent: ROUTE_FLOW add 1->5") and "listening" in out, out
    assert cli.main(["flow", "--to", to(closed), "--remove", "1:5", "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["send_errors"] == {"ConnectionRefusedError": doc["sends"]}


def test_notice_with_nothing_listening_times_out_with_exit_1(capsys):
    # A bound socket that never reads: no ICMP either, so the client hears only silence.
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as silent:
        silent.bind(("127.0.0.1", 0))
        code = cli.main(["notice", "--to", to(silent.getsockname()), "--attack", "3",
                         "--timeout", "0.6", "--json"])
    assert code == 1
    out = json.loads(capsys.readouterr().out)
    assert out["result"] == "timeout" and out["sends"] >= 2 and out["attacked_system"] == 3
    assert out["state"] == "attacked" and out["rtt_s"] is None


def test_notice_to_a_closed_port_says_nothing_listens(capsys):
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind(("127.0.0.1", 0))
        closed = probe.getsockname()  # free again once closed: "port unreachable"
    assert cli.main(["notice", "--to", to(closed), "--attack", "3", "--timeout", "0.6"]) == 1
    captured = capsys.readouterr()
    assert captured.out.startswith("timeout: no ROUTE_ATTACK_ACK")
    assert captured.err == ""  # the transport's warnings are folded into that one line


@pytest.mark.slow
def test_console_script_against_a_real_serve():
    with Serve(*QUIET_SERVE, "--flow", "1:5") as serve:
        target = to(serve.wait_listening())

        async def body():
            uavs = await fly_until_routed(serve.address)
            try:
                code, out, _ = await mavroute("notice", "--to", target, "--attack", "3", "--json")
                first = json.loads(out)
                assert code == 0 and first["result"] == "ACCEPTED", out
                assert first["attacked_system"] == 3 and first["state"] == "attacked"
                assert first["sends"] >= 1 and first["to"] == target
                code, out, _ = await mavroute("notice", "--to", target, "--attack", "3", "--json")
                again = json.loads(out)
                assert code == 0 and again["result"] in ("ACCEPTED", "DUPLICATE"), out
                assert again["seq"] != first["seq"]  # a new notice (a drawn seq the service
                # remembers is answered DUPLICATE at once, and the client draws again)
                code, out, _ = await mavroute("notice", "--to", target, "--attack", "99")
                assert code == 1 and out.startswith("UNKNOWN_SYSTEM"), out
                code, out, _ = await mavroute("notice", "--to", target, "--restore", "3")
                assert code == 0 and out.startswith("ACCEPTED: uav 3 restored"), out
                code, out, _ = await mavroute("flow", "--to", target, "--add", "7:4")
                assert code == 0 and "3 times" in out and "no acknowledgement" in out, out
                await until(lambda: 4 in uavs[6].routes, timeout_s=WAIT_S * 2,
                            what="UAV 7 routed to 4")
                code, out, err = await mavroute("notice", "--to", target, "--attack", "256")
                assert code == 2 and err.strip().splitlines()[-2:] == [
                    "mavroute notice: error: argument --attack: expected a UAV sysid in "
                    "1..254, got 256", "(run 'mavroute notice --help' for every option)"], err
            finally:
                for uav in uavs:
                    uav.close()

        run(body())
        log = serve.text()
    assert "uav 3 destroyed" in log and "flow 7->4 added" in log


@pytest.mark.slow
def test_console_script_signing_against_a_real_serve(tmp_path):
    key_file = tmp_path / "swarm.key"
    key_file.write_text("swarm passphrase\n")
    with Serve(*QUIET_SERVE, "--flow", "1:5", "--signing-key", str(key_file)) as serve:
        target = to(serve.wait_listening())

        async def body():
            uavs = await fly_until_routed(serve.address)
            try:
                code, out, _ = await mavroute("notice", "--to", target, "--attack", "3")
                assert code == 1 and out.startswith("REJECTED"), out
                code, out, _ = await mavroute("notice", "--to", target, "--attack", "3",
                                              "--signing-key", str(key_file), "--json")
                assert code == 0 and json.loads(out)["result"] == "ACCEPTED", out
            finally:
                for uav in uavs:
                    uav.close()

        run(body())
        log = serve.text()
    assert "uav 3 destroyed" in log
