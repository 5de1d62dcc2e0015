"""Argument types shared by every command line of the project (``mavroute``, the simulator,
the demo and the experiments).

Each type turns one argument string into a value or raises :class:`argparse.ArgumentTypeError`
with a message that says what was expected; argparse reports that as a usage error (exit 2).
:class:`UsageError` is for bad input found after parsing.
"""

from __future__ import annotations

import argparse

from .ids import MAX_UAV_SYSID


class UsageError(ValueError):
    """Bad input found after argument parsing (an unknown id, an impossible combination)."""


def id_list(text: str) -> list[int]:
    """Parse ``"3,7,9"`` into ids; argparse reports a bad list as a usage error."""
    try:
        ids = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected comma-separated ids, got {text!r}") from None
    if not ids:
        raise argparse.ArgumentTypeError("expected at least one id")
    return ids


def non_negative_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {value}")
    return value


def positive_int(text: str) -> int:
    value = non_negative_int(text)
    if value == 0:
        raise argparse.ArgumentTypeError("expected an integer >= 1, got 0")
    return value


def flow_spec(text: str) -> tuple[int, int]:
    """Parse ``--flow S:D`` into (source, destination) sysids."""
    source, sep, dest = text.partition(":")
    try:
        if not sep:
            raise ValueError
        flow = int(source), int(dest)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected S:D (two sysids), got {text!r}") from None
    if not all(1 <= node <= MAX_UAV_SYSID for node in flow) or flow[0] == flow[1]:
        raise argparse.ArgumentTypeError(f"--flow {text}: give two different sysids in 1..{MAX_UAV_SYSID}")
    return flow


def positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not value > 0 or value == float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number > 0, got {text}")
    return value


def non_negative_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not 0 <= value < float("inf"):
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text}")
    return value


def origin_spec(text: str):
    from .geo import parse_origin  # pymap3d only when a command takes --origin

    try:
        return parse_origin(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None
