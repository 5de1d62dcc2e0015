"""MAVLink 2 signing: key files, signed notices and flows, refusals, replay, telemetry policy."""

from __future__ import annotations

import dataclasses
import hashlib
import time

import pytest
from fakes import LISTEN_ANY

from mavroute.link import dialect
from mavroute.link.codec import SIGNING_EPOCH_UNIX_S, Codec, load_signing_key
from mavroute.link._signing import LEAD_MARGIN_S, LEAD_SLACK_S
from mavroute.link.events import (
    AttackAck,
    AttackNotice,
    FlowRequest,
    Heartbeat,
    PositionReport,
    QueueReport,
    Refused,
    RouteUpdate,
)

KEY = hashlib.sha256(b"swarm secret").digest()
OTHER_KEY = hashlib.sha256(b"not the secret").digest()
PEER = ("127.0.0.1", 14551)
NOW_S = 1_760_000_000.0
NOTICE = AttackNotice(9, 1, time_usec=1, seq=42, attacked_system=7, state=1)
FLOW = FlowRequest(9, 1, source=1, destination=5, action=1)
POS = PositionReport(9, 1, 1000, 473977420, 85455940, 488000)


class Clock:
    """A settable clock, so signing timestamps are deterministic."""

    def __init__(self, now_s: float = NOW_S) -> None:
        self.now_s = now_s

    def __call__(self) -> float:
        return self.now_s


def detector(key=KEY, link_id=0, clock=None) -> Codec:
    return Codec(9, 1, signing_key=key, link_id=link_id, clock=clock or Clock())


def service(key=KEY, clock=None, **kw) -> Codec:
    return Codec(245, 191, signing_key=key, clock=clock or Clock(), **kw)


# ---------------------------------------------------------------- key files


def test_a_32_byte_file_is_the_raw_key(tmp_path):
    path = tmp_path / "raw.key"
    path.write_bytes(bytes(range(32)))
    assert load_signing_key(path) == bytes(range(32))


def test_a_passphrase_is_hashed_like_mavproxy_with_one_newline_stripped(tmp_path):
    path = tmp_path / "pass.txt"
    path.write_text("swarm secret\n")
    assert load_signing_key(path) == hashlib.sha256("swarm secret".encode("utf-8")).digest() == KEY
    path.write_text("swarm secret")
    assert load_signing_key(path) == KEY
    path.write_text("swarm secret\n\n")
    assert load_signing_key(path) == hashlib.sha256(b"swarm secret\n").digest()


@pytest.mark.parametrize("content", [b"", b"\n"], ids=["empty", "newline-only"])
def test_an_empty_key_file_is_a_clear_error_naming_the_file(tmp_path, content):
    path = tmp_path / "empty.key"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=f"signing key file {path} is empty"):
        load_signing_key(path)


def test_a_missing_or_unreadable_key_file_is_a_clear_error(tmp_path):
    with pytest.raises(ValueError, match=f"signing key file {tmp_path / 'nope.key'}: cannot read"):
        load_signing_key(tmp_path / "nope.key")
    with pytest.raises(ValueError, match="cannot read"):
        load_signing_key(tmp_path)  # a directory


# ---------------------------------------------------------------- notices and flows


def test_correctly_signed_notice_and_flow_are_accepted_and_marked_signed():
    sender, receiver = detector(), service()
    assert receiver.receive(sender.encode(NOTICE), PEER) == [dataclasses.replace(NOTICE, signed=True)]
    assert receiver.receive(sender.encode(FLOW), PEER) == [dataclasses.replace(FLOW, signed=True)]
    assert sum(receiver.drops.values()) == 0


def test_unsigned_notice_is_refused_with_seq_and_attacked_system_for_the_ack():
    receiver = service()
    events = receiver.receive(Codec(9, 1).encode(NOTICE), PEER)
    assert events == [Refused(9, 1, 61501, "unsigned", seq=42, attacked_system=7, state=1)]
    assert receiver.drops == {"unsigned": 1}


def test_notice_signed_with_another_key_is_refused_bad_signature():
    receiver = service()
    events = receiver.receive(detector(key=OTHER_KEY).encode(NOTICE), PEER)
    assert events == [Refused(9, 1, 61501, "bad_signature", seq=42, attacked_system=7, state=1)]
    assert receiver.drops == {"bad_signature": 1}


