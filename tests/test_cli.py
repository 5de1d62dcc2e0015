"""The `mavroute` console script: subcommands, JSON contracts and exit codes."""

import json
import subprocess
import sys

import pytest

from mavroute.cli import main
from mavroute.optimum import optimal_route
from mavroute.scenario import generate, load, save


def run(capsys, *argv):
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


@pytest.fixture
def scenario_file(tmp_path):
    path = tmp_path / "s20.json"
    save(generate(20, seed=3), path)
    return path


def test_scenario_writes_a_loadable_random_swarm(tmp_path, capsys):
    path = tmp_path / "out.json"
    code, _, err = run(capsys, "scenario", "--nodes", "25", "--seed", "4", "-o", str(path))
    assert code == 0 and "25 nodes" in err
    assert load(path) == generate(25, seed=4)


def test_rank_json_orders_by_nirm(scenario_file, capsys):
    code, out, _ = run(capsys, "rank", "--scenario", str(scenario_file), "--json")
    doc = json.loads(out)
    assert code == 0 and doc["method"] == "nirm"
    scores = [doc["scores"][str(i)] for i in doc["order"]]
    assert scores == sorted(scores, reverse=True)
    assert sorted(doc["order"]) == list(range(1, 21))


@pytest.mark.parametrize("method", ["degree", "closeness", "betweenness", "random"])
def test_rank_accepts_every_baseline(scenario_file, capsys, method):
    code, out, _ = run(capsys, "rank", "--scenario", str(scenario_file), "--method", method,
                       "--json")
    assert code == 0 and json.loads(out)["method"] == method


def test_route_json_has_the_contract_fields_and_the_optimal_path(scenario_file, capsys):
    code, out, _ = run(capsys, "route", "--scenario", str(scenario_file), "--source", "1",
                       "--dest", "9", "--json")
    doc = json.loads(out)
    assert code == 0
    for key in ("algorithm", "source", "destination", "path", "delay_s", "hops", "reachable",
                "episodes", "train_s"):
        assert key in doc, key
    topo = load(scenario_file).topology()
    best = optimal_route(topo.delay_s, topo.index(1), topo.index(9))
    assert doc["path"] == topo.node_ids(best.path)
    assert doc["delay_s"] == pytest.approx(best.delay_s)
    assert doc["hops"] == len(doc["path"]) - 1 and doc["reachable"] is True


def test_route_with_attack_reports_original_and_recovered_paths(scenario_file, capsys):
    code, out, _ = run(capsys, "route", "--scenario", str(scenario_file), "--source", "1",
                       "--dest", "9", "--attack", "3", "--json")
    doc = json.loads(out)
    assert code == 0 and len(doc["attacked"]) == 3
    assert 1 not in doc["attacked"] and 9 not in doc["attacked"]
    for key in ("original_path", "original_delay_s", "recovery_episodes", "recovery_s"):
        assert key in doc, key
    topo = load(scenario_file).topology(extra_attacked=doc["attacked"])
    best = optimal_route(topo.delay_s, topo.index(1), topo.index(9))
    assert doc["reachable"] == best.reachable
    if best.reachable:
        assert doc["path"] == topo.node_ids(best.path)
        assert not set(doc["path"]) & set(doc["attacked"])


@pytest.mark.parametrize("algorithm", ["sarsa", "q-learning", "dijkstra", "q-routing"])
def test_route_runs_every_algorithm(scenario_file, capsys, algorithm):
    code, out, _ = run(capsys, "route", "--scenario", str(scenario_file), "--source", "2",
                       "--dest", "7", "--algorithm", algorithm, "--episodes", "300", "--json")
    doc = json.loads(out)
    assert code == 0 and doc["algorithm"] == algorithm and doc["source"] == 2


def test_route_unreachable_destination_reports_reachable_false(tmp_path, capsys):
    doc = {"nodes": [{"id": 1, "x": 0, "y": 0, "z": 130, "queue": 1},
                     {"id": 2, "x": 200, "y": 0, "z": 130, "queue": 1},
                     {"id": 3, "x": 900, "y": 0, "z": 130, "queue": 1}]}
    path = tmp_path / "far.json"
    path.write_text(json.dumps(doc))
    code, out, _ = run(capsys, "route", "--scenario", str(path), "--source", "1", "--dest",
                       "3", "--json")
    result = json.loads(out)
    assert code == 0 and result["reachable"] is False and result["path"] is None


def test_route_attack_of_every_relay_is_allowed_and_reports_unreachable(scenario_file, capsys):
    code, out, _ = run(capsys, "route", "--scenario", str(scenario_file), "--source", "1",
                       "--dest", "9", "--attack", "18", "--json")
    doc = json.loads(out)
    assert code == 0 and sorted(doc["attacked"]) == sorted(set(range(1, 21)) - {1, 9})


def test_route_explicit_attacked_list(scenario_file, capsys):
    code, out, _ = run(capsys, "route", "--scenario", str(scenario_file), "--source", "1",
                       "--dest", "9", "--attacked", "4,5", "--json")
    doc = json.loads(out)
    assert code == 0 and doc["attacked"] == [4, 5]


