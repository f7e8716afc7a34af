"""The robot service: one composite robot (UCB1, controller, its own LLM client) per process, or
with `--slots` (`crossllm run --robots-per-process K`) several pinned ones in one process, each
the same robot as alone, sharing the process's Zenoh session and event loop.

It claims a roster slot from the world (a pinned one with ROBOT_SLOT, else any free one, so
`docker compose up --scale robot=N` works), announces itself with a liveliness token, and then
follows the world's lock-step: learn from the previous transition, act on the observation, reply.
At round boundaries it saves a checkpoint, then publishes its summary (to the board) and its rows
(to metrics), re-sending every row until metrics acknowledges it, and calls its LLM (through its
journal: a reply received once is never requested again) when the board of a non-final round
arrives. Restarted, it restores the newest checkpoint the world's restore point allows and tells
the world which, so the world replays exactly what it lost.

One module each, read in this order: `process` (`serve` and `main`: claim a slot, run the
service), `service` (`RobotService.run`: the dispatch of the world's messages, row delivery),
`ticks` (the Step and EvalStep handlers), `boundary` (RoundEnd, BoundaryStart, the board and
the LLM call), `recovery` (checkpoints, restore, announcements), `outbox` (rows re-sent until
acknowledged) and `state` (the fields they share).
`python -m services.robot` runs it (what `crossllm serve robot` executes).
"""

from services.robot.outbox import Outbox
from services.robot.process import claim_slot, journaled, main, parse_slots, serve, several
from services.robot.service import RobotService
from services.robot.state import RESEND_S

__all__ = [
    "RESEND_S",
    "Outbox",
    "RobotService",
    "claim_slot",
    "journaled",
    "main",
    "parse_slots",
    "serve",
    "several",
]
