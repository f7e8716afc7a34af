"""The tick-level DQN learners of the pure core (SPEC section 5, paper section III-D).

`DqnAgent` is the entry point: epsilon-greedy selection with the LLM prior bias, a replay ring
buffer, and one mini-batch update per stored transition, on either backend:
`reference` (torch autograd, the readable yardstick) or `fast` (hand-written numpy, the default).
torch is imported only when the reference backend is used: services that never learn (world,
board, metrics) and fast-backend robots start without paying for it.
"""

from typing import Any

from shared.learning.agent import AgentState, DqnAgent
from shared.learning.buffer import Batch, ReplayBuffer, ReplayState
from shared.learning.fast import Adam, FastLearner, double_dqn_target, dqn_target
from shared.learning.network import Learner, LearnerState, init_params, param_shapes
from shared.learning.spec import LearnerSpec, double_dqn_spec, vanilla_dqn_spec

__all__ = [
    "Adam",
    "AgentState",
    "Batch",
    "DqnAgent",
    "FastLearner",
    "Learner",
    "LearnerSpec",
    "LearnerState",
    "ReferenceLearner",
    "ReplayBuffer",
    "ReplayState",
    "double_dqn_spec",
    "double_dqn_target",
    "dqn_target",
    "init_params",
    "param_shapes",
    "vanilla_dqn_spec",
]


def __getattr__(name: str) -> Any:
    if name == "ReferenceLearner":
        from shared.learning.reference import ReferenceLearner

        return ReferenceLearner
    raise AttributeError(f"module 'shared.learning' has no attribute {name!r}")
