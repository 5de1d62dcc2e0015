"""tlog read/write: round trip, truncation, stray bytes, non-tlogs, pymavlink compatibility."""

from __future__ import annotations

import importlib.util
import json
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest

from mavroute.link import dialect
from mavroute.link.codec import Codec
from mavroute.link.events import AttackNotice, FlowRequest, PositionReport, QueueReport, RouteUpdate
from mavroute.link.tlog import TlogFormatError, TlogRecord, TlogWriter, read_tlog

from fakes import REAL_LOG, needs_real_log

REPO = Path(__file__).resolve().parent.parent
T0_US = 1_760_000_000_000_000
POS = PositionReport(3, 1, 1000, 473977420, 85455940, 488000, 12000, 1, 2, 3, 9000)


def packets() -> list[bytes]:
    """A mix: MAVLink 2 unsigned, MAVLink 2 signed, MAVLink 1."""
    uav = Codec(3, 1)
    signed = Codec(245, 191, signing_key=bytes(32))
    v1 = dialect.MAVLink_heartbeat_message(2, 3, 0, 0, 4, 3).pack(dialect.MAVLink(None, 3, 1), force_mavlink1=True)
    return [
        uav.encode(POS),
        signed.encode(RouteUpdate(3, 0, 9, 4, 2, 1000, 1)),
        v1,
        uav.encode(QueueReport(3, 1, 5, 512)),
    ]


def write_log(path: Path, items: list[bytes], step_us: int = 1000) -> list[TlogRecord]:
    with TlogWriter(path) as log:
        for k, packet in enumerate(items):
            log.write(packet, T0_US + k * step_us)
    return [TlogRecord(T0_US + k * step_us, p) for k, p in enumerate(items)]


def test_written_records_read_back_exactly(tmp_path):
    path = tmp_path / "mix.tlog"
    expected = write_log(path, packets())
    reader = read_tlog(path)
    assert list(reader) == expected
    assert (reader.records, reader.truncated, reader.skipped_bytes, reader.resyncs) == (4, 0, 0, 0)
    assert path.stat().st_size == sum(8 + len(p) for p in packets())


def test_each_record_is_flushed_when_written(tmp_path):
    path = tmp_path / "live.tlog"
    with TlogWriter(path) as log:
        log.write(packets()[0], T0_US)
        assert [r.packet for r in read_tlog(path)] == [packets()[0]]


def test_append_mode_keeps_earlier_records(tmp_path):
    path = tmp_path / "append.tlog"
    write_log(path, packets()[:1])
    with TlogWriter(path, append=True) as log:
        log.write(packets()[1], T0_US + 5)
    assert [r.time_usec for r in read_tlog(path)] == [T0_US, T0_US + 5]


def test_writer_refuses_what_is_not_one_packet(tmp_path):
    with TlogWriter(tmp_path / "x.tlog") as log:
        with pytest.raises(ValueError, match="not one MAVLink packet"):
            log.write(b"hello", T0_US)
        with pytest.raises(ValueError, match="not one MAVLink packet"):
            log.write(b"", T0_US)
        with pytest.raises(ValueError, match="not one MAVLink packet"):
            log.write(packets()[0] + packets()[0], T0_US)
        with pytest.raises(ValueError, match="time_usec"):
            log.write(packets()[0], -1)
    with pytest.raises(ValueError, match="closed"):
        log.write(packets()[0], T0_US)
    assert (tmp_path / "x.tlog").stat().st_size == 0


@pytest.mark.parametrize("cut", [1, 4, 8, 9, 20], ids=lambda c: f"cut{c}")
def test_truncated_last_record_is_counted_never_raised(tmp_path, cut):
    path = tmp_path / "cut.tlog"
    expected = write_log(path, packets())
    data = path.read_bytes()
    last_len = 8 + len(packets()[-1])
    path.write_bytes(data[: len(data) - last_len + cut])
    reader = read_tlog(path)
    assert list(reader) == expected[:-1]
    assert reader.truncated == 1


def test_file_cut_inside_its_first_record_is_truncated_not_a_format_error(tmp_path):
    path = tmp_path / "first.tlog"
    write_log(path, packets()[:1])
    path.write_bytes(path.read_bytes()[:20])
    reader = read_tlog(path)
    assert list(reader) == [] and reader.truncated == 1


