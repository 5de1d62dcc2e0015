"""Argument types shared by every command line of the project (``mavroute``, the simulator,
the demo and the experiments), and the parser they are declared on.

Each type turns one argument string into a value or raises :class:`argparse.ArgumentTypeError`
with a message that says what was expected; argparse reports that as a usage error (exit 2).
:class:`UsageError` is for bad input found after parsing. :class:`ArgumentParser` lets values
start with a minus sign and keeps error messages short.
"""

from __future__ import annotations

import argparse
import os
import re
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

from .ids import MAX_UAV_SYSID

VALUE_WITH_LEADING_MINUS = re.compile(r"^-\.?\d")
"""A dash then a digit (``-35.36,149.16,584``, ``-1:3``, ``-5``): a value, never an option.
No option of the project starts with a digit."""


class ArgumentParser(argparse.ArgumentParser):
    """:class:`argparse.ArgumentParser` with two changes every command line here wants.

    * A value that starts with a minus sign and a digit is a value: ``--origin
      -35.36,149.16,584`` (ArduPilot SITL's home) and ``--flow -1:3`` reach their type
      check. Plain argparse knows only ``-5`` and ``-2.5`` and reads the others as an
      unknown option ("expected one argument").
    * An error prints the command's one-line usage, the error, and where the full help is,
      instead of the whole usage block; an unrecognised argument is reported by the
      subcommand it was given to, with that subcommand's usage. Exit status 2.

    Subparsers are of this class too (argparse makes them of their parent's class).

    Examples
    --------
    >>> p = ArgumentParser(prog="demo")
    >>> _ = p.add_argument("--origin")
    >>> p.parse_args(["--origin", "-35.36,149.16,584"]).origin
    '-35.36,149.16,584'
    """

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self._negative_number_matcher = VALUE_WITH_LEADING_MINUS  # argparse consults this
        self._subcommands: argparse._SubParsersAction | None = None

    def add_subparsers(self, **kwargs):
        self._subcommands = super().add_subparsers(**kwargs)
        return self._subcommands

    def subcommand(self, name: str) -> "ArgumentParser":
        """The subparser of subcommand ``name`` (KeyError if there is none)."""
        if self._subcommands is None:
            raise KeyError(name)
        return self._subcommands.choices[name]

    def parse_args(self, args=None, namespace=None):
        namespace, extras = self.parse_known_args(args, namespace)
        if extras:
            self._chosen(namespace).error(f"unrecognized arguments: {' '.join(extras)}")
        return namespace

    def _chosen(self, namespace) -> "ArgumentParser":
        """The innermost parser the parsed command line chose (self without subcommands)."""
        if self._subcommands is None:
            return self
        name = getattr(namespace, self._subcommands.dest, None)
        chosen = self._subcommands.choices.get(name)
        return chosen._chosen(namespace) if isinstance(chosen, ArgumentParser) else self

    def short_usage(self) -> str:
        """``usage: PROG REQUIRED... [options]`` on one line."""
        words, optional = [self.prog], False
        for action in self._actions:
            if isinstance(action, argparse._SubParsersAction):
                words.append(f"{action.metavar or 'COMMAND'} ...")
            elif not action.option_strings:
                words.append(str(action.metavar or action.dest))
            elif action.required:
                words.append(f"{action.option_strings[-1]} {action.metavar or action.dest.upper()}")
            elif action.dest != "help":
                optional = True
        return "usage: " + " ".join(words + (["[options]"] if optional else []))

    def error(self, message):
        self.exit(2, f"{self.short_usage()}\n{self.prog}: error: {message}\n"
                     f"(run '{self.prog} --help' for every option)\n")


@dataclass(frozen=True)
class Command:
    """One subcommand of a command line: its name and one-line help, and the function that
    declares it (registered in :data:`mavroute.cli.COMMANDS`)."""

    name: str
    help: str
    add: Callable
    """``add(subparsers)``: ``subparsers.add_parser(name, ...)``, its flags, ``run``."""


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


def sysid_set(text: str) -> set[int]:
    """Parse ``"1-20,31"`` into UAV sysids (ranges inclusive); a bad list is a usage error."""
    out: set[int] = set()
    for part in (p.strip() for p in text.split(",")):
        if not part:
            continue
        low, _, high = part.partition("-")
        try:
            a, b = int(low), int(high or low)
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected sysids and ranges like 1-20,31, got {text!r}") from None
        if not 1 <= a <= b <= MAX_UAV_SYSID:
            raise argparse.ArgumentTypeError(
                f"{part!r}: a range of UAV sysids runs low-high within 1..{MAX_UAV_SYSID}")
        out.update(range(a, b + 1))
    if not out:
        raise argparse.ArgumentTypeError("expected at least one sysid")
    return out


def _int_at_least(text: str, low: int) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None
    if value < low:
        raise argparse.ArgumentTypeError(f"expected an integer >= {low}, got {value}")
    return value


