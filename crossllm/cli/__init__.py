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

import click  # noqa: E402

from crossllm.cli.campaign import campaign_cmd  # noqa: E402
from crossllm.cli.config import presets, show_config  # noqa: E402
from crossllm.cli.record import record_cmd  # noqa: E402
from crossllm.cli.replay import replay_cmd  # noqa: E402
from crossllm.cli.report import report_cmd  # noqa: E402
from crossllm.cli.run import run  # noqa: E402
from crossllm.cli.secure import secure_group  # noqa: E402
from crossllm.cli.serve import serve_cmd  # noqa: E402
from crossllm.cli.watch import stop_cmd, watch_cmd  # noqa: E402
from crossllm.view.cli import view  # noqa: E402
from services.options import CONTEXT  # noqa: E402


@click.group(context_settings=CONTEXT)
def main() -> None:
    """crossllm: one LLM per robot, UCB-guided refinement, a policy-conditioned Double DQN."""


for _command in (run, campaign_cmd, report_cmd, show_config, serve_cmd, secure_group, watch_cmd, stop_cmd,
                 presets, view, record_cmd, replay_cmd):  # fmt: skip
    main.add_command(_command)

__all__ = ["main"]
