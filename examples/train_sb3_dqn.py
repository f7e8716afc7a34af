"""Train an outside learner, Stable-Baselines3's DQN, on crossllm's GoalNavEnv.

    pip install 'crossllm[envs]' stable-baselines3
    python examples/train_sb3_dqn.py --steps 5000

The task is the paper's world (101 x 101 patches, goal (10, -5), NetLogo motion under
DEFAULT_POLICY) with a random start position and heading per episode and T_max = 200 ticks, so
the learner must turn toward the goal before it drives. The observation is the paper's 15-wide DQN
state, the reward the paper's Table I. The greedy policy is evaluated on the same seeded episodes
before and after training, next to the paper's regional rule (C3's controller) as a reference.
CPU only, one torch thread.
"""

from __future__ import annotations

import json
import sys
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import click
import numpy as np

from crossllm.envs import GoalNavEnv

if TYPE_CHECKING:
    from stable_baselines3 import DQN

ENV_KWARGS: dict[str, Any] = {"random_starts": True, "random_headings": True, "max_ticks": 200}
Act = Callable[[np.ndarray, dict[str, Any]], int]


def evaluate(act: Act, episodes: int, seed: int) -> dict[str, float]:
    """Success rate and mean episode length (the paper's T: finish tick, T_max on a timeout) over
    `episodes` episodes whose starts are drawn from seeds seed, seed + 1, ..."""
    env = GoalNavEnv(**ENV_KWARGS)
    successes, lengths = 0, []
    for i in range(episodes):
        obs, info = env.reset(seed=seed + i)
        done = False
        while not done:
            obs, _, terminated, truncated, info = env.step(act(obs, info))
            done = terminated or truncated
        successes += int(info["success"])
        lengths.append(info["finish_tick"])
    return {"success_rate": successes / episodes, "mean_length": float(np.mean(lengths))}


def greedy(model: DQN) -> Act:
    """The learner's greedy action (no exploration)."""
    return lambda obs, _info: int(model.predict(obs, deterministic=True)[0])


def regional_rule(_obs: np.ndarray, info: dict[str, Any]) -> int:
    return int(info["regional_action"])  # the policy's regional action: the paper's C3 controller


@click.command(help=__doc__.split("\n\n")[0])
@click.option("--steps", type=int, default=5000, show_default=True, help="Training timesteps.")
@click.option(
    "--seed", type=int, default=0, show_default=True, help="Seed of the learner and of training starts."
)
@click.option("--eval-episodes", type=int, default=50, show_default=True, help="Evaluation episodes.")
@click.option(
    "--eval-seed", type=int, default=10_000, show_default=True, help="First seed of evaluation starts."
)
@click.option("--json", "as_json", is_flag=True, help="Print one JSON object instead of text.")
def main(steps: int, seed: int, eval_episodes: int, eval_seed: int, as_json: bool) -> None:
    if steps < 1 or eval_episodes < 1:
        raise click.UsageError("--steps and --eval-episodes must be at least 1")
    try:  # imported after the arguments are checked: torch takes seconds to load
        import torch
        from stable_baselines3 import DQN
    except ImportError as exc:  # the example's own dependency, beyond crossllm[envs]
        print(f"this example needs stable-baselines3: pip install stable-baselines3 ({exc})", file=sys.stderr)
        sys.exit(1)
    torch.set_num_threads(1)

    env = GoalNavEnv(**ENV_KWARGS)
    env.reset(seed=seed)
    model = DQN(
        "MlpPolicy",
        env,
        learning_rate=2e-3,
        buffer_size=20_000,
        learning_starts=min(200, steps // 4),
        batch_size=64,
        train_freq=4,
        target_update_interval=100,
        exploration_fraction=0.2,
        exploration_final_eps=0.05,
        gamma=0.99,
        policy_kwargs={"net_arch": [64, 64]},
        seed=seed,
        device="cpu",
    )
    rule = evaluate(regional_rule, eval_episodes, eval_seed)
    before = evaluate(greedy(model), eval_episodes, eval_seed)
    started = time.monotonic()
    model.learn(total_timesteps=steps)
    train_s = time.monotonic() - started
    after = evaluate(greedy(model), eval_episodes, eval_seed)

    report = {
        "steps": steps,
        "train_s": round(train_s, 2),
        "before": before,
        "after": after,
        "rule": rule,
    }
    if as_json:
        print(json.dumps(report))
        return
    print(f"SB3 DQN on GoalNavEnv ({ENV_KWARGS}), {steps} steps in {train_s:.1f} s")
    print(f"evaluation: {eval_episodes} episodes, seeds {eval_seed}..")
    for name, r in (("before", before), ("after", after), ("regional rule", rule)):
        print(
            f"  {name:>13}: success rate {r['success_rate']:.2f}, mean episode length {r['mean_length']:.1f}"
        )


if __name__ == "__main__":
    main()
