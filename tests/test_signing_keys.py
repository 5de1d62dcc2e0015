"""Signing against a real ``mavroute serve`` over loopback: what ``--signing-key`` covers,
and per-UAV keys (``--signing-keys DIR``, docs/TRUST.md "What signing covers").

The swarm is tests/fakes.py's: flow 1 -> 5 goes 1-3-4-5 on the model.
"""

from __future__ import annotations

import hashlib
import os
import socket
import time
from pathlib import Path

import pytest

from mavroute.cli import main
from mavroute.link.codec import Codec
from mavroute.link.events import (ACCEPTED, ACTION_ADD, AttackAck, AttackNotice,
                                  FlowRequest, HopReport, PositionReport, QueueReport)
from fakes import wait_until as until
from fakes import (FRAME, GCS, KEY, LAYOUT, QUEUES, HopSwarm, api_state, serve_http,
                   stamp_usec)

pytestmark = pytest.mark.loopback

WAIT_S = 20.0
HONEST = [1, 3, 4, 5]


def served(*args):
    return serve_http("--flow", "1:5", "--node-timeout", "30", "--status", "0", *args)


def key_file(tmp_path, key=KEY, name="swarm.key"):
    path = tmp_path / name
    path.write_bytes(key)
    return path


def Swarm(address, keys=None):
    """:class:`fakes.HopSwarm`, each UAV signing with ``keys[sysid]`` (None: unsigned)."""
    return HopSwarm(address, keys=keys)


def send_as(swarm, sysid, codec, event):
    """``event`` encoded by ``codec``, sent from UAV ``sysid``'s own socket."""
    with swarm.lock:
        swarm.socks[sysid].sendto(codec.encode(event), swarm.address)


def hop(sysid, next_hop, delay_us=70):
    return HopReport(sysid, 1, stamp_usec(), delay_us, 5, next_hop, 0)


# --- --signing-key alone covers hop reports ----------------------------------------------

def test_signing_key_alone_refuses_unsigned_hop_reports_and_takes_signed_ones(tmp_path):
    with served("--signing-key", str(key_file(tmp_path))) as service, \
            Swarm(service.address) as swarm:  # unsigned telemetry: accepted by default
        until(lambda: swarm.chain(1, 5) == HONEST, "the model's route")
        for _ in range(5):
            swarm.send(3, hop(3, 4))  # unsigned
        until(lambda: api_state(service.http)["drops"].get("unsigned") == 5, "5 refusals")
        assert api_state(service.http)["counters"].get("hop_reports", 0) == 0
        signed = Codec(3, 1, signing_key=KEY)
        for _ in range(5):
            send_as(swarm, 3, signed, hop(3, 4))
        until(lambda: api_state(service.http)["counters"].get("hop_reports") == 5,
              "5 signed reports taken")
        assert api_state(service.http)["drops"].get("unsigned") == 5


# --- mavroute agent signs ----------------------------------------------------------------

def test_an_agent_with_a_key_signs_its_hop_reports_and_installs_only_signed_routes():
    from mavroute.agent.core import AgentConfig, AgentCore, Install
    from mavroute.link.events import RouteUpdate

    agent = AgentCore(AgentConfig(sysid=3, position=(473977419, 85455938, 618000),
                                  signing_key=KEY))
    plain, keyed = Codec(245, 191), Codec(245, 191, signing_key=KEY)
    push = RouteUpdate(3, 0, 5, 4, 2, 900, 7)
    assert agent.receive_service(plain.encode(push), now=1.0) == []
    assert agent.counts["unsigned_route"] == 1
    assert agent.receive_service(keyed.encode(push), now=1.1) == [Install(5, 4)]
    report = agent.hop_report(4, 70e-6, False, now=1.2, time_usec=stamp_usec())
    service = Codec(245, 191, signing_key=KEY)
    (event,) = service.receive(report, "agent")
    assert isinstance(event, HopReport) and service.drops == {}
    assert Codec(245, 191, signing_key=bytes(32)).receive(report, "agent") == []


