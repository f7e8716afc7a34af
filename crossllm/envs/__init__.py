"""The paper's world as standard environments for outside RL code.

    from crossllm.envs import parallel_env, GoalNavEnv

- `parallel_env(**kwargs)`: the N-robot task as a PettingZoo ParallelEnv (one step = one tick).
- `GoalNavEnv(**kwargs)`: one robot of it as a Gymnasium Env.

Both are thin adapters over the project's pure world core (`shared.world`: NetLogo `fd`,
turning, the goal patch, box or torus, tick accounting) and take the project's ExperimentConfig
(or its WorldConfig, or plain keyword arguments). Spaces, reward and termination are documented on
GoalNavEnv. They need the `envs` extra (`pip install 'crossllm[envs]'`); importing this package
without Gymnasium or PettingZoo raises MissingEnvDependency (an ImportError) that says so. The
package itself imports them only when an env class is first used.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from crossllm.envs._deps import EXTRA_HINT, MissingEnvDependency

if TYPE_CHECKING:
    from crossllm.envs.gym_env import GoalNavEnv
    from crossllm.envs.parallel import GoalNavParallelEnv, parallel_env
    from crossllm.envs.task import NavTask, make_task

__all__ = [
    "EXTRA_HINT",
    "GoalNavEnv",
    "GoalNavParallelEnv",
    "MissingEnvDependency",
    "NavTask",
    "make_task",
    "parallel_env",
]

_LAZY = {
    "GoalNavEnv": "gym_env",
    "GoalNavParallelEnv": "parallel",
    "parallel_env": "parallel",
    "NavTask": "task",
    "make_task": "task",
}


def __getattr__(name: str) -> Any:
    module = _LAZY.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(importlib.import_module(f"{__name__}.{module}"), name)
