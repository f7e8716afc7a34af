"""The flood nemesis (issue #9, item 2): hostile messages on every key of one run, at a bounded rate.

    python -m crossllm.testing.nemesis.flood --run-id RUN --connect tcp/127.0.0.1:7447 --messages 10000

`Flooder` (flooder.py) joins the run's bus, captures its real messages and sends; `Forger`
(forge.py) makes each hostile message from the `examples`, the `corruptions`, replays and
detectable mutations; `vocabulary` names the payload kinds and keys; `FloodReport` (report.py)
counts what was sent; cli.py is the command. flooder.py's docstring says what is sent and what never.
"""

from crossllm.testing.nemesis.flood.cli import main
from crossllm.testing.nemesis.flood.corruptions import corrupt
from crossllm.testing.nemesis.flood.examples import example, generic, message_models
from crossllm.testing.nemesis.flood.flooder import Flooder
from crossllm.testing.nemesis.flood.report import FloodReport
from crossllm.testing.nemesis.flood.vocabulary import HUGE, INVALID_KINDS, KINDS, key_of, pattern_name

__all__ = [
    "HUGE",
    "INVALID_KINDS",
    "KINDS",
    "FloodReport",
    "Flooder",
    "corrupt",
    "example",
    "generic",
    "key_of",
    "main",
    "message_models",
    "pattern_name",
]
