"""`mavroute log FILE.tlog`: a recording printed like mavlogdump.py, our dialect by name.

Tested on the real ArduPilot SITL log in ../shared/data/tlogs/ (against pymavlink's own
mavlogdump.py) and on a tlog recorded by a real `mavroute serve --tlog`.
"""

import json
import os
import shutil
import subprocess
import sys
from collections import Counter
from pathlib import Path

import pytest
from fakes import LISTEN_ANY, REAL_LOG, Serve, fly_until_routed, mavroute, needs_real_log, run, to

from mavroute import cli, logdump
from mavroute.client import send_flow, send_notice
from mavroute.link.codec import Codec
from mavroute.link.events import ACTION_ADD, STATE_ATTACKED, FlowRequest
from mavroute.link.tlog import TlogWriter



def dump(capsys, *argv):
    """Run `mavroute log` in-process; return (exit code, stdout lines, stderr lines)."""
    code = cli.main(["log", *map(str, argv)])
    captured = capsys.readouterr()
    return code, captured.out.splitlines(), captured.err.splitlines()


def json_lines(lines):
    return [json.loads(line) for line in lines]


# --- the real ArduPilot log ----------------------------------------------------------------

@needs_real_log
def test_real_ardupilot_log_prints_every_message_by_name(capsys):
    code, out, _ = dump(capsys, REAL_LOG)
    assert code == 0
    types = Counter(line.split(": ", 1)[1].split(" ", 1)[0] for line in out)
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE", "SYS_STATUS"} <= set(types)
    assert not [t for t in types if t.startswith("UNKNOWN_")]
    assert sum(types.values()) > 15_000


@needs_real_log
def test_real_log_positions_match_pymavlinks_mavlogdump(capsys, tmp_path):
    """Every GLOBAL_POSITION_INT that mavlogdump.py decodes, we decode the same."""
    mavlogdump = shutil.which("mavlogdump.py", path=os.path.dirname(sys.executable))
    if mavlogdump is None:
        pytest.skip("pymavlink's mavlogdump.py is not installed beside this Python")
    theirs = subprocess.run(
        [sys.executable, mavlogdump, "--format", "json", "--types", "GLOBAL_POSITION_INT",
         str(REAL_LOG)], capture_output=True, text=True, timeout=120, check=True)
    code, out, _ = dump(capsys, REAL_LOG, "--types", "global_position_int", "--json")
    assert code == 0
    ours = json_lines(out)
    reference = json_lines(theirs.stdout.splitlines())
    assert {m["meta"]["type"] for m in ours} == {"GLOBAL_POSITION_INT"}
    key = lambda m: (round(m["meta"]["timestamp"], 6), tuple(sorted(m["data"].items())))  # noqa: E731
    assert len(reference) > 100 and {key(m) for m in reference} <= {key(m) for m in ours}


@needs_real_log
def test_real_log_damage_is_reported_not_fatal(capsys):
    code, out, err = dump(capsys, REAL_LOG, "--types", "HEARTBEAT")
    assert code == 0 and len(out) > 300  # the log has torn writes (README of its directory)
    assert any("stray bytes skipped" in line for line in err)
    assert all(line.startswith("mavroute log: warning: ") for line in err)


# --- a recording of a real mavroute serve ------------------------------------------------

@pytest.fixture(scope="module")
def served_tlog(tmp_path_factory):
    """A tlog from `mavroute serve --tlog`: fixes, a route, a flow, an attack and its ACK."""
    tmp_path = tmp_path_factory.mktemp("served")
    tlog = tmp_path / "serve.tlog"
    with Serve(*LISTEN_ANY, "--status", "0", "--node-timeout", "60", "--flow", "1:5",
               "--tlog", str(tlog)) as serve:
        serve.wait_listening()

        async def body():
            uavs = await fly_until_routed(serve.address)
            try:
                await send_flow(to(serve.address), 7, 4, ACTION_ADD)
                result = await send_notice(to(serve.address), 3, STATE_ATTACKED, seq=4321)
                assert result.result == "ACCEPTED"
            finally:
                for uav in uavs:
                    uav.close()

        run(body())
        assert serve.stop() == 0
    return tlog


@pytest.mark.loopback
def test_served_tlog_decodes_our_dialect_by_name(capsys, served_tlog):
    code, out, err = dump(capsys, served_tlog, "--json")
    assert code == 0 and err == []
    messages = json_lines(out)
    by_type = Counter(m["meta"]["type"] for m in messages)
    assert {"GLOBAL_POSITION_INT", "QUEUE_STATUS", "ROUTE_NEXT_HOP", "ROUTE_FLOW",
            "ROUTE_ATTACK_NOTICE", "ROUTE_ATTACK_ACK"} <= set(by_type)
    assert not [t for t in by_type if t.startswith("UNKNOWN_")]
    notice = next(m["data"] for m in messages if m["meta"]["type"] == "ROUTE_ATTACK_NOTICE")
    assert (notice["seq"], notice["attacked_system"], notice["state"]) == (4321, 3, 1)
    ack = next(m["data"] for m in messages if m["meta"]["type"] == "ROUTE_ATTACK_ACK")
    assert ack == {"seq": 4321, "attacked_system": 3, "result": 0}
    hop = next(m for m in messages if m["meta"]["type"] == "ROUTE_NEXT_HOP")
    assert set(hop["data"]) == {"time_usec", "route_version", "est_delay_us", "target_system",
                                "target_component", "destination", "next_hop", "hops_to_go",
                                "flags", "next_hop_weight", "next_hop_2", "next_hop_2_weight",
                                "next_hop_3", "next_hop_3_weight"}  # the multipath extension
    assert isinstance(hop["meta"]["timestamp"], float)


