"""Config precedence: defaults < file < environment < command line; typos are errors."""
import argparse

import pytest

from shared.config import ConfigError, load_config
from cli.main import build_parser, overrides


def test_defaults_have_every_section():
    cfg = load_config(env={})
    for section in ("bus", "zenoh", "runtime", "camera", "replay", "backbone", "memory", "filter", "outbox", "ui"):
        assert cfg[section], section
    assert cfg["zenoh"]["shared_memory"] is False
    assert cfg["runtime"]["torch_threads"] == 1


def test_precedence(tmp_path):
    f = tmp_path / "my.toml"
    f.write_text("[filter]\nthreshold = 0.7\ntarget_ratio = 0.2\n[bus]\nrobot_id = 'ugv1'\n")
    cfg = load_config(f, env={"AIRINT__FILTER__TARGET_RATIO": "0.3", "AIRINT__BUS__ROBOT_ID": "ugv2"})
    assert cfg["filter"]["threshold"] == 0.7
    assert cfg["filter"]["target_ratio"] == 0.3
    assert cfg["bus"]["robot_id"] == "ugv2"           # bare word from the environment is a string
    cfg.override({("filter", "threshold"): 0.9, ("filter", "smoothing"): None})
    assert cfg["filter"]["threshold"] == 0.9 and cfg["filter"]["smoothing"] == 1


def test_config_env_var_names_the_file(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text("[memory]\nsize = 42\n")
    assert load_config(env={"AIRINT_CONFIG": str(f)})["memory"]["size"] == 42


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
    assert cfg["bus"]["robot_id"] == "ugv3"
    assert cfg["filter"]["threshold"] == 0.4
    assert cfg["zenoh"]["connect"] == ["tcp/127.0.0.1:1234"]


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