def test_agent_signing_key_errors_are_usage_errors(tmp_path):
    import subprocess
    import sys

    bad = tmp_path / "short.key"
    bad.write_bytes(b"\x00" * 7)
    for path, reason in ((tmp_path / "missing.key", "cannot read it"), (bad, "not 32 bytes")):
        proc = subprocess.run([sys.executable, "-m", "mavroute", "agent", "--sysid", "3",
                               "--service", "udpout:127.0.0.1:9", "--position", "47,8,600",
                               "--signing-key", str(path)], capture_output=True, text=True,
                              timeout=60)
        assert proc.returncode == 2 and reason in proc.stderr and str(path) in proc.stderr
        assert "Traceback" not in proc.stderr


# --- per-UAV keys --------------------------------------------------------------------------

UAV_KEYS = {s: hashlib.sha256(b"uav %d" % s).digest() for s in LAYOUT}
GROUND_KEY = hashlib.sha256(b"the detector and the operator").digest()


def key_dir(tmp_path, keys=UAV_KEYS):
    directory = tmp_path / "uavs"
    directory.mkdir(mode=0o700)
    for sysid, key in keys.items():
        (directory / f"{sysid}.key").write_bytes(key)
        os.chmod(directory / f"{sysid}.key", 0o600)
    return directory


def per_uav(tmp_path, *args):
    """``mavroute serve`` with every UAV's own key and the ground key apart."""
    return served("--signing-keys", str(key_dir(tmp_path)), "--signing-key",
                  str(key_file(tmp_path, GROUND_KEY, "ground.key")), *args)


def KeyedSwarm(address, shared=()):
    """Every UAV of LAYOUT signs with its own key of UAV_KEYS; ``shared`` sysids send from
    one socket (a companion router relaying them). Keeps the newest ROUTE_NEXT_HOP each UAV
    verified."""
    return HopSwarm(address, keys=UAV_KEYS, shared=shared, signed_only=True)


def far_fix(sysid):
    lat, lon, alt = FRAME.to_geodetic(300, 5000, 100)
    return PositionReport(sysid, 1, 0, lat, lon, alt)


def node(state, sysid):
    (found,) = [n for n in state["nodes"] if n["id"] == sysid]
    return found


def test_a_uav_key_cannot_speak_for_another_uav_nor_lock_its_stream(tmp_path):
    with per_uav(tmp_path) as service, KeyedSwarm(service.address) as swarm:
        # each UAV verified its own routes: the service signs what it sends 3 with 3's key
        until(lambda: swarm.chain(1, 5) == HONEST, "the model's route, signed per UAV")
        assert service.find(r"signing keys \S+: 7 UAV keys \(1-7\)")
        holder = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # holds UAV 3's key only
        as_5 = Codec(5, 1, signing_key=UAV_KEYS[3], clock=lambda: time.time() + 30)
        try:
            for event in [far_fix(5), HopReport(5, 1, stamp_usec(), 0, 1, 4, 0)] * 3:
                holder.sendto(as_5.encode(event), service.address)
            holder.sendto(Codec(5, 1).encode(far_fix(5)), service.address)  # unsigned
            # the ground key signs for a sysid without a key file, but that is no UAV:
            # --uavs defaults to the key directory's sysids
            holder.sendto(Codec(200, 1, signing_key=GROUND_KEY).encode(far_fix(200)),
                          service.address)
        finally:
            holder.close()
        until(lambda: api_state(service.http)["drops"].get("bad_signature") == 6,
              "6 packets as 5 under 3's key refused")
        time.sleep(0.5)  # UAV 5 keeps reporting on its own stream
        state = api_state(service.http)
        assert state["drops"].get("unsigned") == 1  # a UAV with its own key must sign
        assert state["drops"].get("not_configured") == 1
        assert all(n["id"] != 200 for n in state["nodes"])
        assert state["drops"].get("replayed", 0) == 0  # 5's stream was not moved ahead
        assert (node(state, 5)["x"], node(state, 5)["y"]) == LAYOUT[5][:2]
        assert state["counters"].get("hop_reports", 0) == 0
        assert swarm.chain(1, 5) == HONEST


