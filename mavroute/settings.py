"""Settings: each field of a layer's config declares its flag, help and check once.

A layer's config is a frozen dataclass (:class:`~mavroute.control.config.RouterConfig`,
:class:`~mavroute.control.engine.ServiceConfig`) whose fields are declared with
:func:`setting`: each has a flag, or says in ``no_flag`` why it is set in code only.
Everything else is generated from those declarations:

- the command line: :func:`add_flags` adds one argparse flag per setting, its type the
  setting's check, its help ending with the field's default;
- the config file: :mod:`mavroute.config_file` reads the flags of a parser, so the TOML key
  of a setting is its flag without the dashes (``--o-min`` -> ``o_min``) and a value goes
  through the same check;
- the config from parsed flags: :func:`from_args`;
- validation: :func:`check_fields`, called by each config's ``__post_init__``, runs every
  setting's check on its value, so a config built in code is refused for what the command
  line would refuse;
- a layer's settings inside another's config: :func:`same_as` copies a field's declaration,
  and :func:`copy_into` builds the inner config from the outer one.

This module imports nothing of the service, so declaring or parsing settings stays cheap.

Examples
--------
>>> from dataclasses import dataclass
>>> from mavroute.argtypes import Number
>>> @dataclass(frozen=True)
... class Timing:
...     debounce_s: float = setting(0.2, flag="--debounce", check=Number(0, 60, low_open=True),
...                                 unit="s", help="recompute this long after a link change")
...     def __post_init__(self):
...         check_fields(self)
>>> Timing(debounce_s=1e308)
Traceback (most recent call last):
...
ValueError: --debounce: expected a number in (0, 60], got 1e+308
"""

from __future__ import annotations

import argparse
import dataclasses
from collections.abc import Callable, Iterable
from dataclasses import MISSING, Field, dataclass

SETTING = "mavroute.setting"
"""The key of a field's metadata that holds its :class:`Setting`."""


@dataclass(frozen=True)
class Setting:
    """How a config field is set from outside: its flag (and so its TOML key), help, check.

    ``check`` parses a command-line string (as an argparse type) and, given a value already
    of the field's type, checks it; either way it raises
    :class:`argparse.ArgumentTypeError` with what was expected. ``convert`` turns what the
    flag parsed into the field's value (a list of flows into a tuple, a key file into the
    key); ``None`` passes it through.
    """

    help: str
    flag: str | None = None
    """``--name``; None: set in code only (the simulator, tests), never by a flag."""
    no_flag: str = ""
    """Why the setting has no flag (required when ``flag`` is None)."""
    check: Callable | None = None
    choices: tuple | None = None
    metavar: str | None = None
    unit: str = ""
    """Appended to the default in the help (``default 0.2 s``)."""
    off_flag: str | None = None
    """For a boolean: the flag that sets it False (the flag sets it True)."""
    repeatable: bool = False
    """The flag may be given several times; each value goes through ``check``."""
    convert: Callable | None = None
    validate: bool = True
    """False: ``check`` takes only the flag's string (a file to read), :func:`check_fields`
    leaves the field alone."""

    @property
    def key(self) -> str | None:
        """The name of the parsed flag and of the TOML key: the flag without dashes."""
        return None if self.flag is None else self.flag.removeprefix("--").replace("-", "_")

    def help_text(self, default) -> str:
        """The help, ending with the default unless it is None or the help already says."""
        if default is None or "default" in self.help or self.off_flag is not None:
            return self.help
        if isinstance(default, float):
            shown = f"{default:g}"
        elif isinstance(default, (tuple, list)):
            return self.help
        else:
            shown = str(default)
        unit = f" {self.unit}" if self.unit and not isinstance(default, str) else ""
        return f"{self.help} (default {shown}{unit})"


def setting(default=MISSING, *, help: str, flag: str | None = None, no_flag: str = "",
            check=None, choices=None, metavar: str | None = None, unit: str = "",
            off_flag: str | None = None, repeatable: bool = False, convert=None,
            validate: bool = True, default_factory=MISSING) -> Field:
    """A dataclass field that is a setting (see :class:`Setting` for the arguments).

    Raises TypeError for a setting with neither a flag nor the reason it has none.
    """
    if (flag is None) == (not no_flag):
        raise TypeError(f"setting {help!r}: give a flag or no_flag (why it has none), "
                        f"not both or neither")
    meta = {SETTING: Setting(help=help, flag=flag, no_flag=no_flag, check=check,
                             choices=None if choices is None else tuple(choices),
                             metavar=metavar, unit=unit, off_flag=off_flag,
                             repeatable=repeatable, convert=convert, validate=validate)}
    return dataclasses.field(default=default, default_factory=default_factory, metadata=meta)