def test_tampered_signed_notice_is_refused_bad_signature():
    packet = bytearray(detector().encode(NOTICE))
    packet[-1] ^= 0x01  # last signature byte; the CRC does not cover the signature
    receiver = service()
    (refused,) = receiver.receive(bytes(packet), PEER)
    assert refused.reason == "bad_signature" and receiver.drops == {"bad_signature": 1}


def test_unsigned_flow_is_refused():
    receiver = service()
    assert receiver.receive(Codec(9, 1).encode(FLOW), PEER) == [Refused(9, 1, 61503, "unsigned")]


def test_replayed_packet_is_refused_even_from_another_address():
    packet = detector().encode(NOTICE)
    receiver = service()
    assert receiver.receive(packet, PEER)[0].signed
    replay = receiver.receive(packet, ("127.0.0.1", 40000))  # the timestamp table is shared
    assert replay == [Refused(9, 1, 61501, "replayed", seq=42, attacked_system=7, state=1)]
    assert receiver.drops == {"replayed": 1}


def test_older_timestamp_on_a_stream_is_replayed_but_newer_is_accepted():
    clock = Clock()
    sender = detector(clock=clock)
    first = sender.encode(NOTICE)
    second = sender.encode(dataclasses.replace(NOTICE, seq=43))
    receiver = service()
    assert receiver.receive(second, PEER)[0].signed
    assert receiver.receive(first, PEER)[0].reason == "replayed"
    clock.now_s += 1
    assert receiver.receive(sender.encode(dataclasses.replace(NOTICE, seq=44)), PEER)[0].signed


def test_streams_are_keyed_by_sysid_compid_and_link_id():
    receiver = service()
    on_link_0 = detector(link_id=0).encode(NOTICE)
    on_link_1 = detector(link_id=1).encode(NOTICE)  # same timestamp, other link: a new stream
    assert receiver.receive(on_link_0, PEER)[0].signed
    assert receiver.receive(on_link_1, PEER)[0].signed


def test_new_stream_older_than_a_minute_is_replayed_unless_disabled():
    old = detector(clock=Clock(NOW_S - 61)).encode(NOTICE)
    assert service().receive(old, PEER)[0].reason == "replayed"
    assert service(max_stream_age_s=None).receive(old, PEER)[0].signed
    assert service().receive(detector(clock=Clock(NOW_S - 59)).encode(NOTICE), PEER)[0].signed


def test_forged_future_timestamp_cannot_lock_out_the_real_sender():
    forger = detector(key=OTHER_KEY, clock=Clock(NOW_S + 3600))
    receiver = service()
    assert receiver.receive(forger.encode(NOTICE), PEER)[0].reason == "bad_signature"
    assert receiver.receive(detector().encode(NOTICE), PEER)[0].signed


def test_without_a_key_notices_are_accepted_but_never_marked_signed():
    receiver = Codec(245, 191)
    assert receiver.receive(detector().encode(NOTICE), PEER) == [NOTICE]
    assert receiver.receive(Codec(9, 1).encode(NOTICE), PEER) == [NOTICE]


# ---------------------------------------------------------------- telemetry policy


def test_unsigned_telemetry_is_accepted_by_default():
    plain = Codec(9, 1)
    receiver = service()
    events = receiver.receive(plain.encode(POS) + plain.encode(QueueReport(9, 1, 2, 512)), PEER)
    assert events == [POS, QueueReport(9, 1, 2, 512)]


def test_unsigned_telemetry_is_dropped_when_not_accepted():
    plain = Codec(9, 1)
    receiver = service(accept_unsigned_telemetry=False)
    datagram = plain.encode(POS) + plain.encode(Heartbeat(9, 1, 2, 3)) + plain.encode(QueueReport(9, 1, 2, 512))
    assert receiver.receive(datagram, PEER) == []
    assert receiver.drops == {"unsigned": 3}


def test_signed_telemetry_is_verified():
    receiver = service(accept_unsigned_telemetry=False)
    assert receiver.receive(detector().encode(POS), PEER) == [POS]
    assert receiver.receive(detector(key=OTHER_KEY).encode(POS), PEER) == []
    assert receiver.drops == {"bad_signature": 1}


# ---------------------------------------------------------------- outgoing signatures


