"""The routing under test in each UAV namespace: command lines and configurations.

``--fast-timers`` for each protocol (the defaults are the daemons' own):

========  ===============================================  =======================================
protocol  default                                          fast
========  ===============================================  =======================================
mavroute  agent 2 Hz telemetry, 0.5 s probes; serve's      agent 5 Hz, 0.2 s probes (0.5 s
          5 s node timeout                                 timeout); serve --node-timeout 2
babel     babeld's 4 s hello interval                      hello interval 1 s
ospf      bird2 OSPFv2 hello 10 s, dead 40 s               hello 1 s, dead 4 s
========  ===============================================  =======================================

babeld announces each UAV's own /32 (``redistribute local``) and nothing else; bird2 runs
OSPFv2 on every ``v*`` link as point-to-point, with ``lo`` as a stub, and exports what OSPF
learns into the main table. Neither runs on the control network.
"""

from __future__ import annotations

import shutil
import sys

from .plan import SERVICE_ADDRESS, SERVICE_PORT, TestbedPlan, data_address

PROTOCOLS = ("mavroute", "babel", "ospf")
BINARIES = {"babel": "babeld", "ospf": "bird"}
DEBIAN_PACKAGES = {"babel": "babeld", "ospf": "bird2"}
ROUTE_PROTOCOLS = {"mavroute": 77, "babel": 42, "ospf": 12}
"""The protocol number each one's kernel routes carry (the agent's default, RTPROT_BABEL,
RTPROT_BIRD)."""


def missing_binary(protocol: str) -> str | None:
    """Why ``protocol`` cannot run here (its daemon is not installed), or None."""
    binary = BINARIES.get(protocol)
    if binary is None or shutil.which(binary, path="/usr/sbin:/usr/bin:/sbin:/bin") \
            or shutil.which(binary):
        return None
    return f"{binary} is not installed (Debian package {DEBIAN_PACKAGES[protocol]})"


def _binary(protocol: str) -> str:
    binary = BINARIES[protocol]
    return shutil.which(binary) or shutil.which(binary, path="/usr/sbin:/usr/bin:/sbin:/bin")


def mavroute_command() -> list[str]:
    return [sys.executable, "-m", "mavroute"]


def serve_argv(plan: TestbedPlan, origin: str, fast: bool) -> list[str]:
    params = plan.scenario.params
    argv = mavroute_command() + [
        "serve", "--listen", f"udpin:{SERVICE_ADDRESS}:{SERVICE_PORT}", "--origin", origin,
        "--o-min", f"{params.o_min_m:g}", "--o-max", f"{params.o_max_m:g}", "--status", "0"]
    for s, d in plan.flows:
        argv += ["--flow", f"{s}:{d}"]
    if fast:
        argv += ["--node-timeout", "2"]
    return argv


AUTOPILOT_PORT = 14560
"""With ``--speed``, each agent hears its UAV's position here (127.0.0.1 in its namespace),
from the testbed playing the autopilot."""


def agent_argv(plan: TestbedPlan, sysid: int, scenario_file: str, origin: str,
               fast: bool) -> list[str]:
    argv = mavroute_command() + [
        "agent", "--sysid", str(sysid), "--service", f"udpout:{SERVICE_ADDRESS}:{SERVICE_PORT}",
        "--scenario", scenario_file, "--origin", origin]
    if plan.speed_mps > 0:   # the scenario's place until the first position from the flight
        argv += ["--autopilot", f"udpin:127.0.0.1:{AUTOPILOT_PORT}"]
    if fast:
        argv += ["--rate", "5", "--probe-period", "0.2", "--probe-timeout", "0.5"]
    return argv


def babeld_config(plan: TestbedPlan, sysid: int, fast: bool) -> str:
    lines = [f"# babeld for UAV {sysid} (mavroute testbed)",
             "redistribute local ip 10.77.0.0/24 ge 32 allow",
             "redistribute local deny",
             "redistribute deny"]
    if fast:
        lines.append("default hello-interval 1")
    lines += [f"interface v{peer}" for peer in sorted(plan.neighbours[sysid])]
    return "\n".join(lines) + "\n"


def babeld_argv(config_file: str, pid_file: str) -> list[str]:
    return [_binary("babel"), "-c", config_file, "-I", pid_file, "-S", ""]


def bird_config(plan: TestbedPlan, sysid: int, fast: bool) -> str:
    hello, dead = (1, 4) if fast else (10, 40)
    return f"""# bird2 OSPFv2 for UAV {sysid} (mavroute testbed)
router id {data_address(sysid)};
protocol device {{ scan time 10; }}
protocol kernel {{ ipv4 {{ export where source = RTS_OSPF; }}; }}
protocol ospf v2 {{
  ipv4 {{ import all; export none; }};
  area 0 {{
    interface "lo" {{ stub yes; }};
    interface "v*" {{ type ptp; hello {hello}; dead {dead}; }};
  }};
}}
"""


def bird_argv(config_file: str, socket_file: str, pid_file: str) -> list[str]:
    return [_binary("ospf"), "-f", "-c", config_file, "-s", socket_file, "-P", pid_file]
