"""One home for each setting: serve's flags, its config keys and the configs come from the
declarations of ServiceConfig and RouterConfig (mavroute/settings.py)."""

from __future__ import annotations

import dataclasses

import pytest

from mavroute.cli import build_parser, main
from mavroute.config_file import keys_of
from mavroute.control.config import LEARNING_MODES, RouterConfig
from mavroute.control.engine import ServiceConfig
from mavroute.settings import SETTING, setting, setting_of, settings_of


def test_every_field_has_a_flag_or_says_why_not():
    for cls in (ServiceConfig, RouterConfig):
        for f in dataclasses.fields(cls):
            assert SETTING in f.metadata, f"{cls.__name__}.{f.name} is not a setting"
            s = f.metadata[SETTING]
            assert (s.flag is None) == bool(s.no_flag), f"{cls.__name__}.{f.name}"
            assert s.help, f"{cls.__name__}.{f.name} has no help"


UNIT_SUFFIXES = ("_s", "_m", "_mps")


def test_a_flag_is_named_as_its_field():
    # The flag is the field's name without its unit (--debounce: debounce_s); a repeatable
    # flag names one of the field's items (--flow: flows).
    for cls in (ServiceConfig, RouterConfig):
        for f, s in settings_of(cls):
            if s.flag is None:
                continue
            name = f.name
            for suffix in UNIT_SUFFIXES:
                name = name.removesuffix(suffix)
            if s.repeatable:
                name = name.removesuffix("s")
            assert s.key == name, f"{cls.__name__}.{f.name} has the flag {s.flag}"


def test_a_setting_without_a_flag_or_a_reason_is_refused_where_it_is_declared():
    with pytest.raises(TypeError, match="give a flag or no_flag"):
        setting(1, help="a knob nobody can set")
    with pytest.raises(TypeError, match="not both"):
        setting(1, flag="--knob", no_flag="set in code", help="a knob")


def test_serve_has_one_flag_and_one_config_key_per_flagged_setting():
    serve = build_parser().subcommand("serve")
    flags = set()
    for _, s in settings_of(ServiceConfig):
        flags |= {f for f in (s.flag, s.off_flag) if f is not None}
    assert flags <= set(serve._option_string_actions)
    # A config key is a flag without its dashes: the settings' and serve's own switches.
    own = {"verbose", "log-format", "log-file"}
    assert set(keys_of(serve)) == {f.removeprefix("--") for f in flags} | own


def test_the_router_settings_the_service_carries_are_declared_once():
    for name in ("sysid", "debounce_s", "learning", "explore", "prepare"):
        assert setting_of(ServiceConfig, name) is setting_of(RouterConfig, name)
    config = ServiceConfig(debounce_s=0.5, learning="online", explore=0.1,
                           signing_key=bytes(32))
    router = config.router_config()
    assert (router.debounce_s, router.learning, router.explore) == (0.5, "online", 0.1)
    assert router.signing_required


@pytest.mark.parametrize("kwargs, message", [
    ({"debounce_s": 0}, "--debounce: expected a number in (0, 60], got 0"),
    ({"explore": 1.5}, "--explore: expected a number in [0, 1], got 1.5"),
    ({"explore": 0.2}, "--explore 0.2 needs --learning online"),
    ({"learning": "offline"}, "--learning: 'offline' is not one of model, online"),
    ({"sysid": 0}, "--sysid: expected an integer in 1..255, got 0"),
    ({"flows": ((1, 1),)}, "--flow: (1, 1): source and destination are the same sysid"),
    ({"o_min_m": 600.0}, "--o-min 600 is larger than --o-max 500"),
    ({"heartbeat_s": -1.0}, "heartbeat_s: expected a number in [0, 3600], got -1"),
    ({"packet_bytes": 0}, "--packet-bytes: expected an integer in 1..65535, got 0"),
])
def test_a_config_built_in_code_is_refused_for_what_the_command_line_refuses(kwargs, message):
    with pytest.raises(ValueError) as info:
        ServiceConfig(**kwargs)
    assert message in str(info.value)


def test_the_learning_modes_are_one_constant():
    serve = build_parser().subcommand("serve")
    assert tuple(serve._option_string_actions["--learning"].choices) == LEARNING_MODES


@pytest.mark.parametrize("argv, message", [
    (["--debounce", "1e308"], "argument --debounce: expected a number in (0, 60], got 1e+308"),
    (["--max-flows", "0"], "argument --max-flows: expected an integer in 1..64262, got 0"),
    (["--explore", "0.5"], "--explore 0.5 needs --learning online"),
    (["--learning", "offline"], "argument --learning: invalid choice: 'offline'"),
    (["--packet-bytes", "65536"],
     "argument --packet-bytes: expected an integer in 1..65535, got 65536"),
])
def test_a_bad_serve_value_exits_2_with_the_reason(argv, message, capsys):
    # In process: the command line is refused before the service would start.
    try:
        code = main(["serve", "--listen", "udpin:127.0.0.1:0", *argv])
    except SystemExit as exc:  # argparse's own refusals
        code = exc.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert message in err and "Traceback" not in err
