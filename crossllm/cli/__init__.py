"""The `crossllm` command line: one file per command group; each parses its options, calls one
function of the package that does the work, and maps its errors to exit codes (2: bad input).

- `run`      — `crossllm run` (with --resume, --replay-llm, --llm local): crossllm/launch/;
- `campaign` — `crossllm campaign`: crossllm/campaign;
- `report`   — `crossllm report`: crossllm/report;
- `config`   — `crossllm config`, `crossllm presets`: shared/config.py;
- `serve`    — `crossllm serve ROLE`: one service, `python -m services.ROLE`;
- `secure`   — `crossllm secure init`: crossllm/secure.py;
- `watch`    — `crossllm watch`, `crossllm stop`: a run from any machine that reaches its router;
- `record`   — `crossllm record`: a run already going into an MCAP file (services/recorder.py);
- `replay`   — `crossllm replay FILE`: a recording back onto a bus as a live run (crossllm/bus_replay.py);
- `options`  — what they share: the configuration options, help from the configuration's docstrings.

`crossllm view` lives beside its page, in crossllm/view/cli.py.
"""

from __future__ import annotations

from crossllm import prestart

prestart.prestart()  # a distributed `crossllm run`: the zygote imports while the rest of the tool does

import importlib  # noqa: E402

import click  # noqa: E402

from services.options import CONTEXT  # noqa: E402

COMMANDS = {  # name -> (module, attribute): a command's module is imported only when it runs
    "run": ("crossllm.cli.run", "run"),
    "campaign": ("crossllm.cli.campaign", "campaign_cmd"),
    "report": ("crossllm.cli.report", "report_cmd"),
    "config": ("crossllm.cli.config", "show_config"),
    "serve": ("crossllm.cli.serve", "serve_cmd"),
    "secure": ("crossllm.cli.secure", "secure_group"),
    "watch": ("crossllm.cli.watch", "watch_cmd"),
    "stop": ("crossllm.cli.watch", "stop_cmd"),
    "presets": ("crossllm.cli.config", "presets"),
    "view": ("crossllm.view.cli", "view"),
    "record": ("crossllm.cli.record", "record_cmd"),
    "replay": ("crossllm.cli.replay", "replay_cmd"),
}
"""A distributed `crossllm run` imports what `run` needs, not every command's code (start-up)."""


class LazyGroup(click.Group):
    """A group whose commands are imported on first use (`COMMANDS`); `--help` imports them all."""

    def list_commands(self, ctx: click.Context) -> list[str]:
        return sorted({*COMMANDS, *self.commands})

    def get_command(self, ctx: click.Context | None, cmd_name: str) -> click.Command | None:
        if cmd_name not in self.commands and cmd_name in COMMANDS:
            module, attribute = COMMANDS[cmd_name]
            command = getattr(importlib.import_module(module), attribute)
            assert isinstance(command, click.Command) and command.name == cmd_name, cmd_name
            self.add_command(command)
        return self.commands.get(cmd_name)


@click.group(cls=LazyGroup, context_settings=CONTEXT)
def main() -> None:
    """crossllm: one LLM per robot, UCB-guided refinement, a policy-conditioned Double DQN."""


__all__ = ["COMMANDS", "main"]