def test_outgoing_packets_are_signed_as_pymavlink_verifies_them():
    clock = Clock()
    sender = Codec(245, 191, signing_key=KEY, link_id=3, clock=clock)
    verifier = dialect.MAVLink(None)
    verifier.signing.secret_key = KEY
    verifier.signing.timestamp = int((NOW_S - 10 - SIGNING_EPOCH_UNIX_S) * 1e5)
    update = RouteUpdate(9, 0, 5, 4, 2, 1000, 1)
    first, second = sender.encode(update), sender.encode(update)
    assert first[2] & 0x01 and len(first) == 12 + first[1] + 13
    for packet in (first, second):
        (message,) = verifier.parse_buffer(packet)
        assert message.get_type() == "ROUTE_NEXT_HOP" and message.get_signed() and message.get_link_id() == 3
    stamp = int.from_bytes(first[-12:-6], "little")
    assert stamp == int((NOW_S - SIGNING_EPOCH_UNIX_S) * 100_000)
    assert int.from_bytes(second[-12:-6], "little") == stamp + 1


def test_signing_timestamps_follow_the_clock_and_never_go_back():
    clock = Clock()
    sender = detector(clock=clock)
    first = int.from_bytes(sender.encode(NOTICE)[-12:-6], "little")
    clock.now_s -= 100  # the wall clock jumps back
    assert int.from_bytes(sender.encode(NOTICE)[-12:-6], "little") == first + 1
    clock.now_s += 200
    assert int.from_bytes(sender.encode(NOTICE)[-12:-6], "little") == int(
        (clock.now_s - SIGNING_EPOCH_UNIX_S) * 100_000
    )


def test_pymavlink_signed_notice_is_accepted():
    mav = dialect.MAVLink(None, 9, 1)
    mav.signing.secret_key = KEY
    mav.signing.sign_outgoing = True
    mav.signing.timestamp = int((NOW_S - SIGNING_EPOCH_UNIX_S) * 1e5)
    packet = mav.route_attack_notice_encode(1, 42, 7, 1).pack(mav)
    assert service().receive(packet, PEER) == [dataclasses.replace(NOTICE, signed=True)]


def test_signed_ack_is_marked_signed_and_an_unsigned_one_is_not():
    ack = AttackAck(9, 42, 7, 0)
    uav = Codec(9, 1, signing_key=KEY, clock=Clock(), accept_unsigned_telemetry=False)
    (heard,) = uav.receive(service().encode(ack), PEER)
    assert heard.signed and (heard.seq, heard.result) == (42, 0)
    assert uav.receive(Codec(245, 191).encode(ack), PEER) == []  # unsigned: dropped
    assert uav.drops == {"unsigned": 1}


# ---------------------------------------------------------------- bounds and restarts


def test_the_stream_table_is_bounded_and_forgets_the_least_recently_updated():
    receiver = service(max_streams=8)
    senders = [Codec(s, 1, signing_key=KEY, clock=Clock()) for s in range(1, 21)]
    for sender in senders:
        assert receiver.receive(sender.encode(PositionReport(sender.sysid, 1, 0, 1, 1, 0)), PEER)
    assert receiver.stream_count == 8
    streams = [tuple(s[:3]) for s in receiver.signing_state()["streams"]]
    assert streams == [(s, 1, 0) for s in range(13, 21)]


def test_a_forgotten_stream_still_refuses_packets_older_than_a_minute():
    clock = Clock()
    old = detector(clock=Clock(NOW_S - 120)).encode(NOTICE)
    receiver = service(clock=clock, max_streams=1)
    assert receiver.receive(old, PEER)[0].reason == "replayed"


def test_signing_state_carried_across_a_restart_keeps_refusing_replays():
    clock = Clock()
    sender = detector(clock=clock)
    first = sender.encode(NOTICE)
    before = service(clock=clock)
    assert before.receive(first, PEER)[0].signed
    state = before.signing_state()
    after = service(clock=clock)  # a restart: without the state the packet would be a new stream
    assert after.receive(first, ("127.0.0.1", 1))[0].signed
    restarted = service(clock=clock)
    restarted.restore_signing_state(state)
    assert restarted.receive(first, PEER)[0].reason == "replayed"
    clock.now_s += LEAD_MARGIN_S + 0.01  # a sender's packets pass once past the restart's margin
    assert restarted.receive(sender.encode(dataclasses.replace(NOTICE, seq=43)), PEER)[0].signed