def test_only_the_ground_key_sends_notices_and_a_uav_key_only_its_own_flows(tmp_path):
    with per_uav(tmp_path) as service, KeyedSwarm(service.address) as swarm:
        until(lambda: swarm.chain(1, 5) == HONEST, "the model's route")
        gcs = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        gcs.bind(("127.0.0.1", 0))
        gcs.settimeout(5)
        try:
            # UAV 3's key signs a notice about 4 from 3's own socket: refused, REJECTED
            swarm.send(3, AttackNotice(3, 1, stamp_usec(), 1, 4, 1))
            until(lambda: api_state(service.http)["drops"].get("uav_key") == 1, "the refusal")
            # UAV 2's key may add its own flow 2 -> 5, not one from 7
            swarm.send(2, FlowRequest(2, 1, 2, 5, ACTION_ADD))
            swarm.send(2, FlowRequest(2, 1, 7, 5, ACTION_ADD))
            until(lambda: swarm.chain(2, 5) is not None, "flow 2 -> 5 routed")
            until(lambda: api_state(service.http)["drops"].get("uav_key") == 2, "7 -> 5 refused")
            assert {(f["source"], f["destination"]) for f in api_state(service.http)["flows"]} \
                == {(1, 5), (2, 5)}
            # the ground key sends the notice: accepted, and the ACK is signed with it
            ground = Codec(GCS, 190, signing_key=GROUND_KEY)
            gcs.sendto(ground.encode(AttackNotice(GCS, 190, stamp_usec(), 2, 3, 1)),
                       service.address)
            acks = []
            while not acks:
                acks = [e for e in ground.receive(gcs.recv(65536), "service")
                        if isinstance(e, AttackAck)]
            assert acks[0].result == ACCEPTED and acks[0].signed
            until(lambda: swarm.chain(1, 5) == [1, 2, 4, 5], "the route round 3")
        finally:
            gcs.close()


def test_behind_one_address_each_uav_still_speaks_only_with_its_own_key(tmp_path):
    # 3 and 4 share one socket (a companion router relaying both); one of them, or anyone
    # behind that address holding 3's key, sends as 4: refused; 4 itself is heard
    with per_uav(tmp_path) as service, KeyedSwarm(service.address, shared=(3, 4)) as swarm:
        until(lambda: swarm.chain(1, 5) == HONEST, "the route through both relayed UAVs")
        as_4 = Codec(4, 1, signing_key=UAV_KEYS[3])
        for event in [far_fix(4), HopReport(4, 1, stamp_usec(), 0, 5, 5, 0)] * 3:
            swarm.send(3, event, as_4)
        until(lambda: api_state(service.http)["drops"].get("bad_signature") == 6,
              "6 packets as 4 under 3's key refused")
        state = api_state(service.http)
        assert (node(state, 4)["x"], node(state, 4)["y"]) == LAYOUT[4][:2]
        assert node(state, 4)["admitted"] and node(state, 3)["admitted"]
        assert state["counters"].get("hop_reports", 0) == 0
        time.sleep(0.5)
        assert swarm.chain(1, 5) == HONEST


# --- bad key directories -------------------------------------------------------------------

def serve_error(capsys, *args):
    """``mavroute serve ARGS`` in process: its exit code and stderr (it must not start)."""
    code = main(["serve", "--listen", "udpin:127.0.0.1:0", *args])
    return code, capsys.readouterr().err


