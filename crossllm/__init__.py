"""crossllm: one LLM per robot, UCB-guided refinement and a policy-conditioned Double DQN.

The distribution installs four import packages, the design card's folders, one path per file
(imports point one way: contracts <- shared <- services <- crossllm):

- `contracts` — the wire vocabulary: pydantic messages, key expressions, the registry;
- `shared`    — the pure core of the paper (no I/O, no asyncio, no Zenoh, no httpx);
- `services`  — the processes that compose and Kubernetes run, and their plumbing;
- `crossllm`  — the tool that runs, supervises and reports on experiments (this package).

The Python API (docs/python-api.md): `crossllm.run`, `crossllm.run_campaign`, `crossllm.load`,
`crossllm.configure` and `crossllm.RunResult`, imported from `crossllm.api` on first use, so
`import crossllm` (and every command-line start) stays cheap.
"""

from __future__ import annotations

TYPE_CHECKING = False  # not typing's: `import crossllm` imports nothing at all
if TYPE_CHECKING:
    from typing import Any

    from crossllm.api import RunResult, configure, load, run, run_campaign

__version__ = "0.1.0"
__all__ = ["RunResult", "__version__", "configure", "load", "run", "run_campaign"]
_API = frozenset({"RunResult", "configure", "load", "run", "run_campaign"})


def __getattr__(name: str) -> Any:
    """The API's names, imported on first use (PEP 562)."""
    if name in _API:
        from crossllm import api

        return getattr(api, name)
    raise AttributeError(f"module 'crossllm' has no attribute {name!r}")
