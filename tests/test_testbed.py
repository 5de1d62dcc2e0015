"""`mavroute testbed`: the plan, the daemons' configurations and the packet metrics (no root),
then whole runs in network namespaces (root): a 5-UAV swarm with two disjoint relays
between the flow's source and destination, routed by mavroute's agents, by babeld and by
bird's OSPF; the used relay destroyed; and nothing of a run left behind on any exit path."""

import json
import math
import os
import signal
import subprocess
import sys
import time

import pytest

from mavroute.cli import main
from mavroute.scenario import Node, Scenario
from mavroute.testbed import daemons
from mavroute.testbed.metrics import flow_metrics
from mavroute.testbed.plan import make_plan
from mavroute.topology import NetworkParams

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))

# 1 - {2, 3} - 4: two disjoint relays (2 and 3 are 600 m apart, past O_max); 5 hangs off 1;
# 6 is out of everyone's range (babeld refuses to run on no interface: it is not started).
# UAV 3's longer queue makes 2 mavroute's relay; babel may take either.
DIAMOND = Scenario(NetworkParams(), (
    Node(1, 0.0, 0.0, 100.0, 1), Node(2, 300.0, 300.0, 100.0, 1),
    Node(3, 300.0, -300.0, 100.0, 2), Node(4, 600.0, 0.0, 100.0, 1),
    Node(5, -300.0, 0.0, 100.0, 1), Node(6, -3000.0, 0.0, 100.0, 1)))


def test_plan_links_the_o_min_o_max_pairs_and_shapes_each_at_its_scaled_rate():
    plan = make_plan(DIAMOND, run_id="1f", flows=[(1, 4)], targets=[2], seed=3)
    assert [(link.a, link.b) for link in plan.links] == [(1, 2), (1, 3), (1, 5), (2, 4), (3, 4)]
    assert plan.neighbours[1] == [2, 3, 5] and plan.neighbours[4] == [2, 3]
    assert plan.neighbours[6] == []
    full = make_plan(DIAMOND, run_id="1f", flows=[(1, 4)], targets=[2], rate_scale=1.0)
    assert all(a.rate_bps == pytest.approx(b.rate_bps * 0.01)
               for a, b in zip(plan.links, full.links))
    assert plan.ns(4) == "mrtb-1f-u4" and plan.service_ns == "mrtb-1f-svc"
    same = make_plan(DIAMOND, run_id="20", flows=[(1, 4)], targets=[2], seed=3)
    other = make_plan(DIAMOND, run_id="20", flows=[(1, 4)], targets=[2], seed=4)
    assert plan.attack_at_s == same.attack_at_s != other.attack_at_s
    assert 10.0 <= plan.attack_at_s < 15.0


def test_plan_picks_nirm_targets_and_refuses_bad_flows_and_targets():
    plan = make_plan(DIAMOND, run_id="1f", flows=[(1, 4)], attack=1)
    assert len(plan.targets) == 1 and plan.targets[0] not in (1, 4)
    assert make_plan(DIAMOND, run_id="1f", flows=[(1, 4)], targets="path").target_on_path
    for kwargs, message in (({"flows": [(1, 9)]}, "two different UAVs"),
                            ({"flows": [(1, 4)], "targets": [1]}, "flow endpoint"),
                            ({"flows": [(1, 4)], "targets": [8]}, "not a UAV"),
                            ({"flows": [(1, 4)], "prefix": "a-b"}, "prefix"),
                            ({"flows": [(1, 4)], "rate_scale": 0.0}, "rate scale")):
        with pytest.raises(ValueError, match=message):
            make_plan(DIAMOND, run_id="1f", **kwargs)


def test_daemon_configurations_carry_the_timers_and_only_the_radio_links():
    plan = make_plan(DIAMOND, run_id="1f", flows=[(1, 4)], targets=[2])
    babel = daemons.babeld_config(plan, 1, fast=False)
    assert "interface v2\ninterface v3\ninterface v5\n" in babel and "ctl" not in babel
    assert "hello-interval" not in babel
    assert "default hello-interval 1" in daemons.babeld_config(plan, 1, fast=True)
    assert "hello 10; dead 40;" in daemons.bird_config(plan, 4, fast=False)
    assert "hello 1; dead 4;" in daemons.bird_config(plan, 4, fast=True)
    assert "router id 10.77.0.4;" in daemons.bird_config(plan, 4, fast=False)
    serve = daemons.serve_argv(plan, "47.4,8.5,488", fast=True)
    assert serve[serve.index("--flow") + 1] == "1:4" and "--node-timeout" in serve


