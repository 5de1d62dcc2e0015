"""``python -m tools.bench.testbed``: data-plane recovery in the namespace testbed, paired
over seeds, mavroute beside babeld (and OSPF): the table of docs/TESTBED.md.

Each seed is one swarm (``mavroute testbed --nodes N --seed S``), its flows and its attack
time, the same for every protocol; each protocol runs it in turn as its own ``mavroute
testbed`` process (root). Per protocol the table gives how often the attack cut the first
flow's path (as that protocol's kernels held it just before the attack) and, over those
runs, the mean data-plane recovery time (attack to the first packet delivered over a path
avoiding every destroyed UAV), the delivery and the packets lost until then; the control
bytes and packets a second over every run; then the paired difference of each protocol's
recovery against the first one's, with its Student-t 95 % interval and "no difference" when
the interval covers 0 (mavroute.stats). A seed where a run fails, is not cut or never
recovers is left out of the pairs that need it (and counted). Every run's JSON
object is appended to ``--out`` so that the table can be rebuilt (``--from FILE``).

Not part of ``python -m tools.bench``: it needs root and takes minutes per seed.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import subprocess
import sys
import time

RUNS = {"mavroute": ["--protocol", "mavroute"],
        "mavroute-no-notice": ["--protocol", "mavroute", "--no-notice"],
        "babel": ["--protocol", "babel"],
        "ospf": ["--protocol", "ospf"]}


def parse_seeds(text: str) -> list[int]:
    """``1-20`` or ``1,4,9``."""
    if "-" in text:
        lo, hi = (int(part) for part in text.split("-", 1))
        return list(range(lo, hi + 1))
    return [int(part) for part in text.split(",")]


def run_one(name: str, seed: int, args) -> dict:
    """One ``mavroute testbed`` run; its run object, or {"error": ...}."""
    argv = [sys.executable, "-m", "mavroute", "testbed", "--nodes", str(args.nodes),
            "--seed", str(seed), "--flows", str(args.flows), "--attack", str(args.attack),
            "--json", "--quiet", *RUNS[name]]
    if args.fast_timers:
        argv.append("--fast-timers")
    if args.after is not None:
        argv += ["--after", str(args.after)]
    if args.attack_target is not None:
        argv += ["--attack-target", args.attack_target]
    done = subprocess.run(argv, capture_output=True, text=True, timeout=900)
    try:
        doc = json.loads(done.stdout)
    except json.JSONDecodeError:
        return {"error": (done.stderr.strip().splitlines() or [f"exit {done.returncode}"])[-1]}
    [run] = doc["runs"]
    return run


def cut(run: dict) -> bool:
    """Whether the first flow's path, as the kernels held it just before the attack, ran
    through a destroyed UAV (with ``--attack K`` a protocol's path may avoid every target;
    with ``--attack-target path`` a flow its protocol routed without a relay destroys
    none)."""
    flows = run.get("flows") or []
    if not flows or not run.get("attacked"):
        return False
    return bool(set(flows[0].get("path_before", [])[1:-1]) & set(run["attacked"]))


def row_values(run: dict, key: str) -> float:
    """The first flow's ``key``, NaN unless the attack cut its path (:func:`cut`) and the
    flow has a value for it."""
    value = run["flows"][0].get(key) if cut(run) else None
    return math.nan if value is None else float(value)


TRAFFIC_HZ = 20.0
"""The flows' rate in the runs (``mavroute testbed``'s default; the bench never changes it)."""


def lost_after_attack(run: dict) -> float:
    """Packets of the first flow lost among those sent after the attack, whether or not the
    attack cut its path (NaN when the run has no flows). Runs from before ``sent_before``
    was recorded count the packets before the attack from its time at :data:`TRAFFIC_HZ`."""
    flows = run.get("flows") or []
    if not flows or flows[0].get("delivery_before") is None:
        return math.nan
    f = flows[0]
    n_before = f.get("sent_before")
    if n_before is None:
        n_before = math.ceil(run["attack_at_s"] * TRAFFIC_HZ)
    lost_before = round(n_before * (1.0 - f["delivery_before"]))
    return float(f["sent"] - f["received"] - lost_before)


def table(records: list[dict], names: list[str]) -> str:
    from mavroute.stats import paired_difference, t_interval, verdict

    records = list({(r["seed"], r["run"]): r for r in records}.values())  # a rerun wins
    seeds = sorted({r["seed"] for r in records})
    by = {(r["seed"], r["run"]): r["result"] for r in records}

    def series(name: str, key: str) -> list[float]:
        return [row_values(by.get((s, name), {}), key) for s in seeds]

    lines = [f"{len(seeds)} seeds; recovery: attack to the first packet over a path avoiding "
             "every destroyed UAV, over the runs whose path the attack cut", "",
             "| run | path cut | recovered | recovery s, mean [95 %] | max | "
             "delivery during recovery | packets lost in recovery | control B/s | "
             "control packets/s |", "|---|---|---|---|---|---|---|---|---|"]
    for name in names:
        rec = series(name, "recovery_s")
        lost = [v if math.isfinite(r) else math.nan
                for v, r in zip(series(name, "lost_in_recovery"), rec)]
        during = series(name, "delivery_during")
        control = [by.get((s, name), {}).get("control_bytes_per_s", math.nan) for s in seeds]
        packets = [by.get((s, name), {}).get("control_packets_per_s", math.nan) for s in seeds]
        n_cut = sum(cut(by.get((s, name), {})) for s in seeds)
        iv = t_interval(rec)
        ok = [v for v in rec if math.isfinite(v)]
        lines.append(f"| {name} | {n_cut}/{len(seeds)} | {len(ok)}/{n_cut} | "
                     f"{iv.mean:.2f} [{iv.lo:.2f}, {iv.hi:.2f}] | "
                     f"{max(ok, default=math.nan):.2f} | {_mean(during):.2f} | "
                     f"{_mean(lost):.1f} | {_mean(control):.0f} | {_mean(packets):.1f} |")
    left = sum(len(r["result"].get("left_behind", ())) for r in records)
    unattacked = [f"seed {r['seed']} {r['run']}" for r in records
                  if "flows" in r["result"] and not cut(r["result"])]
    errors = [r for r in records if "error" in r["result"]]
    lines += ["", f"{len(records)} runs, {len(errors)} failed; namespaces left behind after "
              f"them: {left}"]
    lines += [f"- failed: seed {r['seed']} {r['run']}: {r['result']['error']}" for r in errors]
    if unattacked:
        lines.append(f"- the path ran through no destroyed UAV: {', '.join(unattacked)}")
    base = names[0]
    lines += ["", f"| paired: run - {base} | pairs | recovery s, mean [95 %] | verdict |",
              "|---|---|---|---|"]
    for name in names[1:]:
        iv = paired_difference(series(name, "recovery_s"), series(base, "recovery_s"))
        said = {"a better": f"{name} faster", "b better": f"{base} faster"}.get(
            verdict(iv), "no difference")
        lines.append(f"| {name} - {base} | {iv.n} | {iv.format(2)} | {said} |")

    def lost(name: str) -> list[float]:
        return [lost_after_attack(by.get((s, name), {})) for s in seeds]

    lines += ["", "Packets of the flow lost after the attack, every run (cut or not):", "",
              "| run | runs | lost, mean [95 %] |", "|---|---|---|"]
    for name in names:
        iv = t_interval(lost(name))
        lines.append(f"| {name} | {iv.n} | {iv.mean:.1f} [{iv.lo:.1f}, {iv.hi:.1f}] |")
    lines += ["", f"| paired: run - {base} | pairs | lost, mean [95 %] | verdict |",
              "|---|---|---|---|"]
    for name in names[1:]:
        iv = paired_difference(lost(name), lost(base))
        said = {"a better": f"{name} loses fewer", "b better": f"{base} loses fewer"}.get(
            verdict(iv), "no difference")
        lines.append(f"| {name} - {base} | {iv.n} | {iv.format(1)} | {said} |")
    return "\n".join(lines)


def _mean(values) -> float:
    finite = [v for v in values if v is not None and math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.bench.testbed", description=__doc__)
    p.add_argument("--nodes", type=int, default=6)
    p.add_argument("--seeds", type=parse_seeds, default=parse_seeds("1-20"), metavar="A-B")
    p.add_argument("--flows", type=int, default=1)
    p.add_argument("--attack", type=int, default=1)
    p.add_argument("--runs", default="mavroute,babel", metavar="NAME,NAME",
                   help=f"of {', '.join(RUNS)}; the first is the base of the pairs")
    p.add_argument("--attack-target", default=None, metavar="ID,ID|path",
                   help="as mavroute testbed's; path: each protocol's own used relay")
    p.add_argument("--fast-timers", action="store_true")
    p.add_argument("--after", type=float, default=None)
    p.add_argument("--out", default=None, metavar="FILE.jsonl", help="append every run here")
    p.add_argument("--from", dest="source", default=None, metavar="FILE.jsonl",
                   help="print the table of an earlier --out (runs nothing)")
    args = p.parse_args(argv)
    names = args.runs.split(",")
    for name in names:
        if name not in RUNS:
            p.error(f"--runs: unknown run {name!r} (give {', '.join(RUNS)})")
    if args.source is not None:
        with open(args.source) as f:
            records = [json.loads(line) for line in f if line.strip()]
        print(table([r for r in records if r["run"] in names], names))
        return 0
    if os.geteuid() != 0:
        print("python -m tools.bench.testbed: the testbed needs root", file=sys.stderr)
        return 2
    records = []
    for seed in args.seeds:
        for name in names:
            started = time.monotonic()
            result = run_one(name, seed, args)
            record = {"seed": seed, "run": name, "nodes": args.nodes,
                      "timers": "fast" if args.fast_timers else "default",
                      "attack_target": args.attack_target, "result": result}
            records.append(record)
            if args.out:
                with open(args.out, "a") as f:
                    f.write(json.dumps(record) + "\n")
            print(f"seed {seed} {name}: recovery {row_values(result, 'recovery_s'):.2f} s"
                  f"{' ' + result['error'] if 'error' in result else ''} "
                  f"({time.monotonic() - started:.0f} s)", file=sys.stderr, flush=True)
    print(table(records, names))
    return 0


if __name__ == "__main__":
    sys.exit(main())
