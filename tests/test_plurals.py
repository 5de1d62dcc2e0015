"""Counted nouns agree with their count in what the commands print ("1 episode", not
"1 episodes"; "2 flows", not "2 flow(s)")."""

from __future__ import annotations

import re

from mavroute.cli import main
from mavroute.text import plural
from sim.report import format_text


def test_plural_of_one_is_singular_and_of_others_plural():
    assert [plural(n, "episode") for n in (0, 1, 2)] == ["0 episodes", "1 episode", "2 episodes"]
    assert plural(1, "retry", "retries") == "1 retry"
    assert plural(3, "retry", "retries") == "3 retries"


def test_scenario_of_one_uav_says_one_node_and_no_links(tmp_path, capsys):
    assert main(["scenario", "--nodes", "1", "-o", str(tmp_path / "one.json")]) == 0
    assert "1 node, 0 links" in capsys.readouterr().err


def _flow(source, destination, hit):
    return {"source": source, "destination": destination, "path": [source, 3, destination],
            "delay_s": 1e-4, "optimal_delay_s": 1e-4, "gap": 0.0, "hit": hit,
            "unreachable": False, "original_path": [source, 9, destination],
            "original_delay_s": 1e-4, "original_optimal_delay_s": 1e-4, "recovery_s": 0.01,
            "phases": {}}


def _doc(flows, targets, sends, retries, sent):
    return {"nodes": 1 if not targets else 20, "flows": flows,
            "delivery_ratio": {"before": 1.0, "after": 1.0},
            "packets": {"after": {"sent": sent, "delivered": sent, "lost": {}}},
            "attack": None if targets is None else {
                "targets": targets, "hit_flows": [[f["source"], f["destination"]]
                                                  for f in flows if f["hit"]],
                "acked": targets, "notice_sends": sends, "retries": retries,
                "recovery_s": 0.01}}


def test_sim_summary_with_one_of_everything_is_singular():
    text = format_text(_doc([_flow(1, 5, True)], [9], sends=1, retries=1, sent=1))
    assert "attack     UAV 9 destroyed (top-1 NIRM); 1 of 1 flow ran through it" in text
    assert "every UAV on the new path\n" in text + "\n"
    assert "1/1 notice acknowledged after 1 send (1 retry)" in text
    assert "(0 of 1 packet lost)" in text
    assert "(s)" not in text and not re.search(r"\b1 \w+s\b", text.split("\n\n")[0])


def test_sim_summary_with_several_is_plural():
    flows = [_flow(1, 5, True), _flow(2, 6, False)]
    text = format_text(_doc(flows, [9, 10, 11], sends=3, retries=0, sent=40))
    assert "UAVs 9, 10, 11 destroyed (top-3 NIRM); 1 of 2 flows ran through them" in text
    assert "3/3 notices acknowledged after 3 sends (0 retries)" in text
    assert "(0 of 40 packets lost)" in text


def test_sim_summary_without_attack_counts_uavs_and_flows():
    text = format_text(_doc([_flow(1, 5, False)], None, 0, 0, 0))
    assert text.startswith("1 UAV, 1 flow, no attack")