def test_metrics_with_no_packet_after_the_attack_report_no_recovery():
    sent = [(i, i * 0.1) for i in range(100)]
    got = {i: t + 0.01 for i, t in sent if i < 50}
    m = flow_metrics(sent, got, attack_s=5.0, end_s=10.0, drain_s=0.45)   # sent to 9.5 s
    assert m["recovery_s"] is None and m["delivery_during"] == 0.0 == m["delivery_after"]
    assert m["lost_in_recovery"] == 46 and m["delivery_before"] == 1.0
    assert m["delay_after_ms"] == {"mean": None, "p95": None}
    assert flow_metrics(sent, got, None, 10.0, 0.45)["delivery_before"] == round(50 / 96, 4)


def test_a_flight_moves_the_uavs_and_links_them_by_the_o_min_o_max_rule_at_their_rates():
    import numpy as np

    from mavroute.scenario import generate
    from mavroute.testbed.plan import Flight, flight_pairs, shaped_rate_bps

    swarm = generate(6, seed=1)
    flight = Flight(swarm, 20.0, seed=3, rate_scale=0.01)
    steps = [flight.now()] + [flight.step() for _ in range(60)]
    for before, now in zip(steps, steps[1:]):
        moved = [np.linalg.norm(np.subtract(now.positions_m[s], before.positions_m[s]))
                 for s in swarm.ids]
        assert max(moved) == pytest.approx(20.0) and all(m <= 20.0 + 1e-9 for m in moved)
        for a in swarm.ids:
            for b in swarm.ids:
                if a < b:
                    d = float(np.linalg.norm(np.subtract(now.positions_m[a],
                                                         now.positions_m[b])))
                    link = now.links.get((a, b))
                    assert (link is not None) == (30.0 <= d <= 500.0)
                    if link is not None:
                        assert link.distance_m == pytest.approx(d)
                        assert link.rate_bps == pytest.approx(
                            shaped_rate_bps(d, swarm, 0.01))
    sets = [set(step.links) for step in steps]
    assert any(a - b for a, b in zip(sets, sets[1:]))          # links disappear...
    assert any(b - a for a, b in zip(sets, sets[1:]))          # ...and appear
    assert sets[0] == {(link.a, link.b) for link in make_plan(
        swarm, run_id="1f", seed=3).links}                     # it starts where the swarm is
    again = Flight(swarm, 20.0, seed=3, rate_scale=0.01)
    assert [again.step().positions_m for _ in range(60)] == [s.positions_m for s in steps[1:]]
    assert Flight(swarm, 20.0, seed=4, rate_scale=0.01).step().positions_m != \
        steps[1].positions_m
    ever = flight_pairs(swarm, 20.0, 3, 0.01, horizon_s=60.0)
    assert set(ever) == set().union(*sets)
    plan = make_plan(swarm, run_id="1f", seed=3, speed_mps=20.0, horizon_s=60.0)
    assert {(link.a, link.b) for link in plan.pairs} == set(ever)
    assert all(b in plan.neighbours[a] and a in plan.neighbours[b] for a, b in ever)
    static = make_plan(swarm, run_id="1f", seed=3)
    assert static.pairs == static.links and static.speed_mps == 0.0
    listed = Scenario(NetworkParams(), DIAMOND.nodes[:4], links=((1, 2), (2, 4)))
    with pytest.raises(ValueError, match="lists its links"):
        make_plan(listed, run_id="1f", flows=[(1, 4)], targets=[2], speed_mps=5.0)


