"""deploy/: the example config loads through ``--config``, the systemd unit verifies and its
ExecStart parses, and the container file copies files that exist and runs a command that
parses. Building the image needs a Docker daemon; that test is skipped without one."""

from __future__ import annotations

import json
import re
import shlex
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from mavroute.cli import build_parser, parse_command_line
from mavroute.config_file import keys_of

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
EXAMPLE = DEPLOY / "serve.toml"
UNIT = DEPLOY / "mavroute.service"
CONTAINERFILE = DEPLOY / "Containerfile"
CONFIG_PATH = "/etc/mavroute/serve.toml"
"""Where the unit and the image expect the config file."""


def _commented_examples(text: str) -> str:
    """The commented-out ``# key = value`` lines of ``text``, uncommented."""
    return "\n".join(m.group(1) for m in re.finditer(r"^# ?([a-z_-]+ = .*)$", text, re.M))


def test_the_example_config_loads_through_config():
    args = parse_command_line(["serve", "--config", str(EXAMPLE)])
    doc = tomllib.loads(EXAMPLE.read_text())
    assert args.listen == doc["listen"] and args.state_dir == doc["state_dir"]


def test_every_commented_example_in_the_config_is_valid_too(tmp_path):
    text = EXAMPLE.read_text()
    examples = _commented_examples(text)
    keys = set(tomllib.loads(text)) | set(tomllib.loads(examples))
    assert "origin" in keys and "signing_key" in keys
    # One of the two telemetry switches at a time (they set one flag).
    examples = examples.replace("accept_unsigned_telemetry = true", "")
    uncommented = tmp_path / "all.toml"
    for directory in ("/var/log/mavroute", "/var/lib/mavroute"):  # made by systemd
        examples = examples.replace(directory, str(tmp_path))
    uncommented.write_text(text + "\n" + examples)
    args = parse_command_line(["serve", "--config", str(uncommented)])
    assert args.origin.lat_deg == pytest.approx(-35.36)


def test_the_example_config_documents_every_flag():
    text = EXAMPLE.read_text()
    keys = set(tomllib.loads(text)) | set(tomllib.loads(_commented_examples(text)))
    flags = {k.replace("-", "_") for k in keys_of(build_parser().subcommand("serve"))}
    assert flags - keys == set()
    assert keys - flags == set()


def _exec_start() -> list[str]:
    lines = [line for line in UNIT.read_text().splitlines() if line.startswith("ExecStart=")]
    assert len(lines) == 1
    return shlex.split(lines[0].removeprefix("ExecStart="))


def test_the_unit_runs_serve_with_the_config_file():
    argv = _exec_start()
    assert Path(argv[0]).name == "mavroute" and argv[1:] == ["serve", "--config", CONFIG_PATH]
    args = parse_command_line([argv[1], "--config", str(EXAMPLE)])
    assert args.command == "serve"
    unit = UNIT.read_text()
    state_dir = tomllib.loads(EXAMPLE.read_text())["state_dir"]
    assert f"StateDirectory={Path(state_dir).name}" in unit and state_dir == "/var/lib/mavroute"


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="no systemd-analyze")
def test_systemd_analyze_verifies_the_unit(tmp_path):
    """The unit as installed, with ExecStart pointed at this environment's console script."""
    script = Path(sys.executable).with_name("mavroute")
    if not script.exists():
        pytest.skip("the mavroute console script is not installed next to this python")
    unit = tmp_path / "mavroute.service"
    unit.write_text(UNIT.read_text().replace(_exec_start()[0], str(script)))
    run = subprocess.run(["systemd-analyze", "verify", str(unit)], capture_output=True,
                         text=True, timeout=60)
    assert run.returncode == 0, run.stderr
    assert "mavroute.service" not in run.stderr, run.stderr  # no warning about our unit


def _instructions() -> list[tuple[str, str]]:
    out = []
    for line in CONTAINERFILE.read_text().splitlines():
        if line.strip() and not line.startswith("#"):
            word, _, rest = line.partition(" ")
            out.append((word.upper(), rest.strip()))
    return out


def test_the_container_file_copies_files_that_exist():
    copies = [shlex.split(rest) for word, rest in _instructions() if word == "COPY"]
    assert copies
    for *sources, _ in copies:
        for source in sources:
            assert (REPO / source).exists(), source
    copied = {source for *sources, _ in copies for source in sources}
    assert {"pyproject.toml", "mavroute", "sim", "deploy/serve.toml"} <= copied
    readme = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["readme"]
    assert readme in copied  # setuptools reads it to build the package


def test_the_container_installs_the_package_and_runs_serve_with_the_example():
    instructions = _instructions()
    assert any(word == "RUN" and "pip install" in rest and " ." in rest
               for word, rest in instructions)
    entry = [json.loads(rest) for word, rest in instructions if word == "ENTRYPOINT"]
    cmd = [json.loads(rest) for word, rest in instructions if word == "CMD"]
    assert entry == [["mavroute"]]
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    assert scripts["mavroute"] == "mavroute.cli:main"
    copies = {shlex.split(rest)[-1]: shlex.split(rest)[0]
              for word, rest in instructions if word == "COPY"}
    argv = cmd[0]
    at = argv.index("--config")
    assert copies[argv[at + 1]] == "deploy/serve.toml"
    args = parse_command_line([*argv[:at], "--config", str(REPO / copies[argv[at + 1]]),
                               *argv[at + 2:]])
    assert args.command == "serve"
    port = args.listen.rsplit(":", 1)[1]
    assert ("EXPOSE", f"{port}/udp") in instructions


def _docker_daemon() -> bool:
    if shutil.which("docker") is None:
        return False
    return subprocess.run(["docker", "info"], capture_output=True, timeout=30).returncode == 0


@pytest.mark.slow
@pytest.mark.skipif(not _docker_daemon(), reason="no Docker daemon")
def test_the_image_builds_and_prints_its_version():
    tag = "mavroute-test:latest"
    subprocess.run(["docker", "build", "-f", str(CONTAINERFILE), "-t", tag, str(REPO)],
                   check=True, timeout=900)
    run = subprocess.run(["docker", "run", "--rm", tag, "--version"], capture_output=True,
                         text=True, timeout=120)
    assert run.returncode == 0 and run.stdout.startswith("mavroute ")