@pytest.mark.loopback
def test_types_filters_by_name_in_any_case(capsys, served_tlog):
    code, out, _ = dump(capsys, served_tlog, "--types", "route_next_hop,Route_Attack_Ack")
    assert code == 0 and out
    names = {line.split(": ", 1)[1].split(" ", 1)[0] for line in out}
    assert names == {"ROUTE_NEXT_HOP", "ROUTE_ATTACK_ACK"}
    acks = [line for line in out if "ROUTE_ATTACK_ACK" in line]
    assert acks and all(ack.endswith("ROUTE_ATTACK_ACK {seq : 4321, attacked_system : 3, "
                                     "result : 0}") for ack in acks)


@pytest.mark.loopback
def test_text_lines_look_like_mavlogdump(capsys, served_tlog):
    code, out, _ = dump(capsys, served_tlog, "--types", "ROUTE_FLOW")
    assert code == 0 and len(out) >= 1
    stamp, message = out[0].split(": ", 1)
    assert len(stamp) == len("2026-12-15 13:02:11.25") and stamp[10] == " " and stamp[19] == "."
    assert message == "ROUTE_FLOW {source : 7, destination : 4, action : 1}"


@pytest.mark.loopback
def test_console_script_prints_the_served_tlog(served_tlog):
    async def body():
        return await mavroute("log", str(served_tlog), "--types", "ROUTE_ATTACK_NOTICE",
                              "--json")

    code, out, err = run(body())
    assert code == 0, err
    (line,) = out.splitlines()
    assert json.loads(line)["data"]["attacked_system"] == 3


# --- bad input ---------------------------------------------------------------------------

@pytest.mark.loopback
def test_unknown_type_is_a_usage_error_listing_ours(capsys, served_tlog):
    code, out, err = dump(capsys, served_tlog, "--types", "ROUTE_NEXT_HOPS,HEARTBEAT")
    assert code == 2 and out == [] and len(err) == 1
    assert err[0].startswith("mavroute log: error: --types: unknown message name(s) ROUTE_NEXT_HOPS")
    assert "did you mean" in err[0] and "ROUTE_ATTACK_NOTICE" in err[0]


def test_missing_and_non_tlog_files_exit_2_with_one_line(capsys, tmp_path):
    text = tmp_path / "notes.tlog"
    text.write_text("this is not a telemetry log\n")
    for path, reason in ((tmp_path / "missing.tlog", "No such file"), (text, "is not a tlog"),
                         (tmp_path, "cannot read")):
        code, out, err = dump(capsys, path)
        assert code == 2 and out == [] and len(err) == 1, (path, err)
        assert err[0].startswith("mavroute log: error: ") and reason in err[0]
        assert str(path.name) in err[0]


def test_an_empty_log_warns(capsys, tmp_path):
    empty = tmp_path / "empty.tlog"
    empty.write_bytes(b"")
    code, out, err = dump(capsys, empty)
    assert code == 0 and out == []
    assert err == [f"mavroute log: warning: {empty} holds no records"]


def test_damaged_records_are_skipped_and_counted(capsys, tmp_path):
    codec = Codec(9, 1)
    path = tmp_path / "damaged.tlog"
    with TlogWriter(path) as log:
        for k in range(3):
            packet = bytearray(codec.encode(FlowRequest(9, 1, 1, 2 + k, 1)))
            if k == 1:
                packet[-3] ^= 0xFF  # the payload of the second one, so its CRC fails
            log.write(bytes(packet), time_usec=1_700_000_000_000_000 + k)
    with open(path, "ab") as f:
        f.write(bytes(8) + b"\xfd\x03")  # a record cut short at the end
    code, out, err = dump(capsys, path, "--json")
    assert code == 0
    assert [m["data"]["destination"] for m in json_lines(out)] == [2, 4]
    assert "mavroute log: warning: 1 packet(s) skipped: invalid MAVLink CRC" in err
    assert "mavroute log: warning: the last record is cut short (skipped)" in err


def test_a_message_no_dialect_knows_prints_as_unknown(tmp_path):
    path = tmp_path / "unknown.tlog"
    with TlogWriter(path) as log:  # msgid 61600: defined nowhere
        log.write(bytes.fromhex("fd0300000005f1a0f0000102030000"), time_usec=1_000_000)
    (entry,) = logdump.LogDump(path)
    assert entry.type == "UNKNOWN_61600"
    assert logdump.to_json(entry)["data"]["data"][:2] == [0xFD, 0x03]
    assert json.loads(logdump.format_json_line(entry))["meta"] == {"type": "UNKNOWN_61600",
                                                                    "timestamp": 1.0}