def test_stray_bytes_between_records_are_skipped_and_counted(tmp_path):
    path = tmp_path / "stray.tlog"
    expected = write_log(path, packets())
    data = path.read_bytes()
    cut = 8 + len(packets()[0])
    path.write_bytes(data[:cut] + data[:4] + data[cut:])  # a torn 4-byte write, as in real logs
    reader = read_tlog(path)
    assert list(reader) == expected
    assert (reader.skipped_bytes, reader.resyncs) == (4, 1)
    assert reader.dropped == {"truncated": 0, "tlog_garbage": 4}


def test_record_cut_short_by_the_next_one_is_yielded_cut_and_the_rest_survive(tmp_path):
    path = tmp_path / "torn.tlog"
    expected = write_log(path, packets())
    data = bytearray(path.read_bytes())
    second = 8 + len(packets()[0])
    data[second + 8 + 1] += 5  # the second packet's length byte now claims 5 bytes too many
    path.write_bytes(bytes(data))
    reader = read_tlog(path)
    records = list(reader)
    assert records[0] == expected[0] and records[2:] == expected[2:]
    assert records[1].packet[1] == packets()[1][1] + 5 and len(records[1].packet) == len(packets()[1])
    assert (reader.cut_records, reader.resyncs, reader.truncated) == (1, 0, 0)


def test_empty_file_has_no_records(tmp_path):
    path = tmp_path / "empty.tlog"
    path.write_bytes(b"")
    reader = read_tlog(path)
    assert list(reader) == [] and reader.truncated == 0


@pytest.mark.parametrize(
    "content",
    [
        b"this is a text file, not a telemetry log\n",
        json.dumps({"nodes": [{"id": 1, "x": 0, "y": 0, "z": 0}]}).encode(),
        b"{}",
        bytes(range(256)),
    ],
    ids=["text", "json", "tiny-json", "binary"],
)
def test_a_file_that_is_not_a_tlog_is_a_format_error_naming_it(tmp_path, content):
    path = tmp_path / "scenario.json"
    path.write_bytes(content)
    with pytest.raises(TlogFormatError, match=f"{path} is not a tlog"):
        list(read_tlog(path))


