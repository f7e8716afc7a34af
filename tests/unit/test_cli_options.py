"""The help of every command-line option that sets a configuration field is that field's docstring
in shared/config.py (written once), never a second hand-written text beside it."""

from __future__ import annotations

from collections.abc import Iterator

import click
import pytest
from pydantic import BaseModel

from crossllm.cli import main
from crossllm.cli.options import FIELD_OPTIONS, config_help, field_help
from shared.config import ExperimentConfig, LlmConfig

NOT_FIELDS = {
    "config": "a preset, a comma list, 'all' or 'ablations': not one configuration's name",
    "llm": "chooses the policy writer (config, stub, local), not an LlmConfig",
    "endpoint": "the Zenoh router, not the LLM endpoint",
}
"""Options named like a configuration field that do not set it (their help is their own)."""


def _field_names(model: type[BaseModel]) -> set[str]:
    names = set()
    for name, info in model.model_fields.items():
        names.add(name)
        if isinstance(info.annotation, type) and issubclass(info.annotation, BaseModel):
            names |= _field_names(info.annotation)
    return names


def _options(command: click.Command, path: tuple[str, ...] = ()) -> Iterator[tuple[str, click.Option]]:
    if isinstance(command, click.Group):
        ctx = click.Context(command)
        for name in command.list_commands(ctx):  # crossllm.cli imports each command on first use
            sub = command.get_command(ctx, name)
            assert sub is not None, name
            yield from _options(sub, (*path, name))
        return
    for param in command.params:
        if isinstance(param, click.Option):
            assert param.name is not None
            yield " ".join(path), param


def test_field_help_is_the_attribute_docstring_on_one_line() -> None:
    assert field_help(ExperimentConfig, "rounds") == "K: rounds per experiment (= LLM calls per robot)."
    text = field_help(ExperimentConfig, "max_ticks")
    assert text.startswith("T_max: control ticks per round") and "\n" not in text and "  " not in text
    description = LlmConfig.model_fields["stub_faults"].description
    assert description and field_help(LlmConfig, "stub_faults") == " ".join(description.split())


def test_a_field_without_a_docstring_gives_no_help() -> None:
    assert ExperimentConfig.model_fields["gamma"].description is None
    with pytest.raises(ValueError, match="gamma has no docstring"):
        field_help(ExperimentConfig, "gamma")


def test_config_help_follows_a_dotted_path_and_adds_the_default() -> None:
    assert config_help("rounds") == "K: rounds per experiment (= LLM calls per robot). [30]"
    assert config_help("seed").endswith("[0]")
    assert config_help("llm.stub_faults") == field_help(LlmConfig, "stub_faults")  # default "": none shown


def test_every_option_that_sets_a_field_has_the_field_s_help() -> None:
    fields = _field_names(ExperimentConfig)
    checked = set()
    for command, option in _options(main):
        assert option.name is not None
        if option.name in FIELD_OPTIONS:
            assert option.help == config_help(FIELD_OPTIONS[option.name]), (
                f"crossllm {command} {option.opts[0]}: hand-written help {option.help!r}; "
                "declare it with crossllm.cli.options.config_option"
            )
            checked.add((command, option.name))
        elif option.name in fields:
            assert option.name in NOT_FIELDS, (
                f"crossllm {command} {option.opts[0]} is named like a configuration field: map it in "
                "FIELD_OPTIONS (its help then comes from the field's docstring) or list it in NOT_FIELDS"
            )
    assert {("run", "rounds"), ("run", "max_ticks"), ("run", "seed"), ("run", "stub_faults"),
            ("campaign", "rounds"), ("campaign", "max_ticks")} <= checked  # fmt: skip


def test_every_mapped_option_names_a_documented_field() -> None:
    for path in FIELD_OPTIONS.values():
        assert config_help(path)  # raises for a path that is not a field or has no docstring