def test_testbed_exits_2_with_the_reason_when_namespaces_cannot_be_made(monkeypatch, capsys):
    monkeypatch.setattr(os, "geteuid", lambda: 1000)
    assert main(["testbed", "--nodes", "6", "--seed", "1", "--json"]) == 2
    assert "need root" in capsys.readouterr().err


# --- in network namespaces (root) ---------------------------------------------------------

def _can_build() -> str | None:
    if os.geteuid() != 0:
        return "network namespaces need root"
    try:
        import pyroute2  # noqa: F401
    except ModuleNotFoundError:
        return "pyroute2 is not installed (pip install 'mavroute[testbed]')"
    return None


needs_root = pytest.mark.skipif(_can_build() is not None, reason=_can_build() or "")


def _processes_mentioning(text: str) -> list[int]:
    found = []
    for entry in os.listdir("/proc"):
        if entry.isdigit() and int(entry) != os.getpid():
            try:
                with open(f"/proc/{entry}/cmdline", "rb") as f:
                    if text.encode() in f.read():
                        found.append(int(entry))
            except OSError:
                pass
    return found


def _root_links(run_id: str) -> list[str]:
    from pyroute2 import IPRoute

    with IPRoute() as root:
        return [n for n in (link.get_attr("IFLA_IFNAME") for link in root.get_links())
                if n.startswith(f"t{run_id}x")]


def _run_diamond(protocol: str, tmp_path) -> dict:
    from mavroute.testbed import net
    from mavroute.testbed.run import RunOptions, run_protocol

    plan = make_plan(DIAMOND, run_id=f"{os.getpid():x}", prefix="mrtbt", flows=[(1, 4)],
                     targets="path", attack_at_s=3.0, attack_jitter_s=2.0, seed=1)
    workdir = str(tmp_path / protocol)
    out = run_protocol(plan, RunOptions(protocol, fast=True, route_timeout_s=90.0,
                                        control_s=2.0, after_s=8.0, workdir=workdir))
    assert out["left_behind"] == [] and net.run_namespaces("mrtbt") == []
    assert _root_links(plan.run_id) == [] and _processes_mentioning(workdir) == []
    assert "error" not in out, out
    [flow] = out["flows"]
    before, after = flow["path_before"], flow["path_after"]
    assert len(before) == 3 and before[0] == 1 and before[2] == 4 and before[1] in (2, 3)
    assert out["attacked"] == [before[1]]
    assert after == [1, 5 - before[1], 4]                      # over the other relay
    assert flow["delivery_before"] >= 0.9 and flow["recovery_s"] is not None
    assert flow["delivery_after"] >= 0.9
    return out


@pytest.mark.slow
@needs_root
def test_mavroute_agents_route_the_kernel_and_the_attack_moves_the_route(tmp_path):
    out = _run_diamond("mavroute", tmp_path)
    relay = out["flows"][0]["path_before"][1]
    # the agents' own routes (protocol 77), read back through netlink before the attack:
    # the relay, or a split over both relays (serve --paths 2) whose traced hop was it
    hops = out["kernel_routes_before"]["1"][4]
    assert hops == relay or hops == [2, 3], hops
    assert out["kernel_routes_before"][str(relay)].get(4) in (None, 4)
    assert out["notices"][0]["result"] == "ACCEPTED"


@pytest.mark.slow
@needs_root
@pytest.mark.skipif(daemons.missing_binary("babel") is not None,
                    reason=daemons.missing_binary("babel") or "")
def test_babeld_routes_the_kernel_and_the_attack_moves_the_route(tmp_path):
    out = _run_diamond("babel", tmp_path)
    assert out["kernel_routes_before"]["1"] == {4: out["flows"][0]["path_before"][1]}


@pytest.mark.slow
@needs_root
@pytest.mark.skipif(daemons.missing_binary("ospf") is not None,
                    reason=daemons.missing_binary("ospf") or "")
def test_bird_ospf_routes_the_kernel_and_the_attack_moves_the_route(tmp_path):
    out = _run_diamond("ospf", tmp_path)
    assert out["kernel_routes_before"]["1"][4] in ([2, 3], 2, 3)   # equal-cost: both relays