def test_bad_key_directories_are_clear_errors(tmp_path, capsys):
    ground = str(key_file(tmp_path, GROUND_KEY, "ground.key"))
    good = key_dir(tmp_path, {1: UAV_KEYS[1], 2: UAV_KEYS[2]})

    def case(name, files=(), mode=0o700):
        directory = tmp_path / name
        directory.mkdir(mode=mode)
        for file, data in files:
            (directory / file).write_bytes(data)
        return str(directory)

    cases = [
        ([str(tmp_path / "missing")], "no such directory"),
        ([ground], "not a directory"),
        ([case("empty")], "holds no key file"),
        ([case("junk", [("1.key", UAV_KEYS[1]), ("notes.txt", b"x")])],
         "'notes.txt' is not a UAV key file"),
        ([case("backup", [("1.key", UAV_KEYS[1]), ("1.key~", UAV_KEYS[1])])],
         "'1.key~' is not a UAV key file"),
        ([case("zero", [("01.key", UAV_KEYS[1])])], "'01.key' is not a UAV key file"),
        ([case("high", [("255.key", UAV_KEYS[1])])], "'255.key' is not a UAV key file"),
        ([case("short", [("1.key", b"\x00" * 31)])], "binary (31 bytes, not text) but not 32"),
        ([case("blank", [("1.key", b"\n")])], "is empty"),
        ([case("same", [("1.key", UAV_KEYS[1]), ("2.key", UAV_KEYS[1])])],
         "1.key and 2.key hold the same key"),
        ([case("own", [("245.key", UAV_KEYS[1])])], "245.key, the service's own sysid"),
        ([str(good), "--uavs", "1-3"], "--uavs names 3 without a key"),
    ]
    sub = tmp_path / "subdir"
    sub.mkdir()
    (sub / "1.key").mkdir()
    cases.append(([str(sub)], "1.key: not a regular file"))
    for args, reason in cases:
        code, err = serve_error(capsys, "--signing-key", ground, "--signing-keys", *args)
        assert code == 2 and reason in err and "Traceback" not in err, (args, err)
    code, err = serve_error(capsys, "--signing-keys", str(good))
    assert code == 2 and "--signing-keys needs --signing-key" in err
    code, err = serve_error(capsys, "--signing-keys", str(good), "--signing-key",
                            str(good / "1.key"))
    assert code == 2 and "--signing-key is also a UAV's key" in err


def test_an_unreadable_key_file_is_a_clear_error(tmp_path, capsys, monkeypatch):
    directory = key_dir(tmp_path, {1: UAV_KEYS[1], 2: UAV_KEYS[2]})
    os.chmod(directory / "2.key", 0)
    if os.geteuid() == 0:  # root reads any file: the read fails as it would for a user
        read = Path.read_bytes

        def refuse(path):
            if path.name == "2.key":
                raise PermissionError(13, "Permission denied", str(path))
            return read(path)

        monkeypatch.setattr(Path, "read_bytes", refuse)
    code, err = serve_error(capsys, "--signing-key",
                            str(key_file(tmp_path, GROUND_KEY, "ground.key")),
                            "--signing-keys", str(directory))
    assert code == 2 and "2.key: cannot read it" in err


# --- mavroute keys, and the clients that sign with them --------------------------------------

def test_mavroute_keys_writes_safe_keys_that_serve_reads_and_keeps_them(tmp_path, capsys):
    from mavroute.link.codec import load_signing_key, load_signing_keys

    root = tmp_path / "swarm"
    assert main(["keys", str(root), "--uavs", "1-3"]) == 0
    out = capsys.readouterr().out
    assert f"--signing-keys {root / 'uavs'} --signing-key {root / 'ground.key'}" in out
    keys = load_signing_keys(root / "uavs")
    assert sorted(keys) == [1, 2, 3] and keys.warnings == ()
    ground = load_signing_key(root / "ground.key")
    assert "raw key" in ground.source and len({ground, *keys.values()}) == 4
    for path in [root / "ground.key", *(root / "uavs").iterdir()]:
        assert path.stat().st_mode & 0o777 == 0o600
    assert (root / "uavs").stat().st_mode & 0o777 == 0o700
    assert main(["keys", str(root), "--uavs", "1-5"]) == 0  # adds 4 and 5, keeps the rest
    again = load_signing_keys(root / "uavs")
    assert sorted(again) == [1, 2, 3, 4, 5] and all(again[s] == keys[s] for s in keys)
    assert load_signing_key(root / "ground.key") == ground
    assert "wrote 2 UAV keys" in capsys.readouterr().err
    (root / "uavs" / "3.key~").write_bytes(b"x")
    assert main(["keys", str(root), "--uavs", "1-5"]) == 2
    assert "'3.key~' is not a UAV key file" in capsys.readouterr().err
    assert main(["keys", str(tmp_path / "other"), "--uavs", "240-250"]) == 2
    assert "245, the service's sysid" in capsys.readouterr().err


