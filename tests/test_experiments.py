"""Smoke tests of ``mavroute experiment NAME --quick``: the CSV columns and rows, the PNGs, and
the framework pieces the experiments rely on."""

import csv
import shutil
from pathlib import Path

import numpy as np
import pytest

from mavroute import importance, scenario
from mavroute.cli import main
from mavroute.experiments import (EXPERIMENTS, delay_nodes, hops, load, report, robustness,
                                  training_curves)
from mavroute.experiments.common import RunConfig, parallel_map, random_flows, summarise
from mavroute.experiments.learners import ALGORITHMS, routable_flows, score
from mavroute.optimum import optimal_route


def read_csv(path: Path) -> tuple[list[str], list[dict]]:
    with path.open(newline="") as f:
        reader = csv.DictReader(f)
        return list(reader.fieldnames), list(reader)


def assert_png(path: Path) -> None:
    assert path.exists(), path
    assert path.stat().st_size > 1000, f"{path} is suspiciously small"
    assert path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def run_quick(name: str, out: Path, seeds: int = 2, presets=("paper", "default")) -> list[Path]:
    return load(name).run(RunConfig(name, out, seeds, presets, quick=True))


QUICK_SEEDS = 2


@pytest.fixture(scope="module")
def quick_runs(tmp_path_factory) -> Path:
    """Every experiment run once with --quick and 2 seeds, into ``<root>/<name>/``."""
    root = tmp_path_factory.mktemp("experiments")
    for name in EXPERIMENTS:
        run_quick(name, root / name, seeds=QUICK_SEEDS)
    return root


# --- framework ---------------------------------------------------------------------------

def test_random_flows_only_pair_connected_nodes():
    links = np.zeros((5, 5), dtype=bool)
    links[0, 1] = links[1, 0] = True            # component {0, 1}
    links[2, 3] = links[3, 2] = True            # component {2, 3}; node 4 alone
    flows = random_flows(links, 50, np.random.default_rng(0))
    assert len(flows) == 50
    assert set(flows) <= {(0, 1), (1, 0), (2, 3), (3, 2)}


def test_summarise_ignores_nan_and_counts_the_rest():
    rows = [{"g": "a", "v": 1.0}, {"g": "a", "v": 3.0}, {"g": "a", "v": float("nan")},
            {"g": "b", "v": 5.0}]
    a, b = summarise(rows, ["g"], ["v"])
    assert (a["g"], a["v_mean"], a["v_std"], a["v_n"]) == ("a", 2.0, 1.0, 2)
    assert (b["v_mean"], b["v_n"]) == (5.0, 1)


def test_unknown_experiment_name_is_a_key_error_naming_the_choices():
    with pytest.raises(KeyError, match="robustness"):
        load("fig-9")


# --- robustness --------------------------------------------------------------------------

def test_attack_metrics_on_a_path_graph_cut_in_the_middle():
    # 0 - 1 - 2 - 3 - 4; destroying 2 leaves {0, 1} and {3, 4}.
    links = np.zeros((5, 5), dtype=bool)
    for i in range(4):
        links[i, i + 1] = links[i + 1, i] = True
    flows = [(0, 1), (0, 4), (2, 3), (3, 4)]
    m = robustness.attack_metrics(links, [2], flows)
    assert m["lcc_fraction"] == pytest.approx(2 / 5)
    assert m["flows_routable_fraction"] == pytest.approx(2 / 4)      # 0-1 and 3-4
    assert m["alive_flows_routable_fraction"] == pytest.approx(2 / 3)  # 2-3 lost its endpoint


@pytest.mark.slow
def test_robustness_quick_writes_every_ranking_mode_and_fraction(quick_runs):
    out = quick_runs / "robustness"
    columns, rows = read_csv(out / "robustness.csv")
    assert columns == robustness.COLUMNS
    per_seed = len(importance.METHODS) * len(robustness.MODES) * len(robustness.ATTACKED_FRACTIONS)
    assert len(rows) == 2 * per_seed * len(robustness.NODES_QUICK)
    assert {r["method"] for r in rows} == set(importance.METHODS)
    assert {r["mode"] for r in rows} == {"static", "sequential"}
    for r in rows:
        assert 0.0 <= float(r["lcc_fraction"]) <= 1.0
        if float(r["attacked_fraction"]) == 0.0:
            assert float(r["flows_routable_fraction"]) == 1.0   # flows are connected pairs
    _, summary = read_csv(out / "robustness_summary.csv")
    assert len(summary) == per_seed * len(robustness.NODES_QUICK)
    for n in robustness.NODES_QUICK:
        assert_png(out / f"robustness_n{n}.png")


