"""Command-line options written once, for the services and for the tool (crossllm imports this
module; services never import crossllm):

- `field_help`: an option's help is its model field's docstring (the models keep their attribute
  docstrings as field descriptions, `use_attribute_docstrings=True`);
- `settings_command`: a click command whose options are a pydantic-settings model's fields, one
  `--dashed-name` option per field, its help the field's docstring, its environment variable the
  model's (`STUB_PORT`, `LOCAL_LLM_N_THREADS`): the HTTP servers `python -m services.llm_stub` and
  `python -m services.local_llm`;
- `config_preset_option`, `config_file_option`, `set_option`: `--config`, `--config-file` and
  `--set`, of `crossllm run` / `config` / `campaign` and of the world service alike.

Only click and pydantic here: the stub LLM's process imports this and nothing of Zenoh.
"""

from __future__ import annotations

import types
import typing
from collections.abc import Callable, Collection, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal, TypeVar

import click
from pydantic import BaseModel, ValidationError

if TYPE_CHECKING:  # the servers' settings models import it; `crossllm run` needs none of it
    from pydantic_settings import BaseSettings

F = TypeVar("F", bound=Callable[..., Any])
S = TypeVar("S", bound="BaseSettings")

CONTEXT: dict[str, Any] = {"help_option_names": ["-h", "--help"]}
"""The context settings of every command: `-h` is `--help`."""


def field_help(model: type[BaseModel], name: str) -> str:
    """The docstring of `model`'s field `name`, on one line (ValueError when it has none: an option
    must not go without help because a field lost its docstring)."""
    description = model.model_fields[name].description
    if not description:
        raise ValueError(f"{model.__name__}.{name} has no docstring to serve as an option's help")
    return " ".join(description.split())


# -- options from a settings model ------------------------------------------------------------
def option_name(field: str) -> str:
    """`api_key_file` -> `--api-key-file`."""
    return "--" + field.replace("_", "-")


def env_name(settings: type[BaseSettings], field: str) -> str:
    """The environment variable of `settings`' field `field` (the model's env prefix, upper case)."""
    return f"{settings.model_config.get('env_prefix', '')}{field}".upper()


def _base_type(annotation: Any) -> Any:
    """`X | None` -> X (any other annotation as it is)."""
    if isinstance(annotation, types.UnionType) or typing.get_origin(annotation) is typing.Union:
        args = [a for a in typing.get_args(annotation) if a is not type(None)]
        if len(args) == 1:
            return args[0]
    return annotation


def _param_type(annotation: Any) -> click.ParamType[Any]:
    base = _base_type(annotation)
    if typing.get_origin(base) is Literal:
        return click.Choice([str(v) for v in typing.get_args(base)])
    if base is int:
        return click.INT
    if base is float:
        return click.FLOAT
    if base is Path:
        return click.Path(path_type=Path)
    return click.STRING  # str, and a list given as `a,b` or a JSON list (the model's validator splits it)


def _shown_default(settings: type[BaseSettings], field: str) -> str | None:
    info = settings.model_fields[field]
    value = info.get_default(call_default_factory=True)
    if value is None or value == "":
        return None
    if isinstance(value, bool):
        return str(value).lower()
    if isinstance(value, list | tuple):
        return ",".join(str(v) for v in value)
    return str(value)


def settings_option(settings: type[BaseSettings], field: str) -> click.Option:
    """The option of `settings`' field `field`: `--dashed-name` (a bool: `--name/--no-name`), its
    help the field's docstring, then its environment variable and its default. It has no default
    of its own: an option not given leaves the field to the environment, then to the model."""
    info = settings.model_fields[field]
    text = f"{field_help(settings, field)} [{env_name(settings, field)}]"
    shown = _shown_default(settings, field)
    if shown is not None:
        text += f"  [default: {shown}]"
    name = option_name(field)
    if _base_type(info.annotation) is bool:
        return click.Option([f"{name}/--no-{name[2:]}", field], default=None, help=text)
    param_type = _param_type(info.annotation)
    metavar = "A,B,..." if typing.get_origin(_base_type(info.annotation)) is list else None
    return click.Option([name, field], type=param_type, default=None, metavar=metavar, help=text)


