"""The optional third-party packages of crossllm.envs, and the error that names the extra."""

from __future__ import annotations

EXTRA_HINT = "pip install 'crossllm[envs]'"


class MissingEnvDependency(ImportError):
    """crossllm.envs was imported without Gymnasium or PettingZoo installed."""

    def __init__(self, package: str) -> None:
        super().__init__(
            f"crossllm.envs needs the optional package {package!r} (Gymnasium and PettingZoo): {EXTRA_HINT}",
            name=package,
        )
