"""The mavroute dialect: XML == DESIGN.md table, committed module == mavgen(XML), CRC extras."""

from __future__ import annotations

import importlib.util
import re
import shutil
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from mavroute.link import dialect, events

REPO = Path(__file__).resolve().parent.parent
XML = REPO / "mavroute" / "link" / "mavroute.xml"
MODULE = REPO / "mavroute" / "link" / "dialect.py"
DESIGN = REPO.parent / "shared" / "DESIGN.md"

# The contract, transcribed from shared/DESIGN.md: (id, name, [(type, field), ...]).
TABLE = [
    (61500, "ROUTE_NEXT_HOP", [
        ("uint64_t", "time_usec"), ("uint32_t", "route_version"), ("uint32_t", "est_delay_us"),
        ("uint8_t", "target_system"), ("uint8_t", "target_component"), ("uint8_t", "destination"),
        ("uint8_t", "next_hop"), ("uint8_t", "hops_to_go"), ("uint8_t", "flags"),
    ]),
    (61501, "ROUTE_ATTACK_NOTICE", [
        ("uint64_t", "time_usec"), ("uint16_t", "seq"), ("uint8_t", "attacked_system"), ("uint8_t", "state"),
    ]),
    (61502, "ROUTE_ATTACK_ACK", [("uint16_t", "seq"), ("uint8_t", "attacked_system"), ("uint8_t", "result")]),
    (61503, "ROUTE_FLOW", [("uint8_t", "source"), ("uint8_t", "destination"), ("uint8_t", "action")]),
    (61504, "QUEUE_STATUS", [("uint16_t", "queued_packets"), ("uint16_t", "packet_bytes")]),
    (61505, "ROUTE_HOP_REPORT", [
        ("uint64_t", "time_usec"), ("uint32_t", "delay_us"), ("uint8_t", "destination"),
        ("uint8_t", "next_hop"), ("uint8_t", "lost"),
    ]),
]  # fmt: skip
_TYPE_SIZE = {"uint8_t": 1, "uint16_t": 2, "uint32_t": 4, "uint64_t": 8}


