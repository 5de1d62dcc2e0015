"""``mavroute serve --config FILE``: the flags of a command, read from a TOML file.

Every flag is a top-level key named like the flag without its leading dashes, spelt with
dashes or underscores (``o-min = 30`` or ``o_min = 30``). Values have the TOML type the flag
takes: numbers for numeric flags, ``true``/``false`` for switches (``verbose = true``), an
array of strings for a repeatable flag (``flow = ["1:5", "2:7"]``), a string for the rest
(``origin = "-35.36,149.16,584"``). Each value goes through the flag's own check, so a file
is refused for exactly what the command line would refuse. Flags given on the command line
override the file; a repeatable flag given there replaces the file's list.

An unknown key, a value of the wrong type or a value the flag refuses is a
:class:`ConfigError` naming the file and the key. ``deploy/serve.toml`` is a complete
example.
"""

from __future__ import annotations

import argparse
import difflib
import tomllib
from pathlib import Path

from .argtypes import (
    Number,
    UsageError,
    non_negative_float,
    non_negative_int,
    positive_float,
    positive_int,
    uav_count,
)

NUMERIC_TYPES = {non_negative_int: (int,), positive_int: (int,), uav_count: (int,),
                 positive_float: (int, float), non_negative_float: (int, float)}
"""The TOML types each numeric argument type accepts (a float flag takes ``30`` too); a
:class:`~mavroute.argtypes.Number` check says its own (``toml_types``)."""
NOT_KEYS = {"help", "version", "config"}
"""Flags that are not keys: a config file names no other config file."""


class ConfigError(UsageError):
    """A config file that cannot be read or holds a key or value its command refuses."""

    command: str = "serve"
    """The subcommand whose file it is (for the message's prefix)."""


def _toml_type(value) -> str:
    """What a TOML value is and holds, in TOML's words (``an integer 1``, ``a boolean true``)."""
    if isinstance(value, bool):
        return f"a boolean {str(value).lower()}"
    names = {str: "a string", int: "an integer", float: "a float", list: "an array",
             dict: "a table"}
    return f"{names.get(type(value), f'a {type(value).__name__}')} {value!r}"


def keys_of(parser: argparse.ArgumentParser) -> dict[str, argparse.Action]:
    """Every key a config file for ``parser`` may hold, with dashes, mapped to its flag.

    Examples
    --------
    >>> p = argparse.ArgumentParser()
    >>> _ = p.add_argument("--o-min", type=float)
    >>> sorted(keys_of(p))
    ['o-min']
    """
    keys = {}
    for action in parser._actions:
        if action.dest in NOT_KEYS or not action.option_strings:
            continue
        for option in action.option_strings:
            if option.startswith("--"):
                keys[option[2:]] = action
    return keys


def _convert(action: argparse.Action, value, fail):
    """One scalar ``value`` for ``action``, checked as the command line would check it."""
    allowed = getattr(action.type, "toml_types", None) or NUMERIC_TYPES.get(action.type, (str,))
    if isinstance(value, bool) or not isinstance(value, allowed):
        wanted = {(int,): "an integer", (int, float): "a number"}.get(allowed, "a string")
        fail(f"expected {wanted}, got {_toml_type(value)}")
    if action.type is not None:
        try:
            value = action.type(value if isinstance(action.type, Number) else str(value))
        except (argparse.ArgumentTypeError, ValueError, TypeError) as exc:
            fail(str(exc))
    if action.choices is not None and value not in action.choices:
        fail(f"{value!r} is not one of {', '.join(map(str, action.choices))}")
    return value


def _value(action: argparse.Action, value, fail):
    """What ``key = value`` sets ``action.dest`` to."""
    if action.nargs == 0:  # a switch: store_true, store_false, store_const
        if not isinstance(value, bool):
            fail(f"expected true or false, got {_toml_type(value)}")
        if isinstance(action.const, bool):
            return action.const if value else not action.const
        if not value:
            fail("only 'true' has a meaning for this switch")
        return action.const
    if isinstance(action, argparse._AppendAction):
        if not isinstance(value, list):
            fail(f"expected an array (this flag is repeatable), got {_toml_type(value)}")
        return [_convert(action, item, fail) for item in value]
    return _convert(action, value, fail)


def read_toml(path: str | Path) -> dict:
    """The TOML document at ``path``; ConfigError if it cannot be read or parsed."""
    try:
        with open(path, "rb") as f:
            return tomllib.load(f)
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror or exc}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not TOML: {exc}") from None
    except UnicodeDecodeError:
        raise ConfigError(f"{path}: not TOML: not UTF-8 text") from None


def values_from(parser: argparse.ArgumentParser, doc: dict, source: str) -> dict:
    """``{dest: value}`` for the keys of ``doc``, checked against ``parser``'s flags.

    Raises
    ------
    ConfigError
        For an unknown key, two keys for one flag, or a value the flag refuses; the message
        starts with ``source`` and names the key.

    Examples
    --------
    >>> p = argparse.ArgumentParser()
    >>> _ = p.add_argument("--o-max", type=positive_float, default=500.0)
    >>> values_from(p, {"o_max": 400}, "serve.toml")
    {'o_max': 400.0}
    >>> values_from(p, {"o_max": "far"}, "serve.toml")
    Traceback (most recent call last):
    ...
    mavroute.config_file.ConfigError: serve.toml: key 'o_max': expected a number, got a string 'far'
    """
    keys = keys_of(parser)
    values: dict = {}
    set_by: dict[str, str] = {}
    for key, value in doc.items():
        action = keys.get(key.replace("_", "-"))
        if action is None and key in NOT_KEYS:
            raise ConfigError(f"{source}: key {key!r} is a command-line flag only")
        if action is None and isinstance(value, dict):
            raise ConfigError(f"{source}: unknown table [{key}]; every key goes at the top "
                              f"level, before any [table]")
        if action is None:
            close = difflib.get_close_matches(key.replace("_", "-"), keys, n=1)
            hint = f"; did you mean {close[0].replace('-', '_')!r}?" if close else \
                f"; the keys are the flags: {', '.join(k.replace('-', '_') for k in keys)}"
            raise ConfigError(f"{source}: unknown key {key!r}{hint}")

        def fail(why: str, key=key):
            raise ConfigError(f"{source}: key {key!r}: {why}")

        if action.dest in set_by:
            fail(f"sets the same flag as key {set_by[action.dest]!r}; keep one")
        set_by[action.dest] = key
        values[action.dest] = _value(action, value, fail)
    return values


def apply_config_file(parser: argparse.ArgumentParser, path: str | Path) -> None:
    """Make the keys of the TOML file at ``path`` the defaults of ``parser``'s flags.

    Parse the command line afterwards: what it gives overrides the file.
    """
    parser.set_defaults(**values_from(parser, read_toml(path), str(path)))
