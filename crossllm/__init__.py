"""crossllm: one LLM per robot, UCB-guided refinement and a policy-conditioned Double DQN.

Everything installs under this one import name, so nothing generic (`shared`, `services`,
`contracts`) lands in a user's site-packages:

- `crossllm.contracts` — the wire vocabulary: pydantic messages, key expressions, the registry;
- `crossllm.shared`    — the pure core of the paper (no I/O, no asyncio, no Zenoh, no httpx);
- `crossllm.services`  — the processes that compose and Kubernetes run, and their plumbing;
- `crossllm.cli`, `.launcher`, `.campaign`, `.report`, `.watch`, `.replay_llm` — the `crossllm`
  tool that runs, supervises and reports on experiments.

In the source tree `contracts/`, `shared/` and `services/` are top-level folders; this package links
them in (`crossllm/shared -> ../shared`, ...), and a wheel holds them as real subpackages.
"""

__version__ = "0.1.0"