def non_negative_int(text: str) -> int:
    """An integer >= 0.

    Examples
    --------
    >>> non_negative_int("0")
    0
    """
    return _int_at_least(text, 0)


def positive_int(text: str) -> int:
    """An integer >= 1; the message of a bad one states that bound.

    Examples
    --------
    >>> positive_int("-5")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: expected an integer >= 1, got -5
    """
    return _int_at_least(text, 1)


def uav_count(text: str) -> int:
    """A number of UAVs, 1..MAX_UAV_SYSID (each needs a MAVLink sysid of its own).

    Examples
    --------
    >>> uav_count("300")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: expected an integer in 1..254 (one MAVLink sysid per UAV), got 300
    """
    value = _int_at_least(text, -float("inf"))
    if not 1 <= value <= MAX_UAV_SYSID:
        raise argparse.ArgumentTypeError(f"expected an integer in 1..{MAX_UAV_SYSID} (one "
                                         f"MAVLink sysid per UAV), got {value}")
    return value


def flow_spec(text: str | tuple[int, int]) -> tuple[int, int]:
    """Parse ``--flow S:D`` into (source, destination) sysids, two different ones in 1..254.

    A (source, destination) pair already parsed is checked the same way.

    Examples
    --------
    >>> flow_spec("1:5")
    (1, 5)
    >>> flow_spec("-1:3")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: '-1:3': sysid -1 is outside 1..254
    """
    try:
        if isinstance(text, tuple):
            if len(text) != 2 or not all(isinstance(n, int) for n in text):
                raise ValueError
            flow = text
        else:
            source, sep, dest = text.partition(":")
            if not sep:
                raise ValueError
            flow = int(source), int(dest)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected S:D (two sysids), got {text!r}") from None
    for node in flow:
        if not 1 <= node <= MAX_UAV_SYSID:
            raise argparse.ArgumentTypeError(f"{text!r}: sysid {node} is outside "
                                             f"1..{MAX_UAV_SYSID}")
    if flow[0] == flow[1]:
        raise argparse.ArgumentTypeError(f"{text!r}: source and destination are the same "
                                         f"sysid; give two different sysids")
    return flow


class Number:
    """An argparse type and a value check: a number in ``low..high``.

    Called with a command-line string it parses it; called with an int or float (a config
    file's value, a field of a config) it checks it. Either way the result is an int for an
    ``integer`` check, else a float, and a number out of range raises
    :class:`argparse.ArgumentTypeError` that states the range. ``low_open``: ``low`` itself
    is refused. :attr:`toml_types` says which TOML values :mod:`mavroute.config_file` passes.

    Examples
    --------
    >>> Number(0, 60, low_open=True)("0.5")
    0.5
    >>> Number(1, 100, integer=True)(10**20)
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: expected an integer in 1..100, got 100000000000000000000
    """

    def __init__(self, low: float, high: float, *, integer: bool = False,
                 low_open: bool = False):
        self.low, self.high, self.integer, self.low_open = low, high, integer, low_open
        self.toml_types = (int,) if integer else (int, float)
        self.__name__ = "an integer" if integer else "a number"  # argparse's messages

    def describe(self) -> str:
        """``an integer in 1..100``, ``a number in (0, 60]``."""
        if self.integer:
            return f"an integer in {self.low}..{self.high}"
        return f"a number in {'(' if self.low_open else '['}{self.low:g}, {self.high:g}]"

    def __call__(self, value) -> int | float:
        if isinstance(value, str):
            try:
                value = int(value) if self.integer else float(value)
            except ValueError:
                raise argparse.ArgumentTypeError(
                    f"expected {self.describe()}, got {value!r}") from None
        elif isinstance(value, bool) or not isinstance(value, (int, float)) \
                or (self.integer and not isinstance(value, int)):
            raise argparse.ArgumentTypeError(f"expected {self.describe()}, got {value!r}")
        inside = self.low < value if self.low_open else self.low <= value
        if not (inside and value <= self.high):  # NaN is inside nothing
            raise argparse.ArgumentTypeError(f"expected {self.describe()}, got {value:g}"
                                             if isinstance(value, float) else
                                             f"expected {self.describe()}, got {value}")
        return int(value) if self.integer else float(value)

    def __contains__(self, value) -> bool:
        """``value in check``: the check passes ``value``."""
        try:
            self(value)
        except argparse.ArgumentTypeError:
            return False
        return True

    def __repr__(self) -> str:
        return f"Number({self.describe()})"