def test_every_registered_experiment_module_has_the_contract():
    for name in EXPERIMENTS:
        module = load(name)
        assert module.NAME == name
        assert module.DESCRIPTION and callable(module.run)


# --- learner experiments -----------------------------------------------------------------

def test_score_of_the_dijkstra_path_is_optimal_and_of_no_path_is_not_found():
    topo = scenario.generate(15, seed=3).topology()
    best = optimal_route(topo.delay_s, 0, 5)
    sc = score(topo, 0, 5, best.path, best.delay_s)
    assert (sc["found"], sc["optimal"], sc["gap"]) == (1, 1, 0.0)
    assert sc["distance_m"] == pytest.approx(sc["optimal_distance_m"]) and sc["distance_m"] > 0
    lost = score(topo, 0, 5, None, float("inf"))
    assert (lost["found"], lost["optimal"]) == (0, 0) and np.isnan(lost["gap"])


def test_routable_flows_spare_the_endpoints_and_survive_their_attack():
    topo = scenario.generate(20, seed=1).topology()
    flows = routable_flows(topo, 5, 3, np.random.default_rng(0))
    assert len(flows) == 5
    for s, d, attacked in flows:
        assert len(attacked) == 3
        assert topo.ids[s] not in attacked and topo.ids[d] not in attacked
        assert attacked == importance.attack_order(topo.graph(), 3, "nirm",
                                                   protected={topo.ids[s], topo.ids[d]})
        assert optimal_route(topo.with_attacked(attacked).delay_s, s, d).reachable


def _square(x, y):
    return x * x + y


def test_parallel_map_keeps_task_order_and_matches_serial():
    tasks = [(k, 1) for k in range(6)]
    assert parallel_map(_square, tasks, jobs=2) == parallel_map(_square, tasks, jobs=1) == [
        k * k + 1 for k in range(6)]


@pytest.mark.slow
@pytest.mark.parametrize("name", ["reward-episodes", "steps-episodes"])
def test_training_curve_experiments_quick(quick_runs, name):
    seeds, out = QUICK_SEEDS, quick_runs / name
    presets = ("paper", "default")
    columns, curve = read_csv(out / f"{name}_curve.csv")
    assert columns == training_curves.CURVE_COLUMNS
    episodes = training_curves.QUICK["episodes"]
    assert len(curve) == sum(2 * episodes[p] for p in presets) * len(ALGORITHMS)
    for row in curve:
        assert float(row["return_mean"]) < 0           # every hop costs delay
        assert float(row["steps_mean"]) >= 1
    _, runs = read_csv(out / f"{name}_runs.csv")
    flows = training_curves.QUICK["flows_per_seed"] * seeds
    assert len(runs) == flows * len(presets) * len(ALGORITHMS) * 2   # two phases
    assert {r["phase"] for r in runs} == {"before", "after"}
    assert all(len(r["attacked"].split()) == training_curves.ATTACK_NODES for r in runs)
    _, summary = read_csv(out / f"{name}_summary.csv")
    assert len(summary) == len(presets) * len(ALGORITHMS) * 2
    assert "late_steps_std_mean" in summary[0] and "gap_max" in summary[0]
    assert_png(out / f"{name}.png")


@pytest.mark.slow
def test_delay_nodes_quick(quick_runs):
    out = quick_runs / "delay-nodes"
    columns, rows = read_csv(out / "delay-nodes.csv")
    assert columns == delay_nodes.COLUMNS
    sizes = delay_nodes.NODES_QUICK
    expected = sum(len(sizes[p]) for p in ("paper", "default")) * QUICK_SEEDS * \
        delay_nodes.QUICK_FLOWS * len(ALGORITHMS) * 2
    assert len(rows) == expected
    for r in rows:
        assert float(r["optimal_delay_s"]) > 0
        if r["found"] == "1":
            assert float(r["gap"]) >= -1e-9                # nothing beats Dijkstra
            assert float(r["delay_s"]) >= float(r["optimal_delay_s"]) * (1 - 1e-9)
        n = int(r["n_nodes"])
        assert len(r["attacked"].split()) == delay_nodes.attack_nodes(n)
    _, by_n = read_csv(out / "delay-nodes_by_n.csv")
    assert {int(r["n_nodes"]) for r in by_n} == set(sizes["paper"]) | set(sizes["default"])
    assert_png(out / "delay-nodes.png")


