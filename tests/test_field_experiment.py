"""`mavroute experiment field`: the grid on a tiny swarm, its measures by hand, its attacks."""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, replace

import numpy as np
import pytest

from mavroute.argtypes import UsageError
from mavroute.cli import main
from mavroute.experiments import field
from mavroute.experiments.common import RunConfig


def read_rows(path):
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


@pytest.mark.slow
def test_quick_grid_writes_every_mode_condition_and_seed(tmp_path):
    written = field.run(RunConfig("field", tmp_path, seeds=2, quick=True))
    assert [p.name for p in written] == ["field.csv", "field_summary.csv", "field.md",
                                         "field.png"]
    rows = read_rows(tmp_path / "field.csv")
    modes = [m for m in field.QUICK_MODES if m not in field.SERVICE_MODES or
             m in field.service_modes()]
    assert len(rows) == len(field.QUICK_GRID) * len(modes) * 2
    for r in rows:
        assert 0 <= float(r["delivery_ratio"]) <= 1
        assert int(r["delivered"]) <= int(r["created"]) and int(r["created"]) > 0
        attacked = r["attack"] != "none"
        assert math.isnan(float(r["recovery_s"])) != attacked
        assert (r["recovery_data_s"] == "nan") == (not attacked or r["cut_flows"] == "0")
        assert float(r["zero_load_optimum_s"]) > 0 and int(r["stranded"]) >= 0
        assert float(r["goodput_per_s"]) == pytest.approx(
            int(r["delivered"]) / (field.QUICK_TIMING.duration_s - field.QUICK_TIMING.warmup_s))
        assert len(r["victims"].split()) == (field.ATTACK_K if attacked else 0)
        per_s, bytes_per_s = float(r["control_per_s"]), float(r["control_bytes_per_s"])
        if r["mode"] == "shortest_path":
            assert per_s == 0 and bytes_per_s == 0
        else:   # MAVLink 2 frames and OLSR messages of 14 to 100 bytes
            assert per_s > 0 and 14 * per_s < bytes_per_s < 100 * per_s
    table = (tmp_path / "field.md").read_text()
    assert "**delivery ratio**" in table and "**recovery in the data plane" in table
    assert "paired difference from link_state" in table and "2 seeds" in table
    assert (tmp_path / "field.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_two_modes_on_one_seed_see_the_same_swarm_flows_and_arrivals():
    cond, timing = asdict(field.BASE), asdict(field.QUICK_TIMING)
    a = field.run_one("shortest_path", 3, cond, timing, 10, 3)
    b = field.run_one("link_state", 3, cond, timing, 10, 3)
    assert a["created"] == b["created"]
    assert field.swarm(3, 10, 3)[1] == field.swarm(3, 10, 3)[1]


def test_arrivals_are_poisson_at_the_offered_load_and_sorted():
    flows = [(0, 1), (2, 3), (4, 5)]
    times, which = field.arrivals(flows, 300.0, 20.0, seed=0)
    assert np.all(np.diff(times) >= 0) and times[-1] < 20.0
    assert len(times) == pytest.approx(300 * 20, rel=0.05)
    assert np.bincount(which).tolist() == pytest.approx([2000] * 3, rel=0.1)


def test_recovery_by_hand():
    # flow 0: packets every 0.1 s from t = 10; lost until 10.5, then all delivered
    created = np.round(np.arange(10.0, 14.0, 0.1), 6)
    delivered = created >= 10.5
    flow_of = np.zeros(len(created), dtype=int)
    got, never = field.recovery(created, flow_of, delivered, [(0, 1)], 10.0, 14.0, [True])
    assert (got, never) == (pytest.approx(0.5), 0)
    # never delivered again: the rest of the run, counted as unrecovered
    got, never = field.recovery(created, flow_of, np.zeros_like(delivered), [(0, 1)], 10.0,
                                14.0, [True])
    assert (got, never) == (pytest.approx(4.0), 1)
    # a flow the attack cut from the graph is left out
    assert field.recovery(created, flow_of, np.zeros_like(delivered), [(0, 1)], 10.0, 14.0,
                          [False]) == (0.0, 0)
    # one packet through at 10.2 is not a recovery: its window [10.2, 11.2) has 3 of 10
    delivered = (created >= 11.0) | (np.abs(created - 10.2) < 1e-9)
    got, _ = field.recovery(created, flow_of, delivered, [(0, 1)], 10.0, 14.0, [True])
    assert got == pytest.approx(1.0)


def test_relays_attack_hits_a_relay_of_the_current_path():
    from sim.modes import ShortestPath
    from sim.world import FieldWorld, FixedLinks

    # 0 - 1 - 2 - 3 and a longer way 0 - 4 - 5 - 6 - 3; the flow 0 -> 3 runs over 1 and 2
    links = FixedLinks(7, [(0, 1), (1, 2), (2, 3), (0, 4), (4, 5), (5, 6), (6, 3)])
    links.positions_m = np.zeros((7, 3))
    world = FieldWorld(links, ShortestPath(metric="hops"))
    relays = field.current_path(world.mode, 0, 3, 0.0, 7)
    assert relays == [0, 1, 2, 3]


@pytest.mark.slow
def test_cli_runs_the_quick_grid(tmp_path, capsys):
    assert main(["experiment", "field", "--quick", "--seeds", "1", "--jobs", "1",
                 "--out", str(tmp_path)]) == 0
    out = capsys.readouterr().out.split()
    assert str(tmp_path / "field.csv") in out and str(tmp_path / "field.png") in out


def test_unknown_attack_or_mode_is_refused():
    with pytest.raises(ValueError):
        field.make_mode("dijkstra", [(0, 1)], field.network())
    with pytest.raises(ValueError):
        field.schedule_attack(None, "nuclear", 1.0, [], field.network(), [])


def test_grids_vary_one_factor_at_a_time_around_the_base():
    for grid in (field.DEFAULT_GRID, field.FULL_GRID):
        assert grid[0] == field.BASE and len(set(grid)) == len(grid)
        for c in grid[1:]:
            changed = [k for k, v in asdict(c).items() if asdict(field.BASE)[k] != v]
            assert len(changed) == 1
    assert {c.speed_mps for c in field.FULL_GRID} == set(field.SPEEDS_MPS)
    assert {c.attack for c in field.FULL_GRID} == set(field.ATTACKS)
    assert replace(field.BASE, load="light") in field.DEFAULT_GRID


class _Delivery:
    def __init__(self, packet_id, delivered_s, path):
        self.packet_id, self.delivered_s, self.path = packet_id, delivered_s, tuple(path)


def test_data_plane_recovery_by_hand():
    # flow 0 (0 -> 3) every 0.1 s from t = 10; struck at 10.0, its relay 1 destroyed
    created = np.round(np.arange(10.0, 14.0, 0.1), 6)
    flow_of = np.zeros(len(created), dtype=int)
    deliveries = [_Delivery(0, 10.02, [0, 1, 3])]           # crossed 1 before the strike
    deliveries += [_Delivery(k, created[k] + 0.03, [0, 2, 3]) for k in range(7, len(created))]
    delivered = np.zeros(len(created), dtype=bool)
    delivered[[d.packet_id for d in deliveries]] = True
    strikes = [(10.0, [1], [0])]
    mean, lost, cut, never = field.data_plane_recovery(deliveries, created, flow_of, delivered,
                                                       strikes, 14.0, [True])
    # the first delivery over a path without 1: packet 7, created 10.7, delivered 10.73
    assert (mean, lost, cut, never) == (pytest.approx(0.73), 6, 1, 0)   # packets 1..6 lost
    # never again: the rest of the run, unrecovered; a disconnected flow is left out
    assert field.data_plane_recovery(deliveries[:1], created, flow_of, delivered & False,
                                     strikes, 14.0, [True])[::2] == (pytest.approx(4.0), 1)
    assert field.data_plane_recovery(deliveries, created, flow_of, delivered, strikes, 14.0,
                                     [False])[2] == 0
    # no cut flow: no recovery time
    assert math.isnan(field.data_plane_recovery(deliveries, created, flow_of, delivered,
                                                [(10.0, [1], [])], 14.0, [True])[0])


def test_attack_times_are_random_per_seed_and_the_same_for_every_mode():
    tm = field.TIMING
    times = [field.attack_time_s(seed, tm) for seed in range(40)]
    assert all(tm.attack_s <= t < tm.attack_s + field.ATTACK_SPREAD_S for t in times)
    assert np.ptp(times) > 0.8 * field.ATTACK_SPREAD_S      # spread over the hello interval
    cond = asdict(replace(field.BASE, attack="static"))
    timing = asdict(field.QUICK_TIMING)
    a = field.run_one("shortest_path", 4, cond, timing, 10, 3)
    b = field.run_one("link_state", 4, cond, timing, 10, 3)
    assert a["attack_s"] == b["attack_s"] == field.attack_time_s(4, field.QUICK_TIMING)


def diamond_world(mode, control_loss):
    """A static 4-UAV diamond (0 and 3 linked through 1 or 2) flown by ``mode``, with a
    control channel of 10 ms latency and ``control_loss``, no data loss."""
    from sim.control import ControlConfig
    from sim.loss import LossModel
    from sim.mobility import RandomWaypoint
    from sim.world import FieldConfig, FieldWorld, RadioLinks

    positions = [[0, 0, 130], [300, 200, 130], [300, -250, 130], [600, 0, 130]]
    return FieldWorld(RadioLinks(RandomWaypoint(positions, 0.0, np.random.default_rng(0)),
                                 loss=LossModel(enabled=False)), mode,
                      FieldConfig(telemetry_period_s=0.5,
                                  control=ControlConfig(latency_s=0.01, loss=control_loss)),
                      seed=3)


def test_a_lost_notice_is_sent_again_until_its_ack_arrives():
    from sim.learner_modes import LearnerMode

    mode = LearnerMode([(0, 3)])
    world = diamond_world(mode, control_loss=0.5)
    world.run_until(1.5)
    field.notify(world, [1], 1.5)
    world.run_until(7.0)
    sent, lost = world.control.sent, world.control.lost
    assert mode.attacked == {1}
    # every send but the last went unanswered (the notice or its ACK lost)
    assert sent["notice"] >= 2 and sent["ack"] >= 1         # seed 3: 4 sends, 1 ACK back
    assert sent["notice"] - lost["notice"] == sent["ack"]
    assert sent["ack"] - lost["ack"] == 1 or sent["notice"] == 10  # acked, or gave up at 5 s


def test_modes_and_conditions_are_selected_by_name(tmp_path):
    assert field.select("link_state,q_routing", field.MODES, str, "mode") == ["link_state",
                                                                             "q_routing"]
    names = [field.condition_name(c) for c in field.FULL_GRID]
    assert names[0] == "base" and "load light" in names and "attack static" in names
    picked = field.select("base,attack static", field.FULL_GRID, field.condition_name, "c")
    assert picked == [field.BASE, replace(field.BASE, attack="static")]
    with pytest.raises(UsageError, match="unknown mode 'dijkstra'"):
        field.select("dijkstra", field.MODES, str, "mode")
    rows = field.run(RunConfig("field", tmp_path, seeds=1, quick=True,
                               variant={"modes": "shortest_path", "conditions": "base"}))
    got = read_rows(tmp_path / "field.csv")
    assert [(r["mode"], r["attack"]) for r in got] == [("shortest_path", "none")]


def test_q_routing_runs_as_published_and_from_zero_load_delays():
    params = field.network()
    assert field.make_mode("q_routing", [(0, 1)], params).config.initial == "constant"
    zero = field.make_mode("q_routing_zero_load", [(0, 1)], params)
    assert zero.config.initial == "zero_load" and zero.hello_interval_s == field.HELLO_INTERVAL_S


def test_paired_differences_say_no_difference_when_the_interval_covers_zero():
    base = field.BASE
    rows = [{"mode": m, "seed": k, **asdict(base), "over_zero_load": v}
            for k in range(20) for m, v in (("link_state", 0.1 + 0.01 * k),
                                             ("a", 0.1 + 0.01 * k + 0.05),
                                             ("b", 0.1 + 0.01 * k + (0.05 if k % 2 else -0.05)))]
    worse = field.paired(rows, "over_zero_load", "a", "link_state", base)
    assert worse.mean == pytest.approx(0.05) and worse.excludes_zero
    level = field.paired(rows, "over_zero_load", "b", "link_state", base)
    assert not level.excludes_zero


def test_the_union_of_two_subset_runs_renders_as_one_run(tmp_path):
    from mavroute.experiments import field_union

    for mode, cond in (("shortest_path", "base"), ("link_state", "attack static")):
        field.run(RunConfig("field", tmp_path / mode, seeds=2, quick=True,
                            variant={"modes": mode, "conditions": cond}))
    rows = field_union.rows_of([tmp_path / "shortest_path", tmp_path / "link_state"])
    assert sorted((r["mode"], r["attack"], r["seed"]) for r in rows) == [
        ("link_state", "static", 0), ("link_state", "static", 1),
        ("shortest_path", "none", 0), ("shortest_path", "none", 1)]
    assert field_union.main([str(tmp_path / "both"), str(tmp_path / "shortest_path"),
                             str(tmp_path / "link_state")]) == 0
    table = (tmp_path / "both" / "field.md").read_text()
    assert "SP = shortest_path; LS = link_state" in table
    assert "| base | " in table and "| attack static | " in table
    assert len(read_rows(tmp_path / "both" / "field.csv")) == 4
    with pytest.raises(FileNotFoundError):
        field_union.rows_of([tmp_path / "nothing"])


def test_control_bytes_are_billed_per_message_by_every_mode():
    from sim.control import Q_REPLY_BYTES, advertisement_bytes, hello_bytes, mavlink_bytes

    assert (hello_bytes(0), hello_bytes(3), advertisement_bytes(3), Q_REPLY_BYTES) == \
        (24, 36, 36, 24)                         # RFC 3626 IPv4 sizes (sim/control.py)
    assert 20 <= mavlink_bytes("fix") <= 42 and 12 < mavlink_bytes("queue") <= 18
    cond, timing = asdict(field.BASE), asdict(field.QUICK_TIMING)
    for mode in ("link_state", "q_routing", "sarsa-lambda-tuned", "service_model"):
        row = field.run_one(mode, 1, cond, timing, 10, 3)
        per_message = row["control_bytes_per_s"] / row["control_per_s"]
        assert 14 < per_message < 60, (mode, per_message)


def test_multipath_and_single_path_are_paired_in_their_own_table():
    heavy = replace(field.BASE, load="heavy")
    rows = []
    for seed in range(4):
        for mode, delivery in (("service_model", 0.95 + 0.01 * seed),
                               ("service_model_paths1", 0.93 + 0.01 * seed)):
            row = {"mode": mode, "seed": seed, **asdict(heavy)}
            row.update({v: 1.0 for v in field.VALUES}, delivery_ratio=delivery)
            rows.append(row)
    table = field.markdown(field.summarise_t(rows), [heavy],
                           ["service_model", "service_model_paths1"], rows)
    line = next(x for x in table.splitlines() if x.startswith("| load heavy")
                and "+0.020" in x)
    assert "+0.020 [+0.020, +0.020] better" in line
    assert "paired difference svc-m - svc-m1" in table


def test_the_service_modes_notice_and_its_ack_are_each_counted_once():
    from sim.service_mode import ServiceMode

    mode = ServiceMode(flows=[(0, 3)])
    world = diamond_world(mode, control_loss=0.0)
    world.run_until(1.5)
    field.notify(world, [1], 1.5)
    world.run_until(4.0)
    sent = world.control.sent
    assert sent["notice"] == 1 and sent["ack"] == 1
    # every message once: the fixes (the world's telemetry) and what crossed the channel
    assert mode.control_messages == mode.messages["fix"] + sum(sent.values())