def test_our_own_signing_timestamp_never_goes_back_across_a_restart():
    clock = Clock()
    before = service(clock=clock)
    for _ in range(1000):
        last = before.encode(RouteUpdate(9, 0, 5, 4, 2, 1000, 1))
    clock.now_s -= 30  # the restarted process reads a clock that is behind
    after = service(clock=clock)
    after.restore_signing_state(before.signing_state())
    stamp = int.from_bytes(after.encode(RouteUpdate(9, 0, 5, 4, 2, 1000, 1))[-12:-6], "little")
    assert stamp > int.from_bytes(last[-12:-6], "little")


@pytest.mark.parametrize("streams", [[["x", 1, 0, 5]], [[1, 2]], [[1, 1, 0, 5], [1, 2, 3, 4, 5]]])
def test_a_malformed_signing_state_raises_value_error_and_loads_nothing(streams):
    receiver = service()
    with pytest.raises(ValueError):
        receiver.restore_signing_state({"streams": streams})
    assert receiver.stream_count == 0


# ---------------------------------------------------------------- key files: the MAVProxy rule


def mavproxy_key(passphrase: str) -> bytes:
    """MAVProxy's own passphrase -> key (MAVProxy/modules/mavproxy_signing.py,
    SigningModule.passphrase_to_key: SHA-256 of the ASCII passphrase); without MAVProxy
    installed, the same computation written out."""
    try:
        from MAVProxy.modules.mavproxy_signing import SigningModule
    except Exception:  # noqa: BLE001 - MAVProxy (and wx, which it may want) is optional
        return hashlib.sha256(passphrase.encode("ascii")).digest()
    return SigningModule.passphrase_to_key(None, passphrase)


@pytest.mark.parametrize("passphrase", ["swarm secret", "a" * 31, "b" * 32, "0123456789abcdef" * 2,
                                        "c" * 33, "x" * 100])
def test_a_text_key_file_is_hashed_as_mavproxy_does_whatever_its_length(tmp_path, passphrase):
    path = tmp_path / "pass.txt"
    path.write_text(passphrase)
    assert load_signing_key(path) == mavproxy_key(passphrase)
    path.write_text(passphrase + "\n")  # one trailing newline is not part of the passphrase
    assert load_signing_key(path) == mavproxy_key(passphrase)


def test_mavproxy_itself_agrees_on_a_32_character_passphrase(tmp_path):
    module = pytest.importorskip("MAVProxy.modules.mavproxy_signing")
    path = tmp_path / "pass.txt"
    path.write_text("k" * 32)
    assert load_signing_key(path) == module.SigningModule.passphrase_to_key(None, "k" * 32)


@pytest.mark.parametrize("size", [31, 33, 16, 64])
def test_a_binary_key_file_that_is_not_32_bytes_is_refused_with_the_reason(tmp_path, size):
    path = tmp_path / "bad.key"
    path.write_bytes(bytes(range(200, 200 + size)) if size < 56 else bytes(size))
    with pytest.raises(ValueError, match=rf"{path}.*binary \({size} bytes.*not 32 bytes"):
        load_signing_key(path)


def test_a_32_byte_binary_key_with_one_unprintable_byte_is_raw(tmp_path):
    path = tmp_path / "raw.key"
    raw = b"A" * 31 + b"\x00"
    path.write_bytes(raw)
    assert load_signing_key(path) == raw


def test_the_kind_of_key_is_logged_but_never_the_key(tmp_path, caplog):
    caplog.set_level("INFO", logger="mavroute.link.codec")
    raw, text = tmp_path / "raw.key", tmp_path / "pass.txt"
    raw.write_bytes(bytes(range(32)))
    text.write_text("swarm secret\n")
    key = load_signing_key(raw)
    hashed = load_signing_key(text)
    log = caplog.text
    assert "32-byte raw key" in log and "passphrase of 12 characters" in log
    for secret in (key, hashed):
        assert secret.hex() not in log and repr(secret) not in log
    assert "swarm secret" not in log


# ---------------------------------------------------------------- far-future timestamps