class NumberOr:
    """An argparse type and a value check: the word ``word``, or a number that ``number``
    (a :class:`Number`) accepts; returns the word or the number.

    Examples
    --------
    >>> check = NumberOr("auto", Number(0, 100))
    >>> check("auto"), check("5"), check(2)
    ('auto', 5.0, 2.0)
    >>> check("-1")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: expected auto or a number in [0, 100], got -1
    """

    def __init__(self, word: str, number: Number):
        self.word, self.number = word, number
        self.toml_types = (str, int, float)
        self.__name__ = f"{word} or {number.__name__}"

    def __call__(self, value) -> str | int | float:
        if value == self.word:
            return self.word
        try:
            return self.number(value)
        except argparse.ArgumentTypeError:
            shown = f"{value:g}" if isinstance(value, float) else value
            raise argparse.ArgumentTypeError(
                f"expected {self.word} or {self.number.describe()}, got {shown}") from None

    def __repr__(self) -> str:
        return f"NumberOr({self.word!r}, {self.number!r})"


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


def parse_http_address(text: str) -> tuple[str, int]:
    """``HOST:PORT``, ``:PORT`` (loopback), ``PORT`` or ``[V6]:PORT`` -> (host, port).

    Raises ValueError with the reason for anything else (a port outside 0..65535, an empty
    host in brackets).

    Examples
    --------
    >>> parse_http_address("127.0.0.1:8080"), parse_http_address("8080")
    (('127.0.0.1', 8080), ('127.0.0.1', 8080))
    >>> parse_http_address("[::1]:9000")
    ('::1', 9000)
    """
    text = text.strip()
    if text.startswith("["):
        host, sep, port = text[1:].partition("]:")
        if not sep or not host:
            raise ValueError(f"expected [HOST]:PORT, got {text!r}")
    elif ":" in text:
        host, _, port = text.rpartition(":")
        if ":" in host:
            raise ValueError(f"write an IPv6 host in brackets, as [{host}]:{port}")
    else:
        host, port = "", text
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"expected HOST:PORT with a numeric port, got {text!r}") from None
    if not 0 <= number <= 65535:
        raise ValueError(f"port {number} is not in 0..65535")
    return host or "127.0.0.1", number


def http_address(text: str) -> tuple[str, int]:
    """argparse type of ``--http``: :func:`parse_http_address`, its reason in the error."""
    try:
        return parse_http_address(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def output_file(text: str) -> str:
    """A file path that can be written: not a directory, in a directory that exists.

    Checked when the command line is parsed, so a command fails before it computes.

    Examples
    --------
    >>> output_file("/")
    Traceback (most recent call last):
    ...
    argparse.ArgumentTypeError: '/' is a directory; give a file path
    """
    path = Path(text)
    if path.is_dir():
        raise argparse.ArgumentTypeError(f"{text!r} is a directory; give a file path")
    parent = path.parent
    if not parent.is_dir():
        what = "is not a directory" if parent.exists() else "does not exist"
        raise argparse.ArgumentTypeError(f"{text!r}: directory {str(parent)!r} {what}")
    if not os.access(parent, os.W_OK | os.X_OK) or (path.exists() and
                                                     not os.access(path, os.W_OK)):
        raise argparse.ArgumentTypeError(f"{text!r}: no permission to write there")
    return text


def prepare_output_dir(path: Path, flag: str = "--out") -> Path:
    """Create the directory ``path`` (and its parents) and check a file can be written in it.

    For commands that write several files after a long computation: call it first.

    Raises
    ------
    UsageError
        When ``path`` is an existing file, cannot be created, or is not writable.
    """
    import tempfile

    if path.exists() and not path.is_dir():
        raise UsageError(f"{flag} {path}: is a file, not a directory")
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise UsageError(f"{flag} {path}: cannot write there: "
                         f"{exc.strerror or exc}") from None
    return path


class AppendReplacingDefault(argparse._AppendAction):
    """``action="append"`` whose first value on the command line replaces the default list.

    With plain append, ``--flow`` on the command line would extend the flows a config file
    set as the default; with this it overrides them, as every other flag does.

    Examples
    --------
    >>> p = ArgumentParser()
    >>> _ = p.add_argument("--flow", action=AppendReplacingDefault, default=[])
    >>> p.set_defaults(flow=["1:5"])
    >>> p.parse_args([]).flow, p.parse_args(["--flow", "2:7", "--flow", "3:8"]).flow
    (['1:5'], ['2:7', '3:8'])
    """

    def __call__(self, parser, namespace, values, option_string=None):
        if getattr(namespace, self.dest, None) is self.default:
            setattr(namespace, self.dest, [])
        super().__call__(parser, namespace, values, option_string)


class StoreOnce(argparse.Action):
    """Store the value, and refuse the flag a second time (exit 2) instead of letting the
    last one win: for a flag that names the one thing a command acts on.

    Examples
    --------
    >>> p = ArgumentParser(prog="notice")
    >>> _ = p.add_argument("--restore", type=int, action=StoreOnce)
    >>> p.parse_args(["--restore", "4"]).restore
    4
    """

    def __call__(self, parser, namespace, values, option_string=None):
        if getattr(namespace, self.dest, None) is not None:
            parser.error(f"{option_string} given twice: one per command; run the command "
                         "again for the next one")
        setattr(namespace, self.dest, values)