def test_missing_file_raises_oserror_naming_it(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.tlog"):
        list(read_tlog(tmp_path / "nope.tlog"))


def test_writer_refuses_a_packet_with_unknown_incompat_flags(tmp_path):
    # The reader would drop such a record as no frame: the writer must not write it.
    packet = bytearray(packets()[0])
    packet[2] |= 0x02
    with TlogWriter(tmp_path / "x.tlog") as log:
        with pytest.raises(ValueError, match="no packet"):
            log.write(bytes(packet), T0_US)
    assert (tmp_path / "x.tlog").stat().st_size == 0


def test_large_log_streams_across_read_chunks(tmp_path):
    path = tmp_path / "big.tlog"
    uav = Codec(3, 1)
    items = [uav.encode(PositionReport(3, 1, k, 473977420, 85455940, 488000)) for k in range(40_000)]
    write_log(path, items, step_us=1)
    assert path.stat().st_size > 1 << 20
    reader = read_tlog(path)
    assert sum(1 for _ in reader) == 40_000 and reader.truncated == 0


# ---------------------------------------------------------------- pymavlink compatibility


@pytest.fixture(scope="module")
def interop_dialect(tmp_path_factory):
    """Directory and name of a mavgen module generated from our XML, for mavutil's loader."""
    spec = importlib.util.spec_from_file_location("mavroute_gen_dialect", REPO / "tools" / "gen_dialect.py")
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    directory = tmp_path_factory.mktemp("tlog-dialect")
    gen.generate(REPO / "mavroute" / "link" / "mavroute.xml", directory / "mavroute_tlogtest.py")
    return directory, "mavroute_tlogtest"


def _our_log(path: Path) -> None:
    uav, svc = Codec(3, 1), Codec(245, 191)
    write_log(
        path,
        [
            uav.encode(POS),
            svc.encode(RouteUpdate(3, 0, 9, 4, 2, 12_345, 7)),
            uav.encode(AttackNotice(3, 1, 5, 42, 7, 1)),
            uav.encode(FlowRequest(3, 1, 1, 9, 1)),
            uav.encode(QueueReport(3, 1, 6, 512)),
        ],
    )


def test_mavutil_reads_back_what_we_write(tmp_path, interop_dialect, monkeypatch):
    import pymavlink.dialects.v20 as v20
    from pymavlink import mavutil

    directory, name = interop_dialect
    monkeypatch.setenv("MAVLINK20", "1")
    monkeypatch.setattr(v20, "__path__", [*v20.__path__, str(directory)])
    monkeypatch.setattr(mavutil, "mavlink", mavutil.mavlink)
    monkeypatch.setattr(mavutil, "current_dialect", mavutil.current_dialect)
    path = tmp_path / "ours.tlog"
    _our_log(path)
    log = mavutil.mavlink_connection(str(path), dialect=name)
    try:
        messages = []
        while (message := log.recv_msg()) is not None:
            messages.append(message)
    finally:
        log.close()
        sys.modules.pop(f"pymavlink.dialects.v20.{name}", None)
    assert [m.get_type() for m in messages] == [
        "GLOBAL_POSITION_INT", "ROUTE_NEXT_HOP", "ROUTE_ATTACK_NOTICE", "ROUTE_FLOW", "QUEUE_STATUS",
    ]  # fmt: skip
    assert messages[0].lat == POS.lat_e7 and messages[1].next_hop == 4 and messages[4].packet_bytes == 512
    assert [round(m._timestamp * 1e6) for m in messages] == [T0_US + k * 1000 for k in range(5)]


def test_mavlogdump_prints_our_messages(tmp_path, interop_dialect):
    directory, name = interop_dialect
    path = tmp_path / "ours.tlog"
    _our_log(path)
    mavlogdump = Path(importlib.util.find_spec("pymavlink").origin).parent / "tools" / "mavlogdump.py"
    runner = (
        "import runpy, sys\n"
        "import pymavlink.dialects.v20 as v20\n"
        f"v20.__path__.append({str(directory)!r})\n"
        f"sys.argv = ['mavlogdump.py', '--dialect', {name!r}, {str(path)!r}]\n"
        f"runpy.run_path({str(mavlogdump)!r}, run_name='__main__')\n"
    )
    env = {k: v for k, v in os.environ.items() if k != "MAVLINK_DIALECT"} | {"MAVLINK20": "1"}
    done = subprocess.run([sys.executable, "-c", runner], capture_output=True, text=True, env=env, timeout=60)
    assert done.returncode == 0, done.stderr
    for text in (
        "GLOBAL_POSITION_INT {time_boot_ms : 1000, lat : 473977420",
        "ROUTE_NEXT_HOP {time_usec : 0, route_version : 7, est_delay_us : 12345, target_system : 3",
        "ROUTE_ATTACK_NOTICE {time_usec : 5, seq : 42, attacked_system : 7, state : 1}",
        "ROUTE_FLOW {source : 1, destination : 9, action : 1}",
        "QUEUE_STATUS {queued_packets : 6, packet_bytes : 512, queued_work_us : 0}",
    ):
        assert text in done.stdout


# ---------------------------------------------------------------- the real SITL log


@needs_real_log
def test_real_sitl_log_reads_with_positions_from_all_five_vehicles():
    reader = read_tlog(REAL_LOG)
    codec = Codec(245, 191)
    fixes: Counter[int] = Counter()
    for record in reader:
        for event in codec.receive(record.packet, ("tlog", 0)):
            if isinstance(event, PositionReport):
                fixes[event.sysid] += 1
    assert reader.truncated == 0
    assert 16_000 < reader.records < 18_000  # "about 17,000 messages"
    assert reader.resyncs > 0 and reader.cut_records > 0  # torn writes: counted, not fatal
    assert sorted(fixes) == [1, 2, 3, 4, 5]
    assert codec.decoded["GLOBAL_POSITION_INT"] == sum(fixes.values()) >= 300
    assert codec.drops["unknown_message"] > 10_000  # ArduPilot's many other messages



@pytest.mark.parametrize("short_by", [0, 2], ids=["to the file's end", "to 2 bytes before it"])
def test_a_corrupt_length_that_swallows_the_last_record_is_cut_at_it(tmp_path, short_by):
    """Found by fuzzing: a middle record's length byte claims the bytes up to the end of the
    file (or nearly: what is left looks like a cut record); the last record is still read."""
    sender = Codec(3, 1)
    first, middle, last = (sender.encode(QueueReport(3, 1, k, 512)) for k in range(3))
    path = tmp_path / "swallow.tlog"
    write_log(path, [first, middle, last])
    blob = bytearray(path.read_bytes())
    middle_at = 8 + len(first) + 8
    claimed = len(middle) + 8 + len(last) - short_by  # the packet length it now says
    blob[middle_at + 1] = claimed - 12  # MAVLink 2: header 10 + payload + CRC 2
    path.write_bytes(bytes(blob))
    reader = read_tlog(path)
    records = [r.packet for r in reader]
    assert records[0] == first and records[2] == last and len(records) == 3
    assert reader.cut_records == 1 and reader.truncated == 0


# ---------------------------------------------------------------- clock jumps, damaged starts


def mixed_log(path: Path, times_us: list[int]) -> list[TlogRecord]:
    sender = Codec(3, 1)
    items = [sender.encode(QueueReport(3, 1, k % 100, 512)) for k in range(len(times_us))]
    with TlogWriter(path) as log:
        for packet, t in zip(items, times_us):
            log.write(packet, t)
    return [TlogRecord(t, p) for t, p in zip(times_us, items)]


EPOCH_1970_US = 1_000_000  # a vehicle without a GPS date logs from 1970
T_2023_US = 1_690_000_000_000_000


@pytest.mark.parametrize("first, second", [(EPOCH_1970_US, T_2023_US), (T_2023_US, EPOCH_1970_US)],
                         ids=["1970 then 2023", "2023 then 1970"])
def test_a_clock_jump_of_years_in_either_direction_is_read_through(tmp_path, first, second):
    path = tmp_path / "jump.tlog"
    times = [first + k * 100_000 for k in range(200)] + [second + k * 100_000 for k in range(300)]
    written = mixed_log(path, times)
    reader = read_tlog(path)
    assert list(reader) == written  # pymavlink reads all 500 too
    assert reader.truncated == 0 and reader.skipped_bytes == 0


def test_a_clock_jump_after_stray_bytes_is_read_through(tmp_path):
    path = tmp_path / "jump.tlog"
    times = [EPOCH_1970_US + k for k in range(50)] + [T_2023_US + k for k in range(50)]
    written = mixed_log(path, times)
    blob = path.read_bytes()
    cut = sum(8 + len(r.packet) for r in written[:50])
    path.write_bytes(blob[:cut] + b"\x55" * 9 + blob[cut:])
    reader = read_tlog(path)
    assert list(reader) == written and reader.skipped_bytes == 9 and reader.truncated == 0


def test_a_single_far_timestamp_between_good_ones_is_not_a_jump(tmp_path):
    """One corrupt timestamp (a flipped top byte) is not followed by records near it: the
    reader keeps the old time base, as before."""
    path = tmp_path / "flip.tlog"
    times = [T_2023_US + k * 1000 for k in range(20)]
    written = mixed_log(path, times)
    blob = bytearray(path.read_bytes())
    at = sum(8 + len(r.packet) for r in written[:10])
    blob[at + 1] ^= 0x40  # record 10's timestamp now years away
    path.write_bytes(bytes(blob))
    reader = read_tlog(path)
    got = list(reader)
    assert [r.time_usec for r in got] == times[:10] + times[11:]
    assert reader.truncated == 0 and reader.resyncs == 1


@pytest.mark.parametrize("damage", ["cut 3 bytes", "37 garbage bytes"])
def test_a_damaged_first_record_is_skipped_and_the_rest_read(tmp_path, damage):
    path = tmp_path / "damaged.tlog"
    written = mixed_log(path, [T_2023_US + k * 1000 for k in range(50)])
    blob = path.read_bytes()
    if damage == "cut 3 bytes":
        path.write_bytes(blob[3:])
        expected, skipped = written[1:], 8 + len(written[0].packet) - 3
    else:
        path.write_bytes(bytes((k * 37 + 11) % 256 for k in range(37)) + blob)
        expected, skipped = written, 37
    reader = read_tlog(path)
    assert list(reader) == expected
    assert reader.skipped_bytes == skipped and reader.truncated == 0


def test_a_file_with_no_whole_record_is_still_not_a_tlog(tmp_path):
    path = tmp_path / "noise.bin"
    path.write_bytes(bytes((k * 7919 + 13) % 251 for k in range(100_000)))
    with pytest.raises(TlogFormatError, match="is not a tlog"):
        list(read_tlog(path))


def test_replay_reads_a_damaged_start_and_refuses_noise_with_exit_2(tmp_path):
    damaged, noise = tmp_path / "damaged.tlog", tmp_path / "noise.tlog"
    written = mixed_log(damaged, [T_2023_US + k * 1000 for k in range(40)])
    damaged.write_bytes(damaged.read_bytes()[3:])
    noise.write_bytes(bytes((k * 7919 + 13) % 251 for k in range(5000)))
    ok = subprocess.run([sys.executable, "-m", "mavroute.cli", "replay", "--fast", "--json", "-q",
                         str(damaged)],
                        capture_output=True, text=True, timeout=120)
    assert ok.returncode == 0, ok.stderr
    summary = json.loads(ok.stdout)
    assert (summary["messages"], summary["decoded"]) == (39, 39)  # all but the cut first record
    assert summary["dropped"] == {"tlog_garbage_bytes": 8 + len(written[0].packet) - 3}
    bad = subprocess.run([sys.executable, "-m", "mavroute.cli", "replay", str(noise)],
                         capture_output=True, text=True, timeout=120)
    assert bad.returncode == 2 and "is not a tlog" in bad.stderr
    assert len(written) == 40


def record_bytes(time_usec: int, packet: bytes) -> bytes:
    return time_usec.to_bytes(8, "big") + packet


def test_a_record_alone_between_damage_and_a_clock_jump_is_kept(tmp_path):
    """Resynchronising after damage needed a record followed by a record within three days,
    so the one record between the damage and a jump of more than three days was lost."""
    uav = Codec(3, 1)
    days_us = 4 * 24 * 3600 * 1_000_000
    before = [record_bytes(T0_US + k * 1000, uav.encode(POS)) for k in range(3)]
    alone = TlogRecord(T0_US + 5000, uav.encode(QueueReport(3, 1, 5, 512)))
    after = [TlogRecord(T0_US + days_us + k * 1000, uav.encode(POS)) for k in range(3)]
    path = tmp_path / "jump.tlog"
    path.write_bytes(b"".join(before) + b"\x01\x02\x03\x04\x05"
                     + b"".join(record_bytes(r.time_usec, r.packet) for r in [alone, *after]))
    reader = read_tlog(path)
    records = list(reader)
    assert records[3:] == [alone, *after]
    assert (reader.records, reader.skipped_bytes) == (7, 5)


def test_a_crc_valid_record_inside_a_torn_one_is_read_when_garbage_follows_it(tmp_path):
    """A torn write: the next record overwrote the tail of the one before and was itself
    followed by a few stray bytes. Without a following record it was not taken as one, and
    ``mavroute log`` lost a CRC-valid message (one in the real ArduPilot log). With the
    dialect's CRC extras given, a CRC-valid frame is a record wherever it sits."""
    from mavroute.link._messages import CRC_EXTRAS

    uav = Codec(3, 1)
    torn = uav.encode(POS)
    inner = TlogRecord(T0_US + 2000, uav.encode(QueueReport(3, 1, 7, 512)))
    tail = [TlogRecord(T0_US + 3000 + k * 1000, uav.encode(POS)) for k in range(3)]
    head = record_bytes(T0_US, uav.encode(POS))
    data = (head + record_bytes(T0_US + 1000, torn)[:8 + len(torn) - 6]
            + record_bytes(inner.time_usec, inner.packet) + b"\xaa\xbb\xcc\xdd\xee"
            + b"".join(record_bytes(r.time_usec, r.packet) for r in tail))
    path = tmp_path / "torn.tlog"
    path.write_bytes(data)
    assert inner not in list(read_tlog(path))  # nothing to check it by: not a record
    records = list(read_tlog(path, crc_extras=CRC_EXTRAS))
    assert inner in records and records[-3:] == tail
