"""The processes that `docker compose up` and Kubernetes run, one module or package each, and their plumbing.

Services: `world`, `robot`, `board`, `metrics`, `llm_stub`, `local_llm`, `router`
(each runs as `python -m services.<name>`, which is what `crossllm serve <name>` executes).
Plumbing: `bus` (the transport seam), `llm_client` and `llm_writers` (a robot's LLM), `checkpoint`,
`runtime` (the one-service runner), `options` (command-line options written once, the tool's too),
`run_dir` and `provenance` (writing a run directory), `in_memory` (every service on one event loop
over the in-memory bus).
"""
