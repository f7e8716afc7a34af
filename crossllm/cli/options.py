"""What the commands share: failing with exit 2, the configuration options (services/options.py's,
which the world service takes too), and the help of every option that sets a configuration field,
taken from that field's docstring in shared/config.py (written once, there: the models keep their
attribute docstrings as field descriptions; `field_help` reads one)."""

from __future__ import annotations

import os
import sys
import tempfile
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, NoReturn, TypeVar

import click
from pydantic import BaseModel

from crossllm.launch import check_run_id
from services import options as service_options
from services.bus.endpoint import check_endpoint
from services.options import field_help
from shared.config import (
    ExperimentConfig,
    load_config_file,
    parse_override,
    preset_names,
    resolve_config,
)
from shared.ros2 import check_domain

F = TypeVar("F", bound=Callable[..., Any])


def fail(message: str) -> NoReturn:
    """A usage error: the message on stderr, exit 2."""
    click.echo(f"crossllm: error: {message}", err=True)
    sys.exit(2)


# -- help from the configuration's docstrings -----------------------------------------------
FIELD_OPTIONS = {
    "rounds": "rounds",
    "max_ticks": "max_ticks",
    "seed": "seed",
    "stub_faults": "llm.stub_faults",
}
"""Option (its parameter name, in every command) -> the ExperimentConfig field it sets, dotted."""


def config_help(path: str) -> str:
    """The help of an option that sets ExperimentConfig's field `path` (dotted: `llm.stub_faults`):
    the field's docstring, and its default in brackets unless it is empty."""
    model: type[BaseModel] = ExperimentConfig
    *parents, name = path.split(".")
    for parent in parents:
        annotation = model.model_fields[parent].annotation
        assert isinstance(annotation, type) and issubclass(annotation, BaseModel), path
        model = annotation
    text = field_help(model, name)
    default = model.model_fields[name].default
    return f"{text} [{default}]" if default not in ("", None) else text


def config_option(*decls: str, **kwargs: Any) -> Callable[[F], F]:
    """`click.option` for an option of FIELD_OPTIONS: its help is the field's (`config_help`)."""
    name = click.Option(list(decls)).name
    assert name in FIELD_OPTIONS, name
    return click.option(*decls, help=config_help(FIELD_OPTIONS[name]), **kwargs)


# -- the configuration options (written once in services/options.py: the world takes them too) -
config_preset_option = service_options.config_preset_option()
config_file_option = service_options.config_file_option()
set_option = service_options.set_option


def build_configs(
    config: str | None,
    config_file: Path | None,
    sets: Sequence[str],
    flags: dict[str, Any],
) -> list[ExperimentConfig]:
    """The configurations one invocation asks for, each fully resolved and validated."""
    file_values = load_config_file(config_file) if config_file else {}
    where = f"config file {config_file}" if config_file else "command line"
    overrides = [parse_override(item) for item in sets]
    overrides += [(key, value) for key, value in flags.items() if value is not None]
    names: list[str | None] = (
        list(preset_names(config)) if config else [None]
    )  # None: the file's preset, or C4
    return [resolve_config(name, file_values, overrides, where=where) for name in names]


# -- refusing bad arguments before anything starts -------------------------------------------
ENDPOINT_ENV = "CROSSLLM_ENDPOINT"
"""The shared Zenoh router a run joins instead of starting its own (what `--endpoint` sets)."""


def _bad(param: click.Parameter | None, exc: ValueError) -> click.BadParameter:
    return click.BadParameter(str(exc), param=param)


def endpoint_callback(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """`--endpoint`: a Zenoh endpoint (port 0: a router of the run's own on a free port)."""
    if value is None:
        return None
    try:
        return check_endpoint(value, "endpoint", any_port=True)
    except ValueError as exc:
        raise _bad(param, exc) from None


def run_id_callback(ctx: click.Context, param: click.Parameter, value: str | None) -> str | None:
    """`--run-id`: a safe name (`check_run_id`): it names a directory and a key chunk."""
    if value is None:
        return None
    try:
        return check_run_id(value)
    except ValueError as exc:
        raise _bad(param, exc) from None


def ros_domain_callback(ctx: click.Context, param: click.Parameter, value: int) -> int:
    """`--ros-domain-id` (or ROS_DOMAIN_ID): a ROS 2 domain id, 0-232."""
    try:
        return check_domain(value, f"{param.opts[0]} (or ROS_DOMAIN_ID)")
    except ValueError as exc:
        raise _bad(param, exc) from None


def out_dir_callback(ctx: click.Context, param: click.Parameter, value: Path | None) -> Path | None:
    """`--out`: a directory this process can create or write (`check_out_dir`)."""
    if value is None:
        return None
    try:
        return check_out_dir(value, param.opts[0])
    except ValueError as exc:
        raise _bad(param, exc) from None


def check_out_dir(path: Path, what: str) -> Path:
    """`path` if it is a directory this process can write, or can create: its nearest existing
    ancestor is a writable directory. ValueError otherwise (a file, a file on the way, no write
    permission), before a run writes anything there."""
    probe = path
    while not probe.exists() and probe != probe.parent:
        if probe.is_symlink():  # a dangling link
            raise ValueError(f"{what} {path}: {probe} is a broken symbolic link")
        probe = probe.parent
    if not probe.is_dir():
        raise ValueError(f"{what} {path}: {probe} is not a directory")
    if not os.access(probe, os.W_OK | os.X_OK):
        raise ValueError(f"{what} {path}: {probe} is not writable")
    try:  # access() says yes to root everywhere, even in /proc: a directory made and removed says
        tempfile.TemporaryDirectory(dir=probe, prefix=".crossllm-probe-").cleanup()
    except OSError as exc:
        raise ValueError(f"{what} {path}: cannot create a directory in {probe} ({exc.strerror})") from None
    return path
