"""`mavroute experiment field`: the grid on a tiny swarm, its measures by hand, its attacks."""

from __future__ import annotations

import csv
import math
from dataclasses import asdict, replace

import numpy as np
import pytest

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
        assert len(r["victims"].split()) == (field.ATTACK_K if attacked else 0)
        if r["mode"] == "shortest_path":
            assert float(r["control_per_s"]) == 0
        else:
            assert float(r["control_per_s"]) > 0
    table = (tmp_path / "field.md").read_text()
    assert "**delivery ratio**" in table and "**recovery time" in table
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
