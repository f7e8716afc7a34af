"""Every service's command line is click's, with dashed options only; the HTTP servers' options are
generated from their settings models (one per field, the field's docstring as help, its STUB_* /
LOCAL_LLM_* variable still read); `--config`, `--config-file` and `--set` are defined once for the
world and the tool (services/options.py)."""

from __future__ import annotations

import importlib
import re
from typing import Any

import click
import pytest
from click.testing import CliRunner
from pydantic_settings import BaseSettings

from crossllm.cli import main as crossllm_main
from crossllm.launch import SERVICE_MODULES
from services import options
from services.llm_stub.settings import StubServerSettings
from services.local_llm import LocalLlmSettings

SERVERS: list[tuple[str, type[BaseSettings]]] = [
    ("services.llm_stub", StubServerSettings),
    ("services.local_llm", LocalLlmSettings),
]
ENV_ONLY = {"api_key"}  # both servers' bearer key: never an option


def _command(module: str) -> click.Command:
    command = importlib.import_module(module).main
    assert isinstance(command, click.Command), f"{module}.main is not a click command"
    return command


def _flags(text: str) -> list[str]:
    return re.findall(r"(?<![\w-])--[A-Za-z0-9][\w-]*", text)


@pytest.mark.parametrize("module", sorted(SERVICE_MODULES.values()))
def test_every_service_help_exits_0_and_shows_only_dashed_options(module: str) -> None:
    result = CliRunner().invoke(_command(module), ["--help"], prog_name=f"python -m {module}")
    assert result.exit_code == 0, result.output
    assert result.output.startswith(f"Usage: python -m {module} [OPTIONS]")
    flags = _flags(result.output)
    assert "--help" in flags
    assert [f for f in flags if "_" in f] == []
    for param in _command(module).params:  # the declared ones too, not only what the help shows
        assert all("_" not in opt for opt in param.opts + param.secondary_opts), param.opts


@pytest.mark.parametrize(("module", "settings"), SERVERS)
def test_each_settings_field_has_exactly_one_option_with_its_docstring(
    module: str, settings: type[BaseSettings]
) -> None:
    params = [p for p in _command(module).params if isinstance(p, click.Option) and p.name != "help"]
    assert sorted(p.name or "" for p in params) == sorted(set(settings.model_fields) - ENV_ONLY)
    for field in settings.model_fields:
        mine = [p for p in params if p.name == field]
        if field in ENV_ONLY:
            assert mine == []
            continue
        (option,) = mine
        assert option.opts == ["--" + field.replace("_", "-")]
        env = options.env_name(settings, field)
        assert env == f"{settings.model_config['env_prefix']}{field}".upper()
        assert option.help is not None
        assert option.help.startswith(f"{options.field_help(settings, field)} [{env}]")
        assert option.default is None  # an option not given leaves the field to the environment


def test_the_stub_port_option_is_the_port_field_s() -> None:
    (port,) = [p for p in _command("services.llm_stub").params if p.name == "port"]
    assert port.opts == ["--port"]
    assert port.help == "TCP port (0 = any free port). [STUB_PORT]  [default: 8000]"


def _run_stub(monkeypatch: pytest.MonkeyPatch, args: list[str], env: dict[str, str]) -> tuple[Any, Any]:
    from services.llm_stub import server

    seen: list[StubServerSettings] = []
    monkeypatch.setattr(server, "serve", lambda settings, ready_file=None: seen.append(settings))
    result = CliRunner().invoke(server.main, args, env=env)
    return result, (seen[0] if seen else None)


def test_an_option_beats_its_variable_which_beats_the_default(monkeypatch: pytest.MonkeyPatch) -> None:
    env = {"STUB_PORT": "8123", "STUB_MODELS": "a,b", "STUB_STRICT_MODELS": "true", "STUB_SEED": "4"}
    result, from_env = _run_stub(monkeypatch, [], env)
    assert result.exit_code == 0, result.output
    assert (from_env.port, from_env.models, from_env.strict_models) == (8123, ["a", "b"], True)
    assert from_env.seed == 4
    assert from_env.latency_ms == 0.0  # neither given: the model's default
    result, given = _run_stub(monkeypatch, ["--port", "9000", "--no-strict-models", "--http-500", "0.2"], env)
    assert result.exit_code == 0, result.output
    assert (given.port, given.strict_models, given.http_500, given.seed) == (9000, False, 0.2, 4)


def test_a_bad_value_is_a_usage_error_naming_the_option_or_the_variable(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    result, settings = _run_stub(monkeypatch, ["--port", "70000"], {})
    assert result.exit_code == 2 and settings is None
    assert "--port: Input should be less than or equal to 65535" in result.output
    result, _ = _run_stub(monkeypatch, [], {"STUB_HTTP_429": "2"})
    assert result.exit_code == 2 and "STUB_HTTP_429: Input should be less than or equal to 1" in result.output
    result, _ = _run_stub(monkeypatch, ["--http_500", "0.2"], {})  # the old underscore spelling is gone
    assert result.exit_code == 2 and "No such option '--http_500'" in result.output


@pytest.mark.parametrize("spelling", ["--api-key", "--api_key", "--api-key=k"])
def test_a_key_on_the_command_line_is_refused_naming_its_variable(
    monkeypatch: pytest.MonkeyPatch, spelling: str
) -> None:
    result, settings = _run_stub(monkeypatch, [spelling, "k"] if "=" not in spelling else [spelling], {})
    assert result.exit_code == 2 and settings is None
    assert "--api-key is never given on the command line" in result.output
    assert "set STUB_API_KEY" in result.output
    result, settings = _run_stub(monkeypatch, [], {"STUB_API_KEY": "k"})
    assert result.exit_code == 0 and settings is not None and settings.api_key == "k"


def _option(command: click.Command, name: str) -> click.Option:
    (option,) = [p for p in command.params if isinstance(p, click.Option) and p.name == name]
    return option


def test_the_world_and_the_tool_share_the_configuration_options() -> None:
    world = _command("services.world")
    run = crossllm_main.get_command(None, "run")
    assert run is not None
    for name, envvar in [("config_file", "CROSSLLM_CONFIG_FILE"), ("sets", None)]:
        mine, tools = _option(world, name), _option(run, name)
        assert mine.opts == tools.opts and mine.metavar == tools.metavar
        assert mine.envvar == envvar and tools.envvar is None
        assert mine.help == (f"{tools.help} [{envvar}]" if envvar else tools.help)
    preset = _option(world, "config")
    assert preset.envvar == "CROSSLLM_CONFIG" and preset.help is not None
    assert preset.help.startswith("Preset (`crossllm presets`) [the config file's preset, else C4].")
    several = _option(run, "config").help
    assert several is not None and several.startswith("Preset (`crossllm presets`), a comma list, 'all'")