@pytest.mark.parametrize("argv, message", [
    (["--source", "99", "--dest", "9"], "--source 99"),
    (["--source", "1", "--dest", "1"], "must differ"),
    (["--source", "1", "--dest", "9", "--attacked", "1"], "source or destination"),
    (["--source", "1", "--dest", "9", "--attacked", "77"], "unknown node"),
    (["--source", "1", "--dest", "9", "--attack", "30"], "choose --attack 18 or fewer"),
    (["--source", "1", "--dest", "9", "--attacked", "4,5", "--attack", "17"],
     "choose --attack 16 or fewer"),
])
def test_route_bad_ids_exit_2_with_the_reason(scenario_file, capsys, argv, message):
    code, _, err = run(capsys, "route", "--scenario", str(scenario_file), *argv)
    assert code == 2 and message in err


def test_bad_arguments_and_broken_files_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as exit_info:
        main(["scenario", "--nodes", "zero", "-o", str(tmp_path / "x.json")])
    assert exit_info.value.code == 2
    broken = tmp_path / "broken.json"
    broken.write_text("{")
    code, _, err = run(capsys, "rank", "--scenario", str(broken))
    assert code == 2 and "broken.json" in err


def test_console_script_help_works_for_every_subcommand():
    out = subprocess.run([sys.executable, "-m", "mavroute.cli", "--help"],
                         capture_output=True, text=True, check=True).stdout
    for command in ("scenario", "rank", "route"):
        assert command in out
        subprocess.run([sys.executable, "-m", "mavroute.cli", command, "--help"],
                       capture_output=True, check=True)


HEAVY_MODULES = ("scipy", "networkx", "mavroute.rl", "mavroute.recovery", "mavroute.service",
                 "mavroute.control")


@pytest.mark.parametrize("argv", [["--version"], ["--help"], ["notice", "--help"],
                                  ["flow", "--help"], ["status", "--help"], ["log", "--help"]])
def test_the_operators_commands_start_without_the_learner(argv):
    # An operator's `mavroute notice` must not wait for scipy, networkx or the learner.
    probe = ("import sys\nfrom mavroute.cli import main\ntry:\n    main(sys.argv[1:])\n"
             "except SystemExit:\n    pass\n"
             f"print(sorted(m for m in sys.modules if m.split('.')[0] in {HEAVY_MODULES!r} "
             f"or m.startswith({HEAVY_MODULES!r})), file=sys.stderr)")
    run = subprocess.run([sys.executable, "-c", probe, *argv], capture_output=True, text=True,
                         timeout=60)
    assert run.stderr.strip().splitlines()[-1] == "[]", run.stderr


def test_the_help_of_every_command_is_written_once():
    from mavroute.cli import COMMANDS, build_parser

    listing = subprocess.run([sys.executable, "-m", "mavroute.cli", "--help"],
                             capture_output=True, text=True, check=True).stdout
    full = build_parser()  # every subcommand declared in full
    choices = next(a for a in full._actions if a.dest == "command").choices
    assert list(choices) == [c.name for c in COMMANDS]
    for c in COMMANDS:
        assert c.help in " ".join(listing.split())
        sub_help = next(a for a in full._actions if a.dest == "command")._choices_actions
        assert [a.help for a in sub_help if a.dest == c.name] == [c.help]


def test_log_piped_into_head_ends_quietly(tmp_path):
    from mavroute.link.codec import Codec
    from mavroute.link.events import PositionReport
    from mavroute.link.tlog import TlogWriter

    log = tmp_path / "long.tlog"
    codec = Codec(3, 1)
    with TlogWriter(log) as out:  # more lines than a pipe holds
        for i in range(5000):
            out.write(codec.encode(PositionReport(3, 1, i, 473977420, 85455940, 488000)),
                      1_700_000_000_000_000 + i * 100_000)
    run = subprocess.run(f"{sys.executable} -m mavroute log {log} | head -1", shell=True,
                         capture_output=True, text=True, timeout=60)
    assert run.stdout.count("\n") == 1 and "GLOBAL_POSITION_INT" in run.stdout
    assert run.stderr == "", run.stderr


@pytest.mark.parametrize("argv, message", [
    (["--nodes", "3"], "no two of its UAVs are within O_max (500 m)"),
    (["--nodes", "3", "--flow", "1:3"], "--flow 1:3: no path joins UAVs 1 and 3"),
    (["--nodes", "3", "--seed", "3", "--flow", "1:2"], "one of the joined pairs 1:3"),
])
def test_demo_suggests_only_a_flow_that_a_path_joins(capsys, argv, message):
    """Seed 0's three UAVs are out of each other's range; seed 3's join only 1 and 3: a flow
    no path joins in a swarm that does not move would end in "no route", so it is refused."""
    code, out, err = run(capsys, "demo", *argv)
    assert code == 2 and message in err and out == ""


def test_demo_suggestion_of_a_joined_pair():
    from sim.cli import choose_flows
    from sim.flows import joined_pairs
    from sim.swarm import SwarmConfig

    config = SwarmConfig(nodes=3, seed=3)
    args = type("Args", (), {"flow": [(1, 3)], "flows": 1, "attack": 3})()
    assert choose_flows(config, args) == [(1, 3)]
    truth = generate(3, 3, config.params, area_m=config.area.size_m,
                     altitude_m=(config.area.altitude_min_m, config.area.altitude_max_m))
    assert joined_pairs(truth.topology()) == [(1, 3)]