def same_as(cls, name: str) -> Field:
    """A field declared as ``cls``'s field ``name``: the same default and setting.

    For a layer whose config carries an inner layer's settings flat (the service's config
    holds the router's): the declaration stays with the inner layer.
    """
    f = _field(cls, name)
    return dataclasses.field(default=f.default, default_factory=f.default_factory,
                             metadata={**f.metadata, "mavroute.same_as": cls})


def copy_into(inner_cls, outer, **extra):
    """``inner_cls`` built from the fields ``outer`` declared with :func:`same_as` it."""
    values = {f.name: getattr(outer, f.name) for f in dataclasses.fields(outer)
              if f.metadata.get("mavroute.same_as") is inner_cls}
    return inner_cls(**values, **extra)


def settings_of(cls) -> list[tuple[Field, Setting]]:
    """The fields of ``cls`` (a dataclass or an instance) that are settings, in order."""
    return [(f, f.metadata[SETTING]) for f in dataclasses.fields(cls) if SETTING in f.metadata]


def setting_of(cls, name: str) -> Setting:
    """The :class:`Setting` of field ``name`` of ``cls``."""
    return _field(cls, name).metadata[SETTING]


def flag_of(cls, name: str) -> str:
    """How a message names field ``name``: its flag, or the field's name when it has none."""
    return setting_of(cls, name).flag or name


def _field(cls, name: str) -> Field:
    for f in dataclasses.fields(cls):
        if f.name == name:
            return f
    raise KeyError(f"{getattr(cls, '__name__', cls)} has no field {name!r}")


def _default(f: Field):
    return f.default_factory() if f.default is MISSING else f.default


def check_fields(config) -> None:
    """Run each setting's check on ``config``'s value; ValueError naming the flag if refused.

    None is not checked (an optional setting left unset).
    """
    for f, s in settings_of(config):
        value = getattr(config, f.name)
        if value is None or not s.validate:
            continue
        try:
            for item in (value if s.repeatable else (value,)):
                if s.check is not None:
                    s.check(item)
                if s.choices is not None and item not in s.choices:
                    raise argparse.ArgumentTypeError(
                        f"{item!r} is not one of {', '.join(map(str, s.choices))}")
        except (argparse.ArgumentTypeError, ValueError, TypeError) as exc:
            raise ValueError(f"{flag_of(config, f.name)}: {exc}") from None


def add_flags(parser, cls, names: Iterable[str] | None = None, action_for=None) -> None:
    """Add a flag to ``parser`` for each setting of ``cls`` that has one (only ``names``).

    The parsed value is stored under :attr:`Setting.key`; its default is the field's.
    ``action_for`` maps a repeatable setting to the argparse action class to use.
    """
    wanted = None if names is None else set(names)
    for f, s in settings_of(cls):
        if s.flag is None or (wanted is not None and f.name not in wanted):
            continue
        default = _default(f)
        if s.off_flag is not None:  # a boolean: two switches in a mutually exclusive group
            group = parser.add_mutually_exclusive_group()
            on_help, _, off_help = s.help.partition("\n")
            group.add_argument(s.off_flag, dest=s.key, action="store_false", default=default,
                               help=off_help)
            group.add_argument(s.flag, dest=s.key, action="store_true", help=on_help)
            continue
        kwargs = {"dest": s.key, "help": s.help_text(default), "metavar": s.metavar}
        if s.choices is not None:
            kwargs.update(choices=list(s.choices))
            kwargs.pop("metavar")
        if s.check is not None:
            kwargs["type"] = s.check
        if s.repeatable:
            kwargs.update(action=action_for or "append", default=list(default or ()))
        elif isinstance(default, bool):
            kwargs = {"dest": s.key, "help": kwargs["help"], "default": default,
                      "action": argparse.BooleanOptionalAction}
        else:
            kwargs["default"] = None if s.convert is not None else default
        parser.add_argument(s.flag, **kwargs)


def from_args(cls, args, names: Iterable[str] | None = None) -> dict:
    """``{field: value}`` for the settings of ``cls`` whose flags ``args`` holds.

    Each value goes through the setting's ``convert`` (ValueError from it propagates).
    """
    wanted = None if names is None else set(names)
    values = {}
    for f, s in settings_of(cls):
        if s.flag is None or (wanted is not None and f.name not in wanted) \
                or not hasattr(args, s.key):
            continue
        value = getattr(args, s.key)
        if s.convert is not None:
            value = _default(f) if value is None else s.convert(value)
        values[f.name] = value
    return values


def changed_flags(cls, args, names: Iterable[str] | None = None) -> list[str]:
    """The flags of ``cls``'s settings (only ``names``) that ``args`` sets away from the default."""
    wanted = None if names is None else set(names)
    out = []
    for f, s in settings_of(cls):
        if s.flag is None or (wanted is not None and f.name not in wanted) \
                or not hasattr(args, s.key):
            continue
        value, default = getattr(args, s.key), _default(f)
        if s.convert is not None and value is None:
            continue
        if s.repeatable:
            value, default = list(value), list(default or ())
        if value != default:
            out.append(s.flag)
    return out