def test_a_timestamp_too_far_ahead_is_refused_and_moves_nothing():
    receiver = service()
    ahead = detector(clock=Clock(NOW_S + 5 * 365 * 86400))  # a key holder 5 years ahead
    refused = receiver.receive(ahead.encode(NOTICE), PEER)
    assert refused[0].reason == "signature_future" and receiver.drops["signature_future"] == 1
    assert receiver.stream_count == 0
    # The correct-clock sender on the same stream is still heard ...
    assert receiver.receive(detector().encode(dataclasses.replace(NOTICE, seq=43)), PEER)[0].signed
    # ... and our own timestamp did not jump.
    stamp = int.from_bytes(receiver.encode(RouteUpdate(9, 0, 5, 4, 2, 1000, 1))[-12:-6], "little")
    assert stamp <= int((NOW_S - SIGNING_EPOCH_UNIX_S) * 100_000) + 2


def test_a_timestamp_within_the_future_bound_is_accepted_and_bounds_our_clock():
    receiver = service()
    assert receiver.receive(detector(clock=Clock(NOW_S + 59)).encode(NOTICE), PEER)[0].signed
    assert receiver.receive(detector(clock=Clock(NOW_S + 61)).encode(
        dataclasses.replace(NOTICE, seq=43)), ("127.0.0.1", 2))[0].reason == "signature_future"
    stamp = int.from_bytes(receiver.encode(RouteUpdate(9, 0, 5, 4, 2, 1000, 1))[-12:-6], "little")
    assert stamp <= int((NOW_S + 60 - SIGNING_EPOCH_UNIX_S) * 100_000)


def test_our_timestamp_saturates_at_2_48_minus_1_instead_of_wrapping(caplog):
    top = (1 << 48) - 1
    end_of_48_bits_s = SIGNING_EPOCH_UNIX_S + top / 100_000
    clock = Clock(end_of_48_bits_s - 0.00002)  # two ticks before the end
    sender = service(clock=clock)
    stamps = [int.from_bytes(sender.encode(RouteUpdate(9, 0, 5, 4, 2, 1000, 1))[-12:-6], "little")
              for _ in range(5)]
    assert stamps == sorted(stamps) and stamps[-1] == top and 0 not in stamps
    clock.now_s += 10  # the clock itself past the 48 bits
    assert int.from_bytes(sender.encode(RouteUpdate(9, 0, 5, 4, 2, 1000, 1))[-12:-6], "little") == top
    assert "2**48 - 1" in caplog.text


def test_a_far_future_saved_timestamp_is_lowered_to_the_bound_on_restore():
    clock = Clock()
    before = service(clock=clock)
    state = before.signing_state()
    far = int((NOW_S + 5 * 365 * 86400 - SIGNING_EPOCH_UNIX_S) * 100_000)
    state = {"timestamp": far, "streams": [[9, 1, 0, far]]}
    after = service(clock=clock)
    after.restore_signing_state(state)
    clock.now_s += 1
    assert after.receive(detector(clock=clock).encode(NOTICE), PEER)[0].signed  # not locked out
    stamp = int.from_bytes(after.encode(RouteUpdate(9, 0, 5, 4, 2, 1000, 1))[-12:-6], "little")
    assert stamp <= int((clock.now_s + 60 - SIGNING_EPOCH_UNIX_S) * 100_000)


# ---------------------------------------------------------------- restore: the restart floor


def test_after_a_restore_nothing_signed_before_the_restart_is_accepted():
    clock = Clock()
    sender = detector(clock=clock)
    old_stream = service(clock=clock)
    assert old_stream.receive(sender.encode(NOTICE), PEER)[0].signed
    state = old_stream.signing_state()  # the last save
    clock.now_s += 10
    captured = sender.encode(dataclasses.replace(NOTICE, seq=43))  # after the save, before a crash
    new_sender = detector(link_id=7, clock=clock)
    captured_new_stream = new_sender.encode(dataclasses.replace(NOTICE, seq=44))
    clock.now_s += 1  # the crash and the restart
    restarted = service(clock=clock)
    restarted.restore_signing_state(state)
    assert restarted.receive(captured, PEER)[0].reason == "replayed"
    assert restarted.receive(captured_new_stream, PEER)[0].reason == "replayed"
    # Genuine senders sign with their current clock, which is past the restart's margin.
    clock.now_s += LEAD_MARGIN_S + 0.001
    assert restarted.receive(sender.encode(dataclasses.replace(NOTICE, seq=45)), PEER)[0].signed
    assert restarted.receive(new_sender.encode(dataclasses.replace(NOTICE, seq=46)), PEER)[0].signed


