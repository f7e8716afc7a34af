"""Learner step rate: our fast, torch and reference backends vs Stable-Baselines3 DQN.

One step = select an action for one 15-D state, step a trivial environment, store the
transition, one mini-batch update (batch 32, 15 -> 64 -> 64 -> 5, Adam 1e-3, buffer 5000,
learning starts 32, target sync every 100). All sides run single-threaded on the same env.
Reports the median steps/s over repetitions; repetitions of the sides are interleaved so that
noise from the shared machine hits them alike. Each rep also gives per-rep ratios (a side's rate
over SB3's in the same round); the "vs SB3" column is the median of those, "vs fast" likewise.

    python -m bench.learner [--steps 2000] [--reps 3] [--warmup 1000] [--sides fast,torch,...]
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Sequence
from typing import Any

import click
import gymnasium as gym
import numpy as np
import torch
from stable_baselines3 import DQN  # bench-only dependency

from shared.learning import DqnAgent, double_dqn_spec
from shared.learning.spec import BACKENDS, BackendName

torch.set_num_threads(1)

OBS_DIM = 15
N_ACTIONS = 5
EPISODE_STEPS = 200


class SyntheticNavEnv(gym.Env[np.ndarray, Any]):
    """15-D observation [10 drifting features, one-hot 'prior' of the argmax of the first 5].

    Cheap random dynamics; +0.1 for taking the prior's action, -0.01 otherwise; episodes are
    truncated after EPISODE_STEPS steps and never terminate (SB3 treats that as a timeout).
    """

    def __init__(self, seed: int) -> None:
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (OBS_DIM,), np.float32)
        self.action_space = gym.spaces.Discrete(N_ACTIONS)
        self._rng = np.random.default_rng(seed)
        self._features = np.zeros(OBS_DIM - N_ACTIONS, dtype=np.float32)
        self._t = 0

    def _obs(self) -> np.ndarray:
        prior = np.zeros(N_ACTIONS, dtype=np.float32)
        prior[int(np.argmax(self._features[:N_ACTIONS]))] = 1.0
        return np.concatenate((self._features, prior))

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        super().reset(seed=seed)
        self._features = self._rng.uniform(-1.0, 1.0, OBS_DIM - N_ACTIONS).astype(np.float32)
        self._t = 0
        return self._obs(), {}

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        prior_action = int(np.argmax(self._features[:N_ACTIONS]))
        noise = self._rng.standard_normal(OBS_DIM - N_ACTIONS).astype(np.float32)
        self._features = np.clip(self._features + 0.1 * noise, -1.0, 1.0)
        self._t += 1
        reward = 0.1 if int(action) == prior_action else -0.01
        return self._obs(), reward, False, self._t >= EPISODE_STEPS, {}


class OursRunner:
    """Drives a DqnAgent on the env; `run(n)` takes n learner steps."""

    def __init__(self, backend: BackendName, seed: int) -> None:
        if backend not in BACKENDS:
            raise ValueError(f"unknown learner backend {backend!r}; expected one of {BACKENDS}")
        spec = double_dqn_spec(backend)
        self.agent = DqnAgent(spec, seed)
        self.env = SyntheticNavEnv(seed)
        self.obs, _ = self.env.reset()

    def run(self, n: int) -> None:
        agent, env, obs = self.agent, self.env, self.obs
        for _ in range(n):
            action = agent.select_action(obs, obs[-N_ACTIONS:])
            next_obs, reward, terminated, truncated, _ = env.step(action)
            agent.observe(obs, action, reward, next_obs, next_obs[-N_ACTIONS:], terminated)
            obs = env.reset()[0] if terminated or truncated else next_obs
        self.obs = obs


class Sb3Runner:
    """SB3 DQN configured like our learner (SB3 is vanilla DQN with grad-norm clipping 10)."""

    def __init__(self, seed: int) -> None:
        self.model = DQN(
            "MlpPolicy",
            SyntheticNavEnv(seed),
            learning_rate=1e-3,
            buffer_size=5000,
            learning_starts=32,
            batch_size=32,
            gamma=0.99,
            train_freq=1,
            gradient_steps=1,
            target_update_interval=100,
            exploration_initial_eps=1.0,
            exploration_final_eps=0.05,
            policy_kwargs={"net_arch": [64, 64]},
            device="cpu",
            seed=seed,
            verbose=0,
        )
        self._started = False

    def run(self, n: int) -> None:
        self.model.learn(total_timesteps=n, reset_num_timesteps=not self._started)
        self._started = True


SIDES: dict[str, str] = {
    "fast": "ours (fast)",
    "torch": "ours (torch)",
    "reference": "reference (torch)",
    "sb3": "SB3 DQN",
}


def _sides(ctx: click.Context, param: click.Parameter, value: str) -> list[str]:
    wanted = [s.strip() for s in value.split(",") if s.strip()]
    unknown = [s for s in wanted if s not in SIDES]
    if unknown:
        raise click.BadParameter(f"unknown side(s) {unknown}; choose from {list(SIDES)}")
    return wanted


@click.command(help=__doc__.splitlines()[0] if __doc__ else None)
@click.option("--steps", type=int, default=2000, show_default=True, help="Timed steps per repetition.")
@click.option("--reps", type=int, default=3, show_default=True, help="Timed repetitions per side.")
@click.option("--warmup", type=int, default=1000, show_default=True, help="Untimed steps first.")
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--sides",
    default=",".join(SIDES),
    show_default=True,
    callback=_sides,
    help=f"Comma-separated subset of {','.join(SIDES)} (sb3 is always included: the anchor).",
)
def main(steps: int, reps: int, warmup: int, seed: int, sides: list[str]) -> None:
    step_rates(steps, reps, warmup, seed, sides)


def step_rates(
    steps: int = 2000, reps: int = 3, warmup: int = 1000, seed: int = 0, sides: Sequence[str] = tuple(SIDES)
) -> dict[str, list[float]]:
    """Prints the section; returns the per-rep steps/s of each side, by side key (fast, torch, ...)."""
    wanted = list(sides)
    if "sb3" not in wanted:
        wanted.append("sb3")

    runners: dict[str, OursRunner | Sb3Runner] = {}
    for side in SIDES:  # a fixed order, whatever order --sides names them in
        if side in wanted:
            runners[SIDES[side]] = Sb3Runner(seed) if side == "sb3" else OursRunner(side, seed)  # type: ignore[arg-type]
    for runner in runners.values():
        runner.run(warmup)  # fills past learning_starts; epsilon decays to ~0.05
    rates: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(reps):
        for name, runner in runners.items():
            t0 = time.perf_counter()
            runner.run(steps)
            rates[name].append(steps / (time.perf_counter() - t0))

    sb3_name, fast_name = SIDES["sb3"], SIDES["fast"]

    def ratio(name: str, anchor: str) -> str:
        if anchor not in rates:
            return "-"
        per_rep = [r / a for r, a in zip(rates[name], rates[anchor], strict=True)]
        return f"{statistics.median(per_rep):.2f}x"

    print(
        f"learner step rate: {reps} x {steps} steps after {warmup} warmup, "
        f"1 torch thread, torch {torch.__version__}"
    )
    print(f"{'side':<20} {'median steps/s':>15} {'vs SB3':>8} {'vs fast':>8}   per-rep steps/s")
    for name, r in rates.items():
        each = ", ".join(f"{x:.0f}" for x in r)
        print(
            f"{name:<20} {statistics.median(r):>15.0f} {ratio(name, sb3_name):>8} "
            f"{ratio(name, fast_name):>8}   {each}"
        )
    return {side: rates[SIDES[side]] for side in SIDES if SIDES[side] in rates}


if __name__ == "__main__":
    main()
