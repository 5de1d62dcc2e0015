"""Bad input on every command line is a short message and exit 2, never a traceback.

Each case is one a user hit by trying it (issue 10, "Clean errors everywhere").
"""

from __future__ import annotations

import subprocess
import sys
import time
from importlib.metadata import version

import pytest

from mavroute.cli import build_parser, main
from mavroute.ids import MAX_UAV_SYSID

SITL_HOME = "-35.36,149.16,584"
"""ArduPilot SITL's default location (Canberra): a latitude with a minus sign."""


def exit_2(capsys, *argv) -> str:
    """Run ``mavroute argv``; assert it exits 2 (returned or raised); return stderr."""
    try:
        code = main(list(argv))
    except SystemExit as exc:
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert "Traceback" not in err
    return err


# --- argument parsing: short errors, the subcommand's usage --------------------------------

def test_unknown_flag_is_reported_by_its_subcommand_in_three_lines(capsys):
    err = exit_2(capsys, "serve", "--bogus")
    lines = err.splitlines()
    assert len(lines) == 3, err
    assert lines[0] == "usage: mavroute serve [options]"
    assert lines[1] == "mavroute serve: error: unrecognized arguments: --bogus"
    assert "mavroute serve --help" in lines[2]


def test_a_bad_value_names_the_flag_with_a_one_line_usage(capsys):
    err = exit_2(capsys, "scenario", "--nodes", "x", "-o", "out.json")
    lines = err.splitlines()
    assert lines[0] == "usage: mavroute scenario --nodes NODES --output OUTPUT [options]"
    assert lines[1].startswith("mavroute scenario: error: argument --nodes:")
    assert len(lines) == 3


def test_a_positional_subcommand_shows_its_positional_in_the_usage(capsys):
    err = exit_2(capsys, "replay")
    assert err.splitlines()[0] == "usage: mavroute replay FILE.tlog [options]"


@pytest.mark.parametrize("flag", [["--origin", SITL_HOME], [f"--origin={SITL_HOME}"]])
def test_a_negative_latitude_works_with_or_without_equals(flag):
    args = build_parser().parse_args(["serve", *flag])
    assert args.origin.lat_deg == pytest.approx(-35.36)
    assert args.origin.lon_deg == pytest.approx(149.16)
    assert args.origin.alt_m == pytest.approx(584)


def test_sim_takes_a_negative_origin_without_equals():
    args = build_parser().parse_args(["sim", "--origin", SITL_HOME])
    assert args.origin == SITL_HOME


@pytest.mark.parametrize("argv", [["--flow", "-1:3"], ["--flow=-1:3"]])
def test_a_negative_flow_reaches_its_type_check(capsys, argv):
    err = exit_2(capsys, "serve", *argv)
    assert "argument --flow: '-1:3': sysid -1 is outside 1..254" in err
    assert "expected one argument" not in err


def test_a_flow_to_itself_says_so(capsys):
    assert "same sysid" in exit_2(capsys, "serve", "--flow", "4:4")


@pytest.mark.parametrize("value", ["-5", "0"])
def test_a_positive_count_states_its_real_bound(capsys, value):
    err = exit_2(capsys, "route", "--scenario", "x.json", "--source", "1", "--dest", "2",
                 "--episodes", value)
    assert f"expected an integer >= 1, got {value}" in err
    assert ">= 0" not in err


@pytest.mark.parametrize("command", ["scenario", "sim", "demo"])
@pytest.mark.parametrize("value", ["-5", "0", "300"])
def test_a_number_of_uavs_states_its_range(capsys, command, value):
    argv = [command, "--nodes", value] + (["-o", "x.json"] if command == "scenario" else [])
    err = exit_2(capsys, *argv)
    assert f"expected an integer in 1..{MAX_UAV_SYSID}" in err and f"got {value}" in err