@pytest.mark.slow
@needs_root
def test_flying_uavs_links_follow_them_and_the_agents_hear_where_they_are(tmp_path):
    """6 UAVs at 25 m/s under mavroute: links come and go and are re-shaped as they fly,
    read back equal to the flight's at the end; each agent relays its flown positions."""
    from mavroute.scenario import generate
    from mavroute.testbed import net
    from mavroute.testbed.run import RunOptions, run_protocol

    plan = make_plan(generate(6, seed=1), run_id=f"{os.getpid():x}", prefix="mrtbf",
                     seed=1, attack=1, attack_at_s=3.0, attack_jitter_s=1.0,
                     speed_mps=25.0, horizon_s=60.0)
    assert len(plan.pairs) > len(plan.links)
    workdir = str(tmp_path / "mavroute")
    out = run_protocol(plan, RunOptions("mavroute", fast=True, route_timeout_s=90.0,
                                        control_s=2.0, after_s=8.0, workdir=workdir))
    assert out["left_behind"] == [] and net.run_namespaces("mrtbf") == []
    assert _root_links(plan.run_id) == [] and _processes_mentioning(workdir) == []
    assert "error" not in out, out
    m = out["mobility"]
    assert m["steps"] >= 8 and m["unbuilt"] == 0 and m["state_mismatches"] == 0, m
    assert m["up"] + m["down"] > 0 and m["reshaped"] > 0, m
    assert out["flows"][0]["delivery_before"] > 0
    for s in plan.ids:
        if s in out["attacked"]:
            continue
        with open(os.path.join(workdir, f"agent-{s}.log")) as f:
            relayed = json.loads(f.read().split("agent stopping: ")[1].splitlines()[0])
        assert relayed["relayed"] >= m["steps"] - 5, (s, relayed)


def _start_testbed(tmp_path, prefix: str) -> subprocess.Popen:
    env = dict(os.environ, PYTHONPATH=ROOT)
    scenario = tmp_path / "diamond.json"
    scenario.write_text(json.dumps(DIAMOND.to_json()))
    return subprocess.Popen(
        [sys.executable, "-m", "mavroute", "testbed", "--scenario", str(scenario), "--flow",
         "1:4", "--attack-target", "path", "--prefix", prefix, "--fast-timers", "--logs",
         str(tmp_path / "logs"), "--json"], env=env, stdout=subprocess.PIPE,
        stderr=subprocess.PIPE)


def _wait_for_agents(proc, tmp_path, prefix: str) -> str:
    from mavroute.testbed import net

    run = f"{prefix}-{proc.pid:x}-"
    end = time.monotonic() + 60
    while time.monotonic() < end:
        names = [n for n in net.list_namespaces() if n.startswith(run)]
        if len(names) == 7 and len(_processes_mentioning(str(tmp_path / "logs"))) >= 7:
            return f"{proc.pid:x}"
        assert proc.poll() is None, proc.stderr.read().decode()
        time.sleep(0.2)
    raise AssertionError("the testbed did not start its namespaces and processes")


@pytest.mark.slow
@needs_root
def test_sigterm_removes_every_namespace_link_and_process(tmp_path):
    """Also when more signals follow during the clean-up (timeout(1) forwards its own): a
    second SIGTERM once cut the clean-up short and left the namespaces."""
    from mavroute.testbed import net

    proc = _start_testbed(tmp_path, "mrtbs")
    try:
        run_id = _wait_for_agents(proc, tmp_path, "mrtbs")
        for _ in range(4):
            proc.send_signal(signal.SIGTERM)
            time.sleep(0.15)
        assert proc.wait(30) == 130
        assert "interrupted" in proc.stderr.read().decode()
        assert net.run_namespaces("mrtbs") == [] and _root_links(run_id) == []
        assert _processes_mentioning(str(tmp_path / "logs")) == []
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        net.remove_leftovers("mrtbs")