def test_without_a_restore_a_new_stream_within_a_minute_is_still_accepted():
    clock = Clock()
    captured = detector(clock=Clock(NOW_S - 10)).encode(NOTICE)
    assert service(clock=clock).receive(captured, PEER)[0].signed


# ---------------------------------------------------------------- restore: every value checked


@pytest.mark.parametrize("state, field", [
    ({"timestamp": 1 << 64}, "timestamp"),
    ({"timestamp": -1}, "timestamp"),
    ({"timestamp": "5"}, "timestamp"),
    ({"streams": [[9, 1, 0, 1 << 64]]}, "timestamp"),
    ({"streams": [[9, 1, 0, 1 << 48]]}, "timestamp"),
    ({"streams": [[256, 1, 0, 5]]}, "sysid"),
    ({"streams": [[-1, 1, 0, 5]]}, "sysid"),
    ({"streams": [[9, 300, 0, 5]]}, "compid"),
    ({"streams": [[9, 1, 256, 5]]}, "link_id"),
    ({"streams": [[9, 1, 0, 5.5]]}, "timestamp"),
    ({"streams": [[9, True, 0, 5]]}, "compid"),
    ({"streams": {"9": 5}}, "streams"),
    ({"streams": [[9, 1, 0, 5]] * ((1 << 20) + 1)}, "streams"),
    ([], "not an object"),
])
def test_restore_validates_every_value_and_names_the_field_before_changing_anything(state, field):
    receiver = service()
    assert receiver.receive(detector().encode(NOTICE), PEER)[0].signed
    before = receiver.signing_state()
    with pytest.raises(ValueError, match=field):
        receiver.restore_signing_state(state)
    assert receiver.signing_state() == before


def test_a_2_64_timestamp_in_the_state_never_reaches_struct_pack():
    receiver = service()
    with pytest.raises(ValueError, match="timestamp"):
        receiver.restore_signing_state({"timestamp": 1 << 64, "streams": []})
    receiver.encode(RouteUpdate(9, 0, 5, 4, 2, 1000, 1))  # still encodes: no struct.error


def test_a_sender_ahead_is_taken_once_its_lead_is_saved_and_not_replayed_after_a_restart():
    """A sender 30 s ahead: with the restart time as the only floor, its packets captured
    before a crash passed for 30 s after the restart."""
    clock = Clock()
    ahead = detector(clock=Clock(NOW_S + 30))
    receiver = service(clock=clock)
    receiver.durable_signing_leads = True
    first = ahead.encode(NOTICE)
    assert receiver.receive(first, PEER)[0].reason == "signature_ahead"
    assert receiver.signing_lead_version == 1
    state = receiver.signing_state()  # the save the lead asks for
    receiver.signing_saved(state)
    assert receiver.receive(first, PEER)[0].signed  # the retry is taken
    captured = ahead.encode(dataclasses.replace(NOTICE, seq=43))
    assert receiver.receive(captured, PEER)[0].signed and receiver.signing_lead_version == 1
    clock.now_s += 2  # the crash and the restart; the saved state is the one above
    restarted = service(clock=clock)
    restarted.restore_signing_state(state)
    assert restarted.receive(captured, PEER)[0].reason == "replayed"
    ahead._clock.now_s += 2 + LEAD_SLACK_S + 0.01  # the genuine sender, 30 s ahead still, is
    clock.now_s += LEAD_SLACK_S  # refused for at most the slack of its saved lead
    assert restarted.receive(ahead.encode(dataclasses.replace(NOTICE, seq=44)), PEER)[0].signed


def test_without_a_state_directory_a_sender_ahead_is_taken_at_once():
    receiver = service()
    assert receiver.receive(detector(clock=Clock(NOW_S + 30)).encode(NOTICE), PEER)[0].signed


@pytest.mark.loopback
def test_serve_logs_which_kind_of_key_it_read(start_serve, tmp_path):
    """The key is read while the command line is parsed, before logging is set up, so the
    line saying which kind it was never reached the log."""
    key_file = tmp_path / "swarm.key"
    key_file.write_text("swarm secret\n")
    serve = start_serve(*LISTEN_ANY, "--signing-key", str(key_file), "--status", "0")
    serve.wait_listening()
    deadline = time.monotonic() + 10
    while not serve.find("a passphrase of 12 characters"):
        assert time.monotonic() < deadline, serve.text()
        time.sleep(0.05)
    assert serve.stop() == 0
    assert "swarm secret" not in serve.text()