def test_version_comes_from_the_package_metadata(capsys):
    with pytest.raises(SystemExit) as exc:
        main(["--version"])
    assert exc.value.code == 0
    assert capsys.readouterr().out.strip() == f"mavroute {version('mavroute')}"


# --- files and directories, checked before any work ---------------------------------------

def test_scenario_into_a_missing_directory(capsys, tmp_path):
    target = tmp_path / "missing" / "x.json"
    err = exit_2(capsys, "scenario", "--nodes", "5", "-o", str(target))
    assert "does not exist" in err and str(tmp_path / "missing") in err


def test_scenario_onto_a_directory(capsys, tmp_path):
    assert "is a directory" in exit_2(capsys, "scenario", "--nodes", "5", "-o", str(tmp_path))


def test_scenario_that_cannot_be_written_is_exit_2(capsys):
    err = exit_2(capsys, "scenario", "--nodes", "5", "-o", "/proc/mavroute-test.json")
    assert "cannot write" in err


def _never_compute(monkeypatch):
    import mavroute.experiments.cli as experiments_cli

    def compute(name):
        raise AssertionError("the experiment ran before its --out was checked")

    monkeypatch.setattr(experiments_cli, "load", compute)


def test_experiment_out_that_cannot_be_created_fails_before_computing(capsys, monkeypatch):
    _never_compute(monkeypatch)
    err = exit_2(capsys, "experiment", "hops", "--quick", "--out", "/proc/nope")
    assert "--out /proc/nope: cannot write there" in err


def test_experiment_out_onto_a_file_fails_before_computing(capsys, monkeypatch, tmp_path):
    _never_compute(monkeypatch)
    existing = tmp_path / "results.csv"
    existing.write_text("x\n")
    err = exit_2(capsys, "experiment", "hops", "--quick", "--out", str(existing))
    assert "is a file, not a directory" in err
    assert existing.read_text() == "x\n"


def test_serve_state_dir_onto_a_file_says_what_is_wrong(capsys, tmp_path):
    existing = tmp_path / "state"
    existing.write_text("")
    err = exit_2(capsys, "serve", "--listen", "udpin:127.0.0.1:0", "--state-dir",
                 str(existing))
    assert "is a file, not a directory" in err and "Errno" not in err


@pytest.mark.loopback
@pytest.mark.parametrize("listen", ["udpin:192.0.2.1:14570", "udpin:host.invalid:14570"])
def test_serve_on_an_address_it_cannot_open_is_exit_2(capsys, listen):
    err = exit_2(capsys, "serve", "--listen", listen, "--status", "0")
    assert f"--listen {listen}: cannot listen there" in err


@pytest.mark.loopback
def test_serve_on_ipv6_loopback_never_shows_a_traceback(start_serve):
    """Listens once the transport speaks IPv6; a clean exit 2 until then, never a traceback."""
    serve = start_serve("--listen", "udpin:[::1]:0", "--status", "0")
    deadline = time.monotonic() + 60  # a loaded machine can take seconds to start a serve
    while (serve.proc.poll() is None and time.monotonic() < deadline
           and not serve.find("listening on")):
        time.sleep(0.05)
    code = serve.stop()  # SIGTERM while it serves, as a user stops it
    err = serve.text()
    if "listening on" in err:
        assert code == 0
    else:
        assert code == 2 and "cannot listen there" in err
    assert "Traceback" not in err


def test_demo_too_many_uavs_names_a_flag_demo_has(capsys):
    err = exit_2(capsys, "demo", "--nodes", "246")
    assert "--nodes 244 or fewer" in err
    assert "--service-sysid" not in err and "choose one above" not in err
    assert "--nodes" in build_parser().subcommand("demo").format_help()


def test_the_console_script_prints_no_traceback_for_a_bad_scenario():
    run = subprocess.run([sys.executable, "-m", "mavroute", "scenario", "--nodes", "300", "-o",
                          "/nonexistent/dir/x.json"], capture_output=True, text=True)
    assert run.returncode == 2 and "Traceback" not in run.stderr
