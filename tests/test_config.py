"""Config precedence: defaults < file < environment < command line; typos are errors."""
import argparse
import dataclasses
import json
import tomllib
import typing

import pytest

from shared import config
from shared.config import DEFAULTS_FILE, Config, ConfigError, FilterSection, LinkSection, load_config
from cli.main import build_parser, overrides


def test_defaults_have_every_section():
    cfg = load_config(env={})
    for section in ("bus", "zenoh", "runtime", "camera", "replay", "backbone", "memory", "filter", "outbox", "ui"):
        assert getattr(cfg, section), section
    assert cfg.zenoh.shared_memory is False
    assert cfg.runtime.torch_threads == 1


def test_precedence(tmp_path):
    f = tmp_path / "my.toml"
    f.write_text("[filter]\nthreshold = 0.7\ntarget_ratio = 0.2\n[bus]\nrobot_id = 'ugv1'\n")
    cfg = load_config(f, env={"AIRINT__FILTER__TARGET_RATIO": "0.3", "AIRINT__BUS__ROBOT_ID": "ugv2"})
    assert cfg.filter.threshold == 0.7
    assert cfg.filter.target_ratio == 0.3
    assert cfg.bus.robot_id == "ugv2"           # bare word from the environment is a string
    cfg.override({("filter", "threshold"): 0.9, ("filter", "smoothing"): None})
    assert cfg.filter.threshold == 0.9 and cfg.filter.smoothing == 1


def test_config_env_var_names_the_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[memory]\nsize = 42\n")
    assert load_config(env={"AIRINT_CONFIG": str(f)}).memory.size == 42


@pytest.mark.parametrize("text, match", [
    ("[filtre]\nthreshold = 1.0\n", r"unknown section \[filtre\]"),
    ("[filter]\nthreshhold = 1.0\n", "unknown key filter.threshhold"),
    ("[filter]\nthreshold = 'high'\n", "filter.threshold: expected float"),
    ("[zenoh]\nshared_memory = 1\n", "expected true/false"),
    ("[filter\n", "not valid TOML"),
])
def test_bad_files(tmp_path, text, match):
    f = tmp_path / "bad.toml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=match):
        load_config(f, env={})


def test_missing_file_and_bad_env():
    with pytest.raises(ConfigError, match="config file not found"):
        load_config("/nonexistent/airint.toml", env={})
    with pytest.raises(ConfigError, match="expected AIRINT__SECTION__KEY"):
        load_config(env={"AIRINT__FILTER": "1"})
    with pytest.raises(ConfigError, match="memory.size: expected int"):
        load_config(env={"AIRINT__MEMORY__SIZE": "many"})


def test_cli_flags_map_to_config_keys():
    args = build_parser().parse_args(["robot", "filter", "--robot-id", "ugv3", "--threshold", "0.4",
                                      "--connect", "tcp/127.0.0.1:1234"])
    cfg = load_config(env={}).override(overrides(args))
    assert cfg.bus.robot_id == "ugv3"
    assert cfg.filter.threshold == 0.4
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:1234"]


def test_every_subcommand_has_help(capsys):
    parser = build_parser()
    for argv in (["--help"], ["router", "--help"], ["robot", "--help"], ["robot", "camera", "--help"],
                 ["robot", "filter", "--help"], ["eval", "aucop", "--help"], ["eval", "interest", "--help"],
                 ["replay", "export", "--help"], ["run", "--help"], ["bench", "--help"], ["fetch-weights", "--help"]):
        with pytest.raises(SystemExit) as e:
            parser.parse_args(argv)
        assert e.value.code == 0
        out = capsys.readouterr().out
        assert "usage: airint" in out, argv


def _all_parsers(parser, path=("airint",)):
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _all_parsers(sub, path + (name,))


def test_every_option_of_every_subcommand_explains_itself():
    for path, parser in _all_parsers(build_parser()):
        for action in parser._actions:
            if action.option_strings and not isinstance(action, argparse._HelpAction):
                assert action.help, f"{' '.join(path)} {action.option_strings[0]} has no help"


def _toml_value(v) -> str:
    """A value as TOML (and as an AIRINT__SECTION__KEY value): JSON strings and lists are TOML."""
    return ("true" if v else "false") if isinstance(v, bool) else json.dumps(v)


def _changed(v):
    """A value of the same type that differs from ``v``."""
    if isinstance(v, bool):
        return not v
    if isinstance(v, (int, float)):
        return v + 1 if isinstance(v, int) else v + 0.5
    if isinstance(v, list):
        return v + ["extra"]
    return v + "-x"


def test_sections_are_typed_attributes():
    cfg = load_config(env={})
    assert isinstance(cfg.filter, FilterSection) and isinstance(cfg.link, LinkSection)
    assert cfg.filter.threshold == 0.5 and isinstance(cfg.filter.threshold, float)
    assert cfg.link.priority_bands == ["0-3", "4-7"]
    assert cfg.outbox.max_bytes == 50_000_000 and cfg.camera.loop is True
    with pytest.raises(dataclasses.FrozenInstanceError):
        cfg.filter.threshold = 0.9                       # changes go through override(), which checks them
    with pytest.raises(TypeError):
        cfg["filter"]                                    # one way to read: attributes


