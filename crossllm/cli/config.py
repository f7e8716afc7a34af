"""`crossllm config` and `crossllm presets`: what a configuration resolves to, and the presets."""

from __future__ import annotations

from pathlib import Path

import click
import orjson

from crossllm.cli.options import build_configs, config_file_option, config_preset_option, fail, set_option
from shared.config import PRESETS, ConfigError


@click.command("config")
@config_preset_option
@config_file_option
@set_option
def show_config(config: str | None, config_file: Path | None, sets: tuple[str, ...]) -> None:
    """Print the fully resolved configuration as JSON (nothing is run)."""
    try:
        configs = build_configs(config, config_file, sets, {})
    except (ConfigError, ValueError) as exc:
        fail(str(exc))
    for cfg in configs:
        data = cfg.model_dump(mode="json")
        data["roster"] = [slot.model_dump(mode="json") for slot in cfg.robots]
        click.echo(orjson.dumps(data, option=orjson.OPT_INDENT_2).decode())


@click.command()
def presets() -> None:
    """List the named presets and their factor values."""
    for name, factors in PRESETS.items():
        click.echo(f"{name}: " + ", ".join(f"{k}={v}" for k, v in factors.items()))
