"""What a peer needs to reproduce a run: code version, package versions, models, endpoints, seeds.

Recorded in config.json under `provenance`. Nothing here varies between two runs of the same
checkout and configuration on the same machine, so exports stay byte-identical; API keys are
never recorded, only the name of the variable or the path of the file that holds one.
"""

from __future__ import annotations

import functools
import platform
import subprocess
from importlib import metadata
from pathlib import Path
from typing import Any

from shared.config import ExperimentConfig
from shared.llm.rule import RULE_VERSION

PACKAGES = ("crossllm", "numpy", "torch", "pydantic", "orjson", "eclipse-zenoh", "httpx", "click")
REPO = Path(__file__).resolve().parents[1]


@functools.lru_cache(maxsize=1)
def git_state() -> dict[str, Any]:
    """Commit and dirty flag of the checkout the code runs from (None outside a git checkout)."""
    try:
        commit = subprocess.run(
            ["git", "-C", str(REPO), "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            timeout=5,
            check=True,
        ).stdout.strip()
        status = subprocess.run(
            ["git", "-C", str(REPO), "status", "--porcelain", "--untracked-files=no"],
            capture_output=True, text=True, timeout=5, check=True,
        ).stdout  # fmt: skip
    except (OSError, subprocess.SubprocessError):
        return {"commit": None, "dirty": None}
    return {"commit": commit or None, "dirty": bool(status.strip())}


def package_versions() -> dict[str, str | None]:
    versions: dict[str, str | None] = {}
    for name in PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            versions[name] = None
    return versions


def endpoint_of(cfg: ExperimentConfig, robot_index: int) -> dict[str, Any]:
    slot = cfg.robots[robot_index]
    if cfg.llm.backend == "none":
        return {"backend": "none"}
    if cfg.llm.backend == "rule":  # no model: the scripted advisor, named by its rule's version
        return {"backend": "rule", "advisor": RULE_VERSION}
    if cfg.llm.backend == "stub":
        # the same deterministic stub, in-process or behind the llm-stub HTTP service
        return {"backend": "stub", "faults": cfg.llm.stub_faults}
    endpoint = cfg.endpoint_for(slot)
    assert endpoint is not None
    return {
        "backend": "http",
        "base_url": endpoint.base_url,
        "api_key_env": endpoint.api_key_env,
        "api_key_file": endpoint.api_key_file,
        "response_format": endpoint.response_format,
    }


def provenance(cfg: ExperimentConfig) -> dict[str, Any]:
    return {
        "code": git_state(),
        "python": platform.python_version(),
        "packages": package_versions(),
        "robots": [
            {
                "robot_id": slot.robot_id,
                "model": slot.model,
                "llm": endpoint_of(cfg, i),
                "seed_sequence": [cfg.seed, i],  # numpy SeedSequence entropy of its learner
            }
            for i, slot in enumerate(cfg.robots)
        ],
        "seeds": {"master": cfg.seed, "stub_llm": cfg.seed, "llm_request_seed": cfg.seed},
    }