def test_parse_types_needs_a_name():
    with pytest.raises(ValueError, match="at least one"):
        logdump.parse_types(" , ")


# --- the recipe for pymavlink's own mavlogdump.py (README) -------------------------------

def _pymavlink_with_a_private_dialects_dir(root: Path) -> Path:
    """A pymavlink whose dialects/v20 directory is ours to write: every real file linked,
    the generator copied (mavgen writes next to its own real path). Returns dialects/v20."""
    import pymavlink

    real = Path(pymavlink.__file__).parent
    package = root / "pymavlink"
    package.mkdir()
    for entry in real.iterdir():
        if entry.name not in ("dialects", "generator", "__pycache__"):
            (package / entry.name).symlink_to(entry)
    shutil.copytree(real / "generator", package / "generator",
                    ignore=shutil.ignore_patterns("__pycache__"))
    v20 = package / "dialects" / "v20"
    v20.mkdir(parents=True)
    (package / "dialects" / "__init__.py").symlink_to(real / "dialects" / "__init__.py")
    for entry in (real / "dialects" / "v20").iterdir():
        if entry.name != "__pycache__":
            (v20 / entry.name).symlink_to(entry)
    return v20


@pytest.mark.loopback
@pytest.mark.slow
def test_mavlogdump_recipe_decodes_our_dialect(tmp_path, served_tlog):
    """README: copy mavroute.xml into pymavlink's dialects/v20, run mavlogdump.py --dialect."""
    mavlogdump = shutil.which("mavlogdump.py", path=os.path.dirname(sys.executable))
    if mavlogdump is None:
        pytest.skip("pymavlink's mavlogdump.py is not installed beside this Python")
    v20 = _pymavlink_with_a_private_dialects_dir(tmp_path)
    env = {**os.environ, "PYTHONPATH": str(tmp_path)}
    where = subprocess.run([sys.executable, "-c", "import os, pymavlink.dialects.v20 as d; "
                            "print(os.path.dirname(d.__file__))"], env=env,
                           capture_output=True, text=True, check=True).stdout.strip()
    assert Path(where) == v20  # the recipe's "pymavlink's dialects directory"
    xml = Path(logdump.__file__).parent / "link" / "mavroute.xml"
    shutil.copy(xml, v20 / "mavroute.xml")

    def mavlogdump_types(*args):
        out = subprocess.run([sys.executable, mavlogdump, *args, str(served_tlog)], env=env,
                             capture_output=True, text=True, timeout=120, check=True).stdout
        return Counter(line.split(": ", 1)[1].split(" ", 1)[0] for line in out.splitlines())

    assert set(mavlogdump_types("--dialect", "mavroute", "--types", "ROUTE_NEXT_HOP")) == \
        {"ROUTE_NEXT_HOP"}
    assert (v20 / "mavroute.py").exists()  # generated by the first run
    # The variant that also knows ArduPilot's messages: one XML including both.
    (v20 / "mavroute_ardupilotmega.xml").write_text(
        '<?xml version="1.0"?>\n<mavlink>\n  <include>ardupilotmega.xml</include>\n'
        '  <include>mavroute.xml</include>\n  <messages/>\n</mavlink>\n')
    both = mavlogdump_types("--dialect", "mavroute_ardupilotmega")
    ours = Counter(entry.type for entry in logdump.LogDump(served_tlog))
    assert both == ours and "ROUTE_ATTACK_ACK" in both
    # Without --dialect, mavlogdump.py (ardupilotmega) cannot name them: why the recipe exists.
    assert "UNKNOWN_61500" in mavlogdump_types()


@needs_real_log
def test_every_crc_valid_message_of_the_real_log_is_printed():
    """An independent scan: every MAVLink 2 frame in the file whose checksum matches is a
    message ``mavroute log`` prints. One, written where a torn record's tail was and followed
    by stray bytes, was lost."""
    from pymavlink.dialects.v20 import ardupilotmega
    from pymavlink.generator.mavcrc import x25crc

    from mavroute.link import dialect

    extras = {m: c.crc_extra for d in (ardupilotmega, dialect) for m, c in d.mavlink_map.items()}
    data = REAL_LOG.read_bytes()
    valid = 0
    for i in range(len(data) - 12):
        if data[i] != 0xFD:
            continue
        n, msgid = data[i + 1], int.from_bytes(data[i + 7:i + 10], "little")
        if msgid not in extras or i + 12 + n > len(data):
            continue
        crc = x25crc(data[i + 1:i + 10 + n])
        crc.accumulate(bytes((extras[msgid],)))
        valid += crc.crc == int.from_bytes(data[i + 10 + n:i + 12 + n], "little")
    dump = logdump.LogDump(REAL_LOG)
    assert sum(1 for _ in dump) == valid