def test_loose_permissions_are_warned_when_serve_starts(tmp_path):
    directory = key_dir(tmp_path, {s: UAV_KEYS[s] for s in LAYOUT})
    os.chmod(directory / "3.key", 0o644)
    with served("--signing-keys", str(directory), "--signing-key",
                str(key_file(tmp_path, GROUND_KEY, "ground.key"))) as service:
        service.wait_listening()
        assert service.wait_for(r"WARNING signing keys \S+: 1 key files may be read by other "
                                r"users")


def test_the_sim_swarm_signs_each_uav_with_its_own_key():
    from sim.swarm import SimulatedSwarm, SwarmConfig

    with pytest.raises(ValueError, match="no key for UAV 3"):
        SwarmConfig(nodes=3, signing_key=GROUND_KEY, signing_keys={1: UAV_KEYS[1],
                                                                   2: UAV_KEYS[2]})
    with pytest.raises(ValueError, match="need the ground key"):
        SwarmConfig(nodes=2, signing_keys={1: UAV_KEYS[1], 2: UAV_KEYS[2]})
    swarm = SimulatedSwarm(SwarmConfig(nodes=2, signing_key=GROUND_KEY,
                                       signing_keys={1: UAV_KEYS[1], 2: UAV_KEYS[2]}))
    service = Codec(245, 191, signing_key=GROUND_KEY, signing_keys={1: UAV_KEYS[1],
                                                                    2: UAV_KEYS[2]})
    for sysid, uav in swarm.uavs.items():
        packet = uav.codec.encode(QueueReport(sysid, uav.codec.compid, 1, 512))
        assert service.receive(packet, sysid) and service.drops == {}
        assert Codec(245, 191, signing_key=GROUND_KEY).receive(packet, sysid) == []
    notice = swarm.attacker.codec.encode(AttackNotice(250, 1, stamp_usec(), 1, 2, 1))
    (event,) = service.receive(notice, "attacker")
    assert isinstance(event, AttackNotice) and event.signed


def test_mavroute_notice_with_a_uav_key_is_refused_and_says_why(tmp_path):
    import subprocess
    import sys

    directory = tmp_path / "uavs"
    with per_uav(tmp_path) as service:
        to = f"udpout:{service.address[0]}:{service.address[1]}"

        def notice(*args):
            return subprocess.run([sys.executable, "-m", "mavroute", "notice", "--to", to,
                                   "--restore", "5", "--timeout", "1", *args],
                                  capture_output=True, text=True, timeout=60)

        as_uav = notice("--sysid", "3", "--signing-key", str(directory / "3.key"))
        assert as_uav.returncode == 1 and as_uav.stdout.startswith("REJECTED")
        assert "only that ground key signs notices" in as_uav.stdout
        as_ground = notice("--signing-key", str(directory / "3.key"))  # sysid 250, wrong key
        assert as_ground.returncode == 1 and "bad_signature" in as_ground.stdout
        assert "the service signs with another key" in as_ground.stdout
        assert service.find(r"from sysid 3 about sysid 5 refused: uav_key")