@pytest.mark.slow
def test_hops_quick(quick_runs):
    out = quick_runs / "hops"
    columns, rows = read_csv(out / "hops.csv")
    assert columns == hops.COLUMNS
    assert len(rows) == 2 * QUICK_SEEDS * hops.QUICK["flows_per_seed"] * len(ALGORITHMS)
    for r in rows:
        assert int(r["train_steps"]) >= int(r["episodes"]) >= 1
        assert int(r["optimal_hops"]) >= 1
    _, by_hops = read_csv(out / "hops_by_hops.csv")
    assert {r["optimal_hops"] for r in by_hops} == {r["optimal_hops"] for r in rows}
    assert_png(out / "hops.png")


def test_experiments_are_deterministic_for_a_seed(tmp_path):
    run_quick("hops", tmp_path / "a", seeds=1, presets=("default",))
    run_quick("hops", tmp_path / "b", seeds=1, presets=("default",))
    drop_time = lambda rows: [{k: v for k, v in r.items() if k != "train_s"} for r in rows]
    assert drop_time(read_csv(tmp_path / "a" / "hops.csv")[1]) == drop_time(
        read_csv(tmp_path / "b" / "hops.csv")[1])


@pytest.mark.slow
def test_report_renders_one_table_row_per_summary_row(quick_runs, capsys):
    assert report.main([str(quick_runs)]) == 0
    text = capsys.readouterr().out
    # Only the variants (out/variants/..., run by `make figures`) are missing here.
    assert all("/variants/" in line for line in text.splitlines() if "not run" in line)
    assert "Fig. 3 (delay-nodes)" in text and "not run" not in text.split("### Fig. 3 (")[1][:300]
    sections = {part.split("\n", 1)[0]: part for part in text.split("### ")[1:]}

    def data_rows(title_start: str) -> int:
        (part,) = [v for k, v in sections.items() if k.startswith(title_start)]
        return sum(line.startswith("| ") for line in part.splitlines()) - 2  # header, rule

    fig2 = read_csv(quick_runs / "reward-episodes" / "reward-episodes_summary.csv")[1]
    fig4 = read_csv(quick_runs / "hops" / "hops_by_hops.csv")[1]
    assert data_rows("Fig. 2 (") == len(fig2)
    assert data_rows("Fig. 4 (") == len(fig4)
    assert data_rows("Fig. 3, recovered paths by N, paper") == len(delay_nodes.NODES_QUICK["paper"])


# --- command line ------------------------------------------------------------------------

def test_cli_exits_2_on_an_unknown_experiment_name(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "fig-9", "--quick"])
    assert exc.value.code == 2
    assert "fig-9" in capsys.readouterr().err


def test_cli_exits_2_on_zero_seeds(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["experiment", "robustness", "--seeds", "0"])
    assert exc.value.code == 2


def test_cli_runs_an_experiment_and_prints_the_files_it_wrote(tmp_path, capsys):
    code = main(["experiment", "robustness", "--quick", "--seeds", "1", "--jobs", "1",
                 "--out", str(tmp_path)])
    out = capsys.readouterr()
    assert code == 0
    printed = [Path(line) for line in out.out.split()]
    assert tmp_path / "robustness.csv" in printed
    assert all(p.exists() for p in printed)
    assert "wrote" in out.err


@pytest.mark.slow
def test_report_write_replaces_only_the_marked_sections_and_copies_figures(quick_runs,
                                                                            tmp_path):
    doc = tmp_path / "docs" / "RESULTS.md"
    doc.parent.mkdir()
    doc.write_text("intro, kept\n<!-- report:fig4 -->\nstale table\n<!-- /report:fig4 -->\n"
                   "outro, kept\n")
    assert report.main([str(quick_runs), "--write", str(doc)]) == 0
    text = doc.read_text()
    assert "stale table" not in text and "intro, kept" in text and "outro, kept" in text
    assert "| preset | optimal hops |" in text
    assert (tmp_path / "docs" / "figures" / "hops.png").exists()


