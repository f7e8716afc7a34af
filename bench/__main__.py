"""`make bench`: every benchmark side by side, printed as medians and ratios.

1. the learner step, ours vs the torch reference vs Stable-Baselines3 (bench/learner.py);
2. the wall time of one full in-process C4 run (K = 30, T_max = 1000, N = 3, stub LLM);
3. that run distributed over Zenoh vs in-process, and a round boundary at 500 ms stub latency;
4. the per-tick bus overhead (p50 / p90 of a Step -> ActionMsg round trip);
5. the secure profile's cost: that round trip and a small distributed C4 run, TCP vs mTLS (bench/tls.py).
"""

from __future__ import annotations

import statistics
import time

from bench import bus, distributed, learner, tls
from crossllm.shared.config import resolve_config
from crossllm.shared.experiment import run_experiment
from crossllm.shared.llm.writers import StubPolicyWriter


def c4_wall_time(reps: int = 3) -> None:
    cfg = resolve_config("C4")
    times = []
    steps = 0
    for _ in range(reps):
        started = time.perf_counter()
        result = run_experiment(cfg, StubPolicyWriter(seed=cfg.seed), "bench")
        times.append(time.perf_counter() - started)
        steps = len(result.ticks)
    median = statistics.median(times)
    shape = f"K = {cfg.rounds}, T_max = {cfg.max_ticks}, N = {len(cfg.robots)}"
    print(f"\nFull in-process C4 run ({shape}, stub LLM):")
    print(
        f"  wall time median {median:.2f} s over {reps} runs ({min(times):.2f}-{max(times):.2f} s), "
        f"{steps} robot steps, {steps / median:,.0f} steps/s"
    )


def main() -> None:
    learner.main([])
    c4_wall_time()
    distributed.main([])
    bus.main([])
    tls.main([])


if __name__ == "__main__":
    main()