def test_mavroute_sim_flies_with_the_keys_mavroute_keys_made(tmp_path):
    import json
    import subprocess
    import sys

    root = tmp_path / "swarm"
    assert main(["keys", str(root), "--uavs", "1-12"]) == 0
    uavs, ground = str(root / "uavs"), str(root / "ground.key")
    with serve_http("--signing-keys", uavs, "--signing-key", ground, "--status", "0") as service:
        sim = subprocess.run(
            [sys.executable, "-m", "mavroute", "sim", "--service",
             f"udpout:{service.address[0]}:{service.address[1]}", "--nodes", "12",
             "--attack", "1", "--flows", "1", "--origin",
             f"{FRAME.lat_deg},{FRAME.lon_deg},{FRAME.alt_m}", "--signing-keys", uavs,
             "--signing-key", ground, "--json", "-q"], capture_output=True, text=True,
            timeout=120)
        assert sim.returncode == 0, sim.stderr
        (flow,) = json.loads(sim.stdout)["flows"]
        assert flow["hit"] and not flow["unreachable"]
        state = api_state(service.http)
        assert state["counters"]["notices_accepted"] == 1 and state["counters"]["hop_reports"] > 0
        assert not {"bad_signature", "unsigned", "uav_key"} & set(state["drops"])


def test_a_uavs_own_flow_does_not_overtake_its_telemetry(tmp_path):
    # a ROUTE_FLOW is handed on ahead of the telemetry of its read round; that of the same
    # UAV went behind it, and its stream then refused that older telemetry as replayed
    with per_uav(tmp_path) as service, KeyedSwarm(service.address) as swarm:
        until(lambda: swarm.chain(1, 5) == HONEST, "the model's route")
        for _ in range(20):
            with swarm.lock:  # three datagrams back to back: one read round
                for event in (QueueReport(2, 1, QUEUES[2], 512),
                              FlowRequest(2, 1, 2, 5, ACTION_ADD),
                              QueueReport(2, 1, QUEUES[2], 512)):
                    swarm.socks[2].sendto(swarm.codecs[2].encode(event), service.address)
            time.sleep(0.02)
        until(lambda: swarm.chain(2, 5) is not None, "flow 2 -> 5 routed")
        time.sleep(0.3)
        assert api_state(service.http)["drops"].get("replayed", 0) == 0


# --- the codec's rules, without sockets -----------------------------------------------------

def test_the_codec_checks_each_keyed_sysid_with_its_own_key_only():
    keys = {3: UAV_KEYS[3], 5: UAV_KEYS[5]}
    service = Codec(245, 191, signing_key=GROUND_KEY, signing_keys=keys)
    queue = lambda codec: codec.encode(QueueReport(codec.sysid, 1, 2, 512))  # noqa: E731
    assert service.receive(queue(Codec(3, 1, signing_key=UAV_KEYS[3])), "a")
    assert service.receive(queue(Codec(5, 1, signing_key=UAV_KEYS[3])), "a") == []
    assert service.receive(queue(Codec(5, 1, signing_key=GROUND_KEY)), "a") == []
    assert service.receive(queue(Codec(5, 1)), "a") == []  # unsigned, though accepted from others
    assert service.receive(queue(Codec(6, 1)), "a")  # no key of its own: the usual rule
    assert service.receive(queue(Codec(6, 1, signing_key=GROUND_KEY)), "a")
    assert service.drops == {"bad_signature": 2, "unsigned": 1}
    (refused,) = service.receive(Codec(3, 1, signing_key=UAV_KEYS[3]).encode(
        AttackNotice(3, 1, 0, 1, 5, 1)), "a")
    assert refused.reason == "uav_key"
    own, other = (service.receive(Codec(3, 1, signing_key=UAV_KEYS[3]).encode(
        FlowRequest(3, 1, source, 9, ACTION_ADD)), "a")[0] for source in (3, 4))
    assert isinstance(own, FlowRequest) and own.signed and other.reason == "uav_key"
    # what it sends 3 is signed with 3's key, what it sends 250 with the ground key
    to_3 = service.encode(AttackAck(3, 1, 5, ACCEPTED))
    assert Codec(3, 1, signing_key=UAV_KEYS[3]).receive(to_3, "s")
    assert Codec(3, 1, signing_key=GROUND_KEY).receive(to_3, "s") == []
    to_gcs = service.encode(AttackAck(GCS, 1, 5, ACCEPTED))
    assert Codec(GCS, 1, signing_key=GROUND_KEY).receive(to_gcs, "s")
    with pytest.raises(ValueError, match="needs signing_key"):
        Codec(245, 191, signing_keys=keys)
