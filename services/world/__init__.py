"""The world service: owns poses, ticks and rounds; runs the lock-step and round protocols.

Per tick it sends every robot that needs one a Step (its previous transition, and its next
observation while it is active), waits for every reply, then executes the motions the robots chose,
capped at each robot's platform limits, in roster order.
Robots are independent in the world, so this equals the in-process loop action for action.
Rounds are transactions: round k+1 starts only once metrics committed round k. A participant
that disappears is waited for (bounded); a restarted robot has the round it lost replayed; a
restarted world resumes after the last committed round, from what metrics holds.

One module each, read in this order: `service` (`WorldService.run`, the run; `serve` and `main`,
the process), `rounds` (the boundary barrier before a round, the commit after it), `ticks` (one
round's Step -> ActionMsg lock-step), `evals` (the evaluation episodes after a round), `roster`
(slot claims, presence, joins) and `state` (the fields and small helpers they share).
`python -m services.world` runs it (what `crossllm serve world` executes).
"""

from services.world.evals import EvalFailed, run_evals
from services.world.service import WorldService, main, serve
from services.world.state import RunFailed, WorldTimeouts

__all__ = ["EvalFailed", "RunFailed", "WorldService", "WorldTimeouts", "main", "run_evals", "serve"]
