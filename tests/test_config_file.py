"""``mavroute serve --config FILE`` (TOML), ``--log-format plain|json`` and ``--log-file``."""

from __future__ import annotations

import json
import signal
import time

import pytest
from fakes import LISTEN_ANY

from mavroute.cli import build_parser, main, parse_command_line
from mavroute.config_file import keys_of
from mavroute.service import ServiceConfig


@pytest.fixture
def config(tmp_path):
    def write(text: str):
        path = tmp_path / "serve.toml"
        path.write_text(text)
        return path
    return write


def serve(*argv):
    return parse_command_line(["serve", *argv])


def test_every_serve_flag_is_a_key_with_dashes_or_underscores():
    keys = keys_of(build_parser().subcommand("serve"))
    for flag in ("listen", "flow", "origin", "o-min", "o-max", "default-queue", "node-timeout",
                 "sysid", "compid", "algorithm", "episodes", "seed", "debounce", "max-speed",
                 "signing-key", "require-signed-telemetry", "accept-unsigned-telemetry",
                 "max-flows", "tlog", "state-dir", "refresh", "status", "verbose",
                 "log-format", "log-file"):
        assert flag in keys, flag
    assert "config" not in keys and "help" not in keys


def test_keys_set_the_flags(config):
    path = config('listen = "udpin:127.0.0.1:14600"\no_min = 20\no-max = 450.5\n'
                  'flow = ["1:5", "2:7"]\norigin = "-35.36,149.16,584"\nverbose = true\n'
                  'require_signed_telemetry = true\nalgorithm = "dijkstra"\nepisodes = 300\n'
                  'log_format = "json"\n')
    args = serve("--config", str(path))
    assert args.listen == "udpin:127.0.0.1:14600"
    assert (args.o_min, args.o_max) == (20.0, 450.5)
    assert args.flow == [(1, 5), (2, 7)]
    assert args.origin.lat_deg == pytest.approx(-35.36)
    assert args.verbose is True and args.accept_unsigned_telemetry is False
    assert (args.algorithm, args.episodes, args.log_format) == ("dijkstra", 300, "json")


def test_an_empty_file_keeps_every_default(config):
    with_file, without = serve("--config", str(config(""))), serve()
    assert {k: v for k, v in vars(with_file).items() if k != "config"} == \
        {k: v for k, v in vars(without).items() if k != "config"}
    assert without.o_min == ServiceConfig().o_min_m


def test_the_command_line_overrides_the_file_wherever_config_stands(config):
    path = str(config('o_min = 20\nseed = 5\nflow = ["1:5", "2:7"]\n'
                      'require_signed_telemetry = true\n'))
    for argv in (["--config", path, "--seed", "0", "--flow", "3:4",
                  "--accept-unsigned-telemetry"],
                 ["--seed", "0", "--flow", "3:4", "--accept-unsigned-telemetry",
                  f"--config={path}"]):
        args = serve(*argv)
        assert args.seed == 0  # the default's value, given explicitly, still wins
        assert args.flow == [(3, 4)]  # replaces the file's list
        assert args.accept_unsigned_telemetry is True
        assert args.o_min == 20.0  # not on the command line: the file's


@pytest.mark.parametrize("text, message", [
    ("bogus = 1", "unknown key 'bogus'"),
    ("o_mn = 1", "unknown key 'o_mn'; did you mean 'o_min'?"),
    ('o_min = "far"', "key 'o_min': expected a number, got a string 'far'"),
    ("o_min = -1", "key 'o_min': expected a number in [0, 100000], got -1"),
    ("debounce = 1e308", "key 'debounce': expected a number in (0, 60], got 1e+308"),
    ("debounce = nan", "key 'debounce': expected a number in (0, 60], got nan"),
    ("max_flows = 100000000000000000000",
     "key 'max_flows': expected an integer in 1..64262, got 100000000000000000000"),
    ("explore = 1.5", "key 'explore': expected a number in [0, 1], got 1.5"),
    ("sysid = 256", "key 'sysid': expected an integer in 1..255, got 256"),
    ("episodes = 1.5", "key 'episodes': expected an integer, got a float 1.5"),
    ("max_flows = true", "key 'max_flows': expected an integer, got a boolean true"),
    ("listen = 14550", "key 'listen': expected a string, got an integer 14550"),
    ('flow = "1:5"', "key 'flow': expected an array"),
    ('flow = ["-1:5"]', "key 'flow': '-1:5': sysid -1 is outside 1..254"),
    ("verbose = 1", "key 'verbose': expected true or false, got an integer 1"),
    ('algorithm = "magic"', "key 'algorithm': 'magic' is not one of sarsa-lambda"),
    ('log_format = "xml"', "key 'log_format': 'xml' is not one of plain, json"),
    ("o_min = 1\no-min = 2", "key 'o-min': sets the same flag as key 'o_min'"),
    ('config = "other.toml"', "key 'config' is a command-line flag only"),
    ("[serve]\nseed = 1", "unknown table [serve]"),
    ("o_min = ", "not TOML"),
])
def test_a_bad_file_is_exit_2_naming_the_file_and_key(config, capsys, text, message):
    path = config(text)
    assert main(["serve", "--config", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"mavroute serve: error: {path}: ") and message in err, err
    assert "Traceback" not in err


def test_a_missing_file_is_exit_2(tmp_path, capsys):
    assert main(["serve", "--config", str(tmp_path / "none.toml")]) == 2
    assert "none.toml: cannot read" in capsys.readouterr().err


@pytest.mark.parametrize("flag", ["--log-file", "--tlog"])
def test_a_log_into_a_missing_directory_is_refused_before_starting(tmp_path, capsys, flag):
    with pytest.raises(SystemExit) as exc:
        main(["serve", flag, str(tmp_path / "no" / "serve.log")])
    assert exc.value.code == 2 and "does not exist" in capsys.readouterr().err


QUIET = (*LISTEN_ANY, "--status", "0")
"""A service on a free loopback port, logging no status lines."""


def _wait_for_text(path, text, proc, deadline_s=30.0):
    end = time.monotonic() + deadline_s
    while time.monotonic() < end and proc.poll() is None:
        if path.exists() and text in path.read_text():
            return
        time.sleep(0.05)
    raise AssertionError(f"{text!r} never appeared in {path}")


@pytest.mark.loopback
def test_json_log_lines_go_to_the_log_file(start_serve, tmp_path):
    log = tmp_path / "serve.log"
    serve = start_serve(*QUIET, "--log-format", "json", "--log-file", str(log))
    try:
        _wait_for_text(log, "listening on", serve.proc)
    finally:
        code = serve.stop(signal.SIGTERM)
    assert code == 0, serve.text()
    assert serve.text() == ""  # the log went to the file, not to stderr
    records = [json.loads(line) for line in log.read_text().splitlines()]
    assert all(set(r) == {"time", "level", "logger", "message"} for r in records), records
    first = records[0]
    assert first["level"] == "INFO" and first["logger"] == "mavroute.service"
    assert first["message"].startswith("listening on udpin:127.0.0.1:")
    assert first["time"].endswith("Z") and first["time"][10] == "T"
    assert any(r["message"].startswith("stopped: ") for r in records)


@pytest.mark.loopback
def test_plain_log_lines_stay_as_they_were_on_stderr(start_serve):
    serve = start_serve(*QUIET)
    line = serve.wait_for("listening on").string
    serve.stop(signal.SIGTERM)
    parts = line.split(" ", 4)
    assert parts[2:4] == ["mavroute.service", "INFO"] and parts[4].startswith("listening on")