# --- honest statistics -------------------------------------------------------------------

def columns_ending(row: dict, suffixes) -> list[str]:
    return [k for k in row if k.endswith(tuple(suffixes))]


@pytest.mark.slow
def test_every_band_lies_within_the_physical_range(quick_runs):
    """Returns <= 0, steps >= 0, delays and distances >= 0: bands are quantiles or bootstrap
    CIs of the mean, which stay within the data, never mean +/- std."""
    for name in ("reward-episodes", "steps-episodes"):
        _, curve = read_csv(quick_runs / name / f"{name}_curve.csv")
        for r in curve:
            if r["runs"] == "0":
                continue
            assert float(r["return_q75"]) <= 0 and float(r["return_q25"]) <= 0
            assert float(r["steps_q25"]) >= 0 and float(r["steps_q75"]) >= 0
            assert float(r["return_q25"]) <= float(r["return_median"]) <= float(r["return_q75"])
            assert 0 <= float(r["steps_cut_off_share"]) <= 1
    _, by_n = read_csv(quick_runs / "delay-nodes" / "delay-nodes_by_n.csv")
    for r in by_n:
        for value in ("delay_s", "optimal_delay_s", "episodes"):
            lo, hi = r[f"{value}_ci_lo"], r[f"{value}_ci_hi"]
            if lo != "nan":
                assert 0 <= float(lo) <= float(r[f"{value}_mean"]) <= float(hi)
    _, by_hops = read_csv(quick_runs / "hops" / "hops_by_hops.csv")
    _, steps = read_csv(quick_runs / "hops" / "hops_steps.csv")
    for r in by_hops:
        assert 0 <= float(r["distance_m_ci_lo"]) <= float(r["distance_m_ci_hi"])
    for r in steps:
        assert 0 <= float(r["train_steps_q25"]) <= float(r["train_steps_q75"])
    _, rob = read_csv(quick_runs / "robustness" / "robustness_summary.csv")
    for r in rob:
        assert 0 <= float(r["lcc_fraction_ci_lo"]) <= float(r["lcc_fraction_ci_hi"]) <= 1
    for path in quick_runs.glob("*/*.csv"):
        assert not any(c.endswith("_std") and c not in ("late_steps_std",)
                       for c in read_csv(path)[0] if "summary" not in path.name), path


def test_bootstrap_ci_is_seeded_and_within_the_data():
    from mavroute.experiments.common import bootstrap_mean_ci
    x = np.random.default_rng(3).exponential(1.0, size=50)
    lo, hi = bootstrap_mean_ci(x)
    assert (lo, hi) == bootstrap_mean_ci(x)
    assert x.min() <= lo < x.mean() < hi <= x.max()
    assert bootstrap_mean_ci([]) != bootstrap_mean_ci([])  # NaNs


@pytest.mark.slow
def test_recovered_rows_count_only_flows_the_attack_cut(quick_runs):
    _, rows = read_csv(quick_runs / "delay-nodes" / "delay-nodes.csv")
    _, by_n = read_csv(quick_runs / "delay-nodes" / "delay-nodes_by_n.csv")
    for r in by_n:
        if r["phase"] != "recovered":
            continue
        cut = [x for x in rows if (x["preset"], x["n_nodes"], x["algorithm"], x["phase"], x["cut"])
               == (r["preset"], r["n_nodes"], r["algorithm"], "recovered", "1")]
        assert int(r["optimal_delay_s_n"]) == len(cut) > 0
    _, runs = read_csv(quick_runs / "reward-episodes" / "reward-episodes_runs.csv")
    _, summary = read_csv(quick_runs / "reward-episodes" / "reward-episodes_summary.csv")
    for r in summary:
        mine = [x for x in runs if (x["preset"], x["algorithm"], x["phase"])
                == (r["preset"], r["algorithm"], r["phase"])
                and (r["phase"] == "before" or x["cut"] == "1")]
        assert int(r["gap_n"]) == len(mine)


