"""Packaging: the distribution installs one import package, `crossllm`, and nothing generic.

`contracts/`, `shared/` and `services/` are top-level folders of the source tree linked into
`crossllm/`; a wheel must hold them as `crossllm.contracts`, `crossllm.shared`, `crossllm.services`
so that a user's own `shared` or `services` package is never shadowed.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.helpers import REPO

pytestmark = pytest.mark.slow


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel, built from a copy of what the Dockerfile copies (a build inside the checkout
    would leave build/ behind, and a stale build/lib would leak removed modules into the wheel)."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for name in ("crossllm", "contracts", "shared", "services"):
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
        shutil.copytree(REPO / name, src / name, symlinks=True, ignore=ignore)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
         str(src)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    (path,) = out.glob("crossllm-*.whl")
    return path


def test_the_wheel_installs_only_the_crossllm_package(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {name.split("/")[0] for name in names if not name.split("/")[0].endswith(".dist-info")}
    assert tops == {"crossllm"}
    top_level = next(n for n in names if n.endswith(".dist-info/top_level.txt"))
    assert zipfile.ZipFile(wheel).read(top_level).decode().split() == ["crossllm"]


def test_the_linked_layers_are_real_subpackages_in_the_wheel(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for module in ("contracts/keys.py", "shared/world/geometry.py", "services/world.py", "cli.py"):
        assert f"crossllm/{module}" in names, module


def test_a_users_own_shared_package_is_not_shadowed(wheel: Path, tmp_path: Path) -> None:
    """Install the wheel into a fresh target next to another project's `shared` and `services`."""
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    other = tmp_path / "other"
    for name in ("shared", "services", "contracts"):
        (other / name).mkdir(parents=True)
        (other / name / "__init__.py").write_text(f"WHO = 'the other project: {name}'\n")
    code = (
        "import shared, services, contracts, crossllm.shared.world.geometry, crossllm.services.bus\n"
        "print(shared.WHO, services.WHO, contracts.WHO, sep='|')\n"
        "print(crossllm.shared.world.geometry.__file__)\n"
    )
    env = {"PYTHONPATH": f"{other}:{target}", "PATH": "/usr/bin:/bin"}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    first, second = done.stdout.splitlines()[:2]
    assert first == "the other project: shared|the other project: services|the other project: contracts"
    assert second.startswith(str(target))