def _gen_tool():
    spec = importlib.util.spec_from_file_location("mavroute_gen_dialect", REPO / "tools" / "gen_dialect.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _x25(data: bytes, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX written from the MAVLink spec, independent of pymavlink and our codec."""
    for byte in data:
        tmp = byte ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


def _spec_crc_extra(name: str, fields: list[tuple[str, str]]) -> int:
    """CRC extra per the MAVLink spec: name, then wire-ordered (size-sorted, stable) fields."""
    ordered = sorted(fields, key=lambda f: -_TYPE_SIZE[f[0]])
    text = name + " " + "".join(f"{ftype} {fname} " for ftype, fname in ordered)
    crc = _x25(text.encode())
    return (crc & 0xFF) ^ (crc >> 8)


# MAVLink 2 extensions of the project's own (not in DESIGN.md's table): after <extensions/>,
# outside the CRC extra, zero-extended for a sender that does not send them.
EXTENSIONS = {
    "ROUTE_NEXT_HOP": [
        ("uint8_t", "next_hop_weight"), ("uint8_t", "next_hop_2"), ("uint8_t", "next_hop_2_weight"),
        ("uint8_t", "next_hop_3"), ("uint8_t", "next_hop_3_weight"),
    ],
    "QUEUE_STATUS": [("uint32_t", "queued_work_us")],
}  # fmt: skip


def _xml_messages(extensions: bool = False) -> dict[str, tuple[int, list[tuple[str, str]]]]:
    """name -> (id, the fields before <extensions/>), or with ``extensions`` the ones after."""
    root = ET.parse(XML).getroot()
    out = {}
    for m in root.iter("message"):
        base, extra, after = [], [], False
        for child in m:
            if child.tag == "extensions":
                after = True
            elif child.tag == "field":
                (extra if after else base).append((child.get("type"), child.get("name")))
        out[m.get("name")] = (int(m.get("id")), extra if extensions else base)
    return out


def test_xml_messages_are_exactly_the_design_table_in_order():
    messages = _xml_messages()
    assert sorted(messages) == sorted(name for _, name, _ in TABLE)
    for msgid, name, fields in TABLE:
        assert messages[name] == (msgid, fields), name
    extended = {name: fields for name, (_, fields) in _xml_messages(extensions=True).items() if fields}
    assert extended == EXTENSIONS


@pytest.mark.skipif(not DESIGN.exists(), reason="../shared/DESIGN.md is not beside the repo")
def test_transcribed_table_matches_shared_design_md():
    rows = {}
    for line in DESIGN.read_text().splitlines():
        match = re.match(r"\|\s*(615\d\d)\s*\|\s*([A-Z_]+)[^|]*\|(.*)\|\s*$", line)
        if match:
            fields = []
            for item in re.sub(r"\([^)]*\)", "", match.group(3)).split(";"):
                ftype, fname = item.split()[:2]
                fields.append((ftype + "_t", fname))
            rows[int(match.group(1))] = (match.group(2), fields)
    assert rows == {msgid: (name, fields) for msgid, name, fields in TABLE}


def test_xml_includes_standard_not_common_and_documents_every_field():
    root = ET.parse(XML).getroot()
    assert [i.text for i in root.iter("include")] == ["standard.xml"]
    for message in root.iter("message"):
        assert (message.findtext("description") or "").strip(), message.get("name")
        for field in message.iter("field"):
            assert (field.text or "").strip(), (message.get("name"), field.get("name"))
    flags = {e.get("name"): int(e.get("value")) for e in root.iter("entry") if "ROUTE_FLAGS" in e.get("name")}
    assert flags == {"MAVROUTE_ROUTE_FLAGS_RECOVERED": 1, "MAVROUTE_ROUTE_FLAGS_UNREACHABLE": 2}


def test_committed_module_is_what_mavgen_generates_from_the_xml(tmp_path):
    fresh = tmp_path / "dialect.py"
    _gen_tool().generate(XML, fresh)
    assert fresh.read_bytes() == MODULE.read_bytes(), "run: .venv/bin/python tools/gen_dialect.py"


def test_generation_never_leaves_pymavlink_xmls_in_the_repo():
    tracked = subprocess.run(["git", "ls-files"], cwd=REPO, capture_output=True, text=True).stdout.split()
    assert not [p for p in tracked if Path(p).name in ("standard.xml", "minimal.xml", "common.xml")]


def test_gen_dialect_check_mode_passes_and_detects_a_stale_module(tmp_path):
    ok = subprocess.run([sys.executable, str(REPO / "tools" / "gen_dialect.py"), "--check"], capture_output=True)
    assert ok.returncode == 0, ok.stderr
    stale = tmp_path / "stale.py"
    shutil.copyfile(MODULE, stale)
    stale.write_text(stale.read_text().replace("crc_extra = 250", "crc_extra = 251"))
    bad = subprocess.run(
        [sys.executable, str(REPO / "tools" / "gen_dialect.py"), "--check", "--out", str(stale)], capture_output=True
    )
    assert bad.returncode == 1 and b"stale" in bad.stderr


def test_crc_extras_are_what_mavgen_computes_and_what_the_spec_gives(tmp_path):
    from pymavlink.generator import mavparse

    gen = _gen_tool()
    for name in gen.INCLUDED_XMLS:
        shutil.copyfile(gen.pymavlink_definitions_dir() / name, tmp_path / name)
    shutil.copyfile(XML, tmp_path / "mavroute.xml")
    parsed = mavparse.MAVXML(str(tmp_path / "mavroute.xml"), mavparse.PROTOCOL_2_0)
    for msgid, name, fields in TABLE:
        committed = dialect.mavlink_map[msgid].crc_extra
        assert committed == parsed.message_crcs[msgid], name
        assert committed == _spec_crc_extra(name, fields), name


def test_telemetry_messages_keep_common_xml_crc_extras():
    # Autopilots speak common.xml / ardupilotmega.xml: HEARTBEAT and GLOBAL_POSITION_INT must match.
    from pymavlink.dialects.v20 import common

    for msgid in (events.MSG_HEARTBEAT, events.MSG_GLOBAL_POSITION_INT):
        assert dialect.mavlink_map[msgid].crc_extra == common.mavlink_map[msgid].crc_extra


def test_module_is_small_mavlink2_and_names_our_dialect():
    assert dialect.WIRE_PROTOCOL_VERSION == "2.0"
    assert dialect.DIALECT == "mavroute"
    assert MODULE.stat().st_size < 200_000
    assert set(dialect.mavlink_map) >= {0, 33, 61500, 61501, 61502, 61503, 61504, 61505}


def test_event_constants_equal_the_dialect_enums():
    assert events.FLAG_RECOVERED == dialect.MAVROUTE_ROUTE_FLAGS_RECOVERED == 1
    assert events.FLAG_UNREACHABLE == dialect.MAVROUTE_ROUTE_FLAGS_UNREACHABLE == 2
    assert (events.ACCEPTED, events.DUPLICATE, events.REJECTED, events.UNKNOWN_SYSTEM) == (
        dialect.MAVROUTE_ACK_RESULT_ACCEPTED,
        dialect.MAVROUTE_ACK_RESULT_DUPLICATE,
        dialect.MAVROUTE_ACK_RESULT_REJECTED,
        dialect.MAVROUTE_ACK_RESULT_UNKNOWN_SYSTEM,
    ) == (0, 1, 2, 3)
    assert (events.STATE_RESTORED, events.STATE_ATTACKED) == (0, 1) == (
        dialect.MAVROUTE_ATTACK_STATE_RESTORED,
        dialect.MAVROUTE_ATTACK_STATE_ATTACKED,
    )
    assert (events.ACTION_REMOVE, events.ACTION_ADD) == (0, 1) == (
        dialect.MAVROUTE_FLOW_ACTION_REMOVE,
        dialect.MAVROUTE_FLOW_ACTION_ADD,
    )
    for name in ("ROUTE_NEXT_HOP", "ROUTE_ATTACK_NOTICE", "ROUTE_ATTACK_ACK", "ROUTE_FLOW", "QUEUE_STATUS",
                 "ROUTE_HOP_REPORT"):
        assert getattr(events, f"MSG_{name}") == getattr(dialect, f"MAVLINK_MSG_ID_{name}")