def test_the_attack_on_the_relays_always_cuts_the_flow():
    from mavroute.experiments.learners import flow_attack, flow_cut
    topo = scenario.generate(30, seed=4).topology()
    flows = routable_flows(topo, 6, 2, np.random.default_rng(4), attack="relays")
    assert flows
    for s, d, attacked in flows:
        path = optimal_route(topo.delay_s, s, d).path
        assert set(attacked) <= set(topo.node_ids(path[1:-1]))
        assert flow_cut(topo, s, d, attacked)
        assert attacked == flow_attack(topo, s, d, 2, "relays")


@pytest.mark.slow
def test_hops_marks_the_flows_the_budget_cut_off(quick_runs):
    _, rows = read_csv(quick_runs / "hops" / "hops.csv")
    assert all(int(r["censored"]) == 1 - int(r["converged"]) for r in rows)
    _, steps = read_csv(quick_runs / "hops" / "hops_steps.csv")
    assert {r["censored"] for r in steps} <= {"0", "1"}
    assert sum(int(r["train_steps_n"]) for r in steps) == len(rows)


@pytest.mark.slow
def test_delay_nodes_pairs_learners_on_the_same_flows(quick_runs):
    columns, paired = read_csv(quick_runs / "delay-nodes" / "delay-nodes_paired.csv")
    assert columns == delay_nodes.PAIRED_COLUMNS
    assert len(paired) == 2 * 2 * 3          # presets x phases x pairs
    for r in paired:
        if r["flows"] != "0":
            assert float(r["gap_diff_ci_lo"]) <= float(r["gap_diff_mean"]) <= float(
                r["gap_diff_ci_hi"])
            assert int(r["first_better"]) + int(r["second_better"]) <= int(r["flows"])


# --- variants ----------------------------------------------------------------------------

def test_variant_swarms():
    from mavroute.experiments.learners import swarm
    paper = swarm(80, 1)
    assert np.array_equal(paper.delay_s, scenario.generate(80, 1).topology().delay_s)
    dense = swarm(80, 1, {"density": "constant"})
    assert np.ptp(dense.positions_m[:, 0]) > 1000      # the square grew: side 2 km
    grown = swarm(80, 1, {"queues": "grow"})
    assert grown.queue_packets.max() > 5
    bounded = swarm(80, 1, {"t_max_us": 100.0})
    assert np.all(bounded.delay_s[bounded.links] <= 100e-6)
    assert bounded.links.sum() < paper.links.sum()
    assert swarm(300, 1).n == 300                        # past 254, in memory


def test_cli_variant_flags_reach_the_run(tmp_path, monkeypatch):
    import mavroute.experiments.cli as experiments_cli
    seen = {}

    class Fake:
        @staticmethod
        def run(config):
            seen["config"] = config
            return []

    monkeypatch.setattr(experiments_cli, "load", lambda name: Fake)
    assert main(["experiment", "delay-nodes", "--out", str(tmp_path), "--epsilon", "0.1",
                 "--density", "constant", "--nodes", "50,1000", "--attack", "relays",
                 "--budget", "7", "--t-max-us", "150", "--workers", "2"]) == 0
    config = seen["config"]
    assert config.variant == {"attack": "relays", "density": "constant", "budget": 7,
                              "epsilon": 0.1, "t_max_us": 150.0, "nodes": [50, 1000]}
    assert config.workers == 2 and config.backend.uses_dask


def test_cli_traces_flag_is_recorded_only_when_it_changes_the_reading(tmp_path, monkeypatch):
    import mavroute.experiments.cli as experiments_cli
    seen = []

    class Fake:
        @staticmethod
        def run(config):
            seen.append(config.variant)
            return []

    monkeypatch.setattr(experiments_cli, "load", lambda name: Fake)
    for kind in ("replacing", "accumulating"):
        assert main(["experiment", "hops", "--out", str(tmp_path), "--traces", kind]) == 0
    assert seen == [{"traces": "replacing"}, {}]   # accumulating is (20), both presets'