class SettingsCommand(click.Command):
    """A command whose options are the fields of a settings model (`settings_command`); it refuses
    any spelling of an environment-only field (a secret: other users can read a process's argv)."""

    def __init__(self, *args: Any, env_only: dict[str, str], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.env_only = env_only  # field -> its environment variable

    def parse_args(self, ctx: click.Context, args: list[str]) -> list[str]:
        for arg in args:
            if arg == "--":
                break
            for field, env in self.env_only.items():
                spellings = (option_name(field), "--" + field)
                if arg.split("=", 1)[0] in spellings:
                    raise click.UsageError(
                        f"{option_name(field)} is never given on the command line (other users can "
                        f"read a process's arguments): set {env}",
                        ctx,
                    )
        return super().parse_args(ctx, args)


def _invalid(exc: ValidationError, settings: type[BaseSettings], given: Collection[str],
             env_only: Collection[str]) -> str:  # fmt: skip
    """What is wrong, by option (given on the command line) or environment variable."""
    lines = []
    for error in exc.errors():
        field = str(error["loc"][0]) if error["loc"] else ""
        if field not in settings.model_fields:
            lines.append(error["msg"])
            continue
        where = option_name(field) if field in given else env_name(settings, field)
        shown = "" if field in env_only else f" (got {error['input']!r})"
        lines.append(f"{where}: {error['msg']}{shown}")
    return "invalid settings: " + "; ".join(lines)


def settings_command(
    settings: type[S], *, env_only: Sequence[str] = (), name: str | None = None
) -> Callable[[Callable[[S], Any]], SettingsCommand]:
    """Decorate `fn(settings)` into a click command with an option per field of `settings`
    (`settings_option`) but the `env_only` ones (secrets: read from their environment variable
    only, listed at the end of the help). An option given wins over its environment variable,
    which wins over the model's default, exactly as the model alone reads the environment; a value
    the model refuses is a usage error (exit 2) naming the option or the variable."""

    def decorate(fn: Callable[[S], Any]) -> SettingsCommand:
        def callback(**values: Any) -> Any:
            given = {field: value for field, value in values.items() if value is not None}
            try:
                built = settings(**given)
            except ValidationError as exc:
                message = _invalid(exc, settings, given, env_only)
                raise click.UsageError(message, click.get_current_context()) from None
            return fn(built)

        secret = {field: env_name(settings, field) for field in env_only}
        epilog = "\n\n".join(
            f"{env} (environment only): {field_help(settings, field)}" for field, env in secret.items()
        )
        return SettingsCommand(
            name or fn.__name__,
            callback=callback,
            params=[settings_option(settings, f) for f in settings.model_fields if f not in secret],
            help=fn.__doc__,
            epilog=epilog or None,
            context_settings=CONTEXT,
            env_only=secret,
        )

    return decorate


# -- the configuration options: the tool's commands and the world service ----------------------
def _with_env(text: str, envvar: str | None) -> str:
    return f"{text} [{envvar}]" if envvar else text


def config_preset_option(*, several: bool = True, envvar: str | None = None) -> Callable[[F], F]:
    """`--config`: the preset; with `several` (the tool's commands) also a comma list, 'all' or
    'ablations'; the world runs one configuration, so it takes one name (from `envvar` too)."""
    what = "Preset (`crossllm presets`)"
    if several:
        what += ", a comma list, 'all' (C1-C4) or 'ablations' (C4 variants, baselines)"
    help_text = _with_env(f"{what} [the config file's preset, else C4].", envvar)
    return click.option("--config", "config", envvar=envvar, default=None, help=help_text)


def config_file_option(*, envvar: str | None = None) -> Callable[[F], F]:
    """`--config-file`: a TOML or JSON file of factor values (from `envvar` too, when given)."""
    return click.option(
        "--config-file", envvar=envvar, type=click.Path(path_type=Path, dir_okay=False),
        help=_with_env("TOML or JSON file of factor values (keys as in `crossllm config`).", envvar),
    )  # fmt: skip


set_option = click.option(
    "--set", "sets", multiple=True, metavar="KEY=VALUE",
    help="Override one factor, dotted keys allowed (e.g. --set ucb_c=2.8 --set world.topology=torus).",
)  # fmt: skip
"""`--set KEY=VALUE`, repeatable: the last layer over preset and file."""