def test_dataclasses_and_airint_toml_have_the_same_keys():
    with open(DEFAULTS_FILE, "rb") as f:
        toml = tomllib.load(f)
    sections = typing.get_type_hints(Config)
    assert set(sections) == set(toml)
    for name, cls in sections.items():
        fields = {f.name for f in dataclasses.fields(cls)}
        assert fields == set(toml[name]), (name, fields ^ set(toml[name]))
    # and every default has its declared type (airint.toml is the only place defaults are written)
    defaults = load_config(env={}).as_dict()
    for name, cls in sections.items():
        hints = typing.get_type_hints(cls)
        for key, value in defaults[name].items():
            assert isinstance(value, typing.get_origin(hints[key]) or hints[key]), f"{name}.{key}"


def test_a_defaults_file_out_of_step_with_the_dataclasses_is_an_error(tmp_path, monkeypatch):
    text = DEFAULTS_FILE.read_text()
    missing = tmp_path / "missing.toml"
    missing.write_text(text.replace("threshold = 0.5 ", "# threshold = 0.5 "))
    monkeypatch.setattr(config, "DEFAULTS_FILE", missing)
    with pytest.raises(ConfigError, match="filter.threshold declared in shared/config.py but without a default"):
        load_config(env={})
    extra = tmp_path / "extra.toml"
    extra.write_text(text.replace("[filter]\n", "[filter]\nnew_knob = 1\n"))
    monkeypatch.setattr(config, "DEFAULTS_FILE", extra)
    with pytest.raises(ConfigError, match="unknown key filter.new_knob"):
        load_config(env={})


def test_env_overrides_a_list_and_a_float_given_as_int():
    cfg = load_config(env={"AIRINT__LINK__PRIORITY_BANDS": '["0-1", "2-7"]', "AIRINT__ZENOH__LISTEN": "[]",
                           "AIRINT__FILTER__THRESHOLD": "1", "AIRINT__LINK__LOSS_PCT": "30"})
    assert cfg.link.priority_bands == ["0-1", "2-7"] and cfg.zenoh.listen == []
    assert cfg.filter.threshold == 1.0 and type(cfg.filter.threshold) is float
    assert cfg.link.loss_pct == 30.0 and type(cfg.link.loss_pct) is float
    with pytest.raises(ConfigError, match="environment: link.priority_bands: expected a list of str"):
        load_config(env={"AIRINT__LINK__PRIORITY_BANDS": "[0, 1]"})
    with pytest.raises(ConfigError, match="environment: zenoh.connect: expected a list"):
        load_config(env={"AIRINT__ZENOH__CONNECT": "tcp/10.0.0.1:7447"})
    with pytest.raises(ConfigError, match="environment: memory.size: expected int"):
        load_config(env={"AIRINT__MEMORY__SIZE": "1.5"})


def test_every_key_can_be_overridden_from_the_environment_and_a_file(tmp_path):
    defaults = load_config(env={}).as_dict()
    changed = {s: {k: _changed(v) for k, v in keys.items()} for s, keys in defaults.items()}
    env = {f"AIRINT__{s.upper()}__{k.upper()}": _toml_value(v) for s, keys in changed.items() for k, v in keys.items()}
    assert load_config(env=env).as_dict() == changed
    f = tmp_path / "all.toml"
    f.write_text("".join(f"[{s}]\n" + "".join(f"{k} = {_toml_value(v)}\n" for k, v in keys.items())
                         for s, keys in changed.items()))
    assert load_config(f, env={}).as_dict() == changed       # as_dict() written as TOML loads back the same


def test_unknown_key_in_a_user_file_is_rejected_naming_file_and_key(tmp_path):
    f = tmp_path / "user.toml"
    f.write_text("[link]\npriority_band = []\n")
    with pytest.raises(ConfigError, match=rf"{f}: unknown key link.priority_band"):
        load_config(f, env={})


def test_override_checks_like_the_other_layers_and_as_dict_is_a_copy():
    cfg = load_config(env={})
    with pytest.raises(ConfigError, match="command line: filter.threshold: expected float"):
        cfg.override({("filter", "threshold"): "high"})
    with pytest.raises(ConfigError, match="command line: unknown key filter.treshold"):
        cfg.override({("filter", "treshold"): 0.4})
    assert cfg.filter.threshold == 0.5
    assert cfg.override({("filter", "threshold"): 1}).filter.threshold == 1.0
    d = cfg.as_dict()
    d["zenoh"]["connect"].append("tcp/10.0.0.9:7447")
    assert cfg.zenoh.connect == ["tcp/127.0.0.1:7447"]
