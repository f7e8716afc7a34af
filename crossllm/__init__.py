"""crossllm: one LLM per robot, UCB-guided refinement and a policy-conditioned Double DQN.

The distribution installs four import packages, the design card's folders, one path per file
(imports point one way: contracts <- shared <- services <- crossllm):

- `contracts` — the wire vocabulary: pydantic messages, key expressions, the registry;
- `shared`    — the pure core of the paper (no I/O, no asyncio, no Zenoh, no httpx);
- `services`  — the processes that compose and Kubernetes run, and their plumbing;
- `crossllm`  — the tool that runs, supervises and reports on experiments (this package).
"""

__version__ = "0.1.0"