@pytest.mark.slow
def test_traces_variant_changes_only_sarsa_lambda_and_reports_paired(quick_runs, tmp_path):
    """hops and reward-episodes with --traces replacing: Sarsa and Q-learning rows equal the
    accumulating run's (they have no traces); the report pairs Sarsa(lambda) on the same
    flows and runs."""
    root = tmp_path / "out"
    shutil.copytree(quick_runs / "hops", root / "hops")
    shutil.copytree(quick_runs / "reward-episodes", root / "reward-episodes")
    for name in ("hops", "reward-episodes"):
        load(name).run(RunConfig(name, root / "variants" / "traces" / name, QUICK_SEEDS,
                                 quick=True, variant={"traces": "replacing"}))
    drop = lambda rows: [{k: v for k, v in r.items() if k != "train_s"} for r in rows
                         if r["algorithm"] != "sarsa-lambda"]
    for name, csv_name in (("hops", "hops.csv"), ("reward-episodes", "reward-episodes_runs.csv")):
        assert drop(read_csv(root / name / csv_name)[1]) == drop(
            read_csv(root / "variants" / "traces" / name / csv_name)[1])
    tables = report.render_all(root, only=["traces-fig2", "traces-fig4"])
    assert set(tables) == {"traces-fig2", "traces-fig4"}
    hops_groups = {(r["preset"], r["optimal_hops"]) for r in read_csv(root / "hops" / "hops.csv")[1]}
    assert sum(line.startswith("| ") for line in tables["traces-fig4"].splitlines()) - 2 == \
        len(hops_groups)
    assert "replacing - accumulating" in tables["traces-fig2"]
    assert "not run" not in tables["traces-fig2"] + tables["traces-fig4"]


@pytest.mark.slow
def test_report_only_writes_the_sections_asked_for(quick_runs, tmp_path):
    doc = tmp_path / "docs" / "RESULTS.md"
    doc.parent.mkdir()
    doc.write_text("<!-- report:fig4 -->\nkept\n<!-- /report:fig4 -->\n"
                   "<!-- report:fig3-paired -->\nstale\n<!-- /report:fig3-paired -->\n")
    assert report.main([str(quick_runs), "--write", str(doc), "--only", "fig3-paired"]) == 0
    text = doc.read_text()
    assert "kept" in text and "stale" not in text and "delay difference, µs" in text
    with pytest.raises(KeyError, match="fig9"):
        report.render_all(quick_runs, only=["fig9"])


@pytest.mark.slow
def test_delay_nodes_pairs_learners_per_n_with_delay_differences(quick_runs):
    columns, rows = read_csv(quick_runs / "delay-nodes" / "delay-nodes_paired_by_n.csv")
    assert columns == delay_nodes.PAIRED_BY_N_COLUMNS
    sizes = delay_nodes.NODES_QUICK
    assert len(rows) == sum(len(sizes[p]) for p in ("paper", "default")) * 2 * 3
    _, flows = read_csv(quick_runs / "delay-nodes" / "delay-nodes.csv")
    for r in rows:
        mine = [f for f in flows if (f["preset"], f["n_nodes"], f["phase"])
                == (r["preset"], r["n_nodes"], r["phase"])]
        by_flow = {}
        for f in mine:
            if f["phase"] == "original" or f["cut"] == "1":
                by_flow.setdefault((f["seed"], f["flow"]), {})[f["algorithm"]] = f
        d = [float(v[r["first"]]["delay_s"]) - float(v[r["second"]]["delay_s"])
             for v in by_flow.values() if v[r["first"]]["delay_s"] not in ("", "nan")
             and v[r["second"]]["delay_s"] not in ("", "nan")]
        assert int(r["flows"]) == len(d)
        if d:
            assert float(r["delay_diff_s_mean"]) == pytest.approx(np.mean(d), abs=1e-12)
            assert float(r["delay_diff_s_ci_lo"]) <= float(r["delay_diff_s_mean"]) <= float(
                r["delay_diff_s_ci_hi"])


@pytest.mark.parametrize("argv", [["--epsilon", "1.5"], ["--gamma", "2"], ["--nodes", "1,2"],
                                  ["--workers", "2", "--scheduler", "tcp://127.0.0.1:1"]])
def test_cli_rejects_bad_variant_values(argv, tmp_path, capsys):
    with pytest.raises(SystemExit) as exc:
        code = main(["experiment", "hops", "--quick", "--out", str(tmp_path), *argv])
        raise SystemExit(code)
    assert exc.value.code == 2