@pytest.mark.slow
@needs_root
def test_a_sigkilled_run_takes_its_processes_along_and_the_next_start_removes_the_rest(
        tmp_path):
    from mavroute.testbed import net

    proc = _start_testbed(tmp_path, "mrtbk")
    try:
        run_id = _wait_for_agents(proc, tmp_path, "mrtbk")
        proc.kill()
        proc.wait()
        end = time.monotonic() + 10
        while _processes_mentioning(str(tmp_path / "logs")) and time.monotonic() < end:
            time.sleep(0.1)
        assert _processes_mentioning(str(tmp_path / "logs")) == []   # PR_SET_PDEATHSIG
        left = net.run_namespaces("mrtbk", run_id)
        assert len(left) == 7
        assert sorted(net.remove_leftovers("mrtbk")) == left
        assert net.run_namespaces("mrtbk") == []
    finally:
        net.remove_leftovers("mrtbk")


def test_the_bench_table_pairs_seeds_and_says_no_difference_when_the_interval_covers_0():
    from tools.bench.testbed import table

    def record(seed, run, recovery, lost=3, path=(1, 2, 4)):
        flows = [{"recovery_s": recovery, "lost_in_recovery": lost, "delivery_during": 0.0,
                  "path_before": list(path)}]
        return {"seed": seed, "run": run, "result": {"flows": flows, "left_behind": [],
                                                      "attacked": [2],
                                                      "control_bytes_per_s": 100.0}}

    records = [record(s, "mavroute", 0.1 + 0.01 * s) for s in range(1, 6)]
    records += [record(s, "babel", 3.0 + 0.1 * s) for s in range(1, 6)]
    records += [record(s, "ospf", 0.1 + 0.01 * s + (0.05 if s % 2 else -0.05))
                for s in range(1, 6)]
    records += [{"seed": 6, "run": "babel", "result": {"error": "no route"}},
                record(6, "mavroute", None), record(6, "ospf", 0.2)]
    direct = record(7, "mavroute", 0.01)
    direct["result"]["attacked"] = []               # nothing destroyed: not a recovery
    records += [direct, record(7, "babel", 3.5), record(7, "ospf", 0.01, path=(1, 3, 4))]
    text = table(records, ["mavroute", "babel", "ospf"])
    assert "| mavroute | 6/7 | 5/6 | 0.13 [0.11, 0.15] | 0.15 | 0.00 | 3.0 | 100 | nan |" in text
    assert "| babel | 6/7 | 6/6 |" in text and "| ospf | 6/7 | 6/6 |" in text
    assert "| babel - mavroute | 5 | +3.17 [+2.99, +3.35] | mavroute faster |" in text
    assert "| ospf - mavroute | 5 | +0.01 [-0.06, +0.08] | no difference |" in text
    assert "21 runs, 1 failed; namespaces left behind after them: 0" in text
    assert "- the path ran through no destroyed UAV: seed 7 mavroute, seed 7 ospf" in text
    assert "- failed: seed 6 babel: no route" in text
    assert "| babel - mavroute | 0 | n/a | no difference |" in text   # no packet counts here


def test_the_bench_counts_the_packets_lost_after_the_attack_cut_or_not():
    from tools.bench.testbed import lost_after_attack

    flow = {"sent": 400, "received": 378, "sent_before": 200, "delivery_before": 0.99}
    assert lost_after_attack({"flows": [flow], "attack_at_s": 10.0}) == 20.0
    older = dict(flow, sent_before=None)                 # from 10.0 s at 20 packets a second
    assert lost_after_attack({"flows": [older], "attack_at_s": 10.0}) == 20.0
    assert math.isnan(lost_after_attack({"error": "no route"}))


@needs_root
def test_the_next_start_removes_veth_ends_a_killed_build_left_in_the_root_namespace():
    from pyroute2 import IPRoute

    from mavroute.testbed import net

    dead = "3ffff0"                         # no such pid (pid_max is at most 0x400000)
    assert not os.path.exists(f"/proc/{int(dead, 16)}")
    a, b = net.temp_link_name(dead, 7, "a"), net.temp_link_name(dead, 7, "b")
    with IPRoute() as root:
        root.link("add", ifname=a, kind="veth", peer={"ifname": b})
    try:
        removed = net.remove_leftovers("mrzz")
        assert a in removed or b in removed
        assert _root_links(dead) == []
    finally:
        net.remove_temp_links(lambda run_id: run_id == dead)
