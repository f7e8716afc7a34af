"""crossllm.envs imported in a fresh interpreter."""

from __future__ import annotations

import subprocess
import sys


def test_import_without_the_extra_names_it() -> None:
    """`import crossllm.envs` loads no third-party env package; using an env without them says
    how to install them. The missing package is simulated in a fresh interpreter."""
    code = (
        "import sys\n"
        "import crossllm.envs\n"
        "assert 'gymnasium' not in sys.modules and 'pettingzoo' not in sys.modules\n"
        "sys.modules['pettingzoo'] = None\n"
        "try:\n"
        "    from crossllm.envs import parallel_env\n"
        "except ImportError as exc:\n"
        "    print(type(exc).__name__, exc)\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True)
    assert out.stdout.strip() == (
        "MissingEnvDependency crossllm.envs needs the optional package 'pettingzoo' "
        "(Gymnasium and PettingZoo): pip install 'crossllm[envs]'"
    )
