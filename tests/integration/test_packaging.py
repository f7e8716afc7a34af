"""Packaging: the wheel holds the design card's four import packages, one path per file.

`contracts/`, `shared/` and `services/` are top-level folders of the source tree and top-level import
packages of the distribution, beside the tool, `crossllm/`; nothing else is installed.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

from tests.helpers import REPO


@pytest.fixture(scope="module")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The wheel, built from a copy of what the Dockerfile copies (a build inside the checkout
    would leave build/ behind, and a stale build/lib would leak removed modules into the wheel)."""
    src = tmp_path_factory.mktemp("src")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy2(REPO / name, src / name)
    for name in ("crossllm", "contracts", "shared", "services"):
        ignore = shutil.ignore_patterns("__pycache__", "*.pyc")
        shutil.copytree(REPO / name, src / name, ignore=ignore)
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out),
         str(src)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    (path,) = out.glob("crossllm-*.whl")
    return path


PACKAGES = {"crossllm", "contracts", "shared", "services"}


def test_the_wheel_installs_exactly_the_four_packages(wheel: Path) -> None:
    names = zipfile.ZipFile(wheel).namelist()
    tops = {name.split("/")[0] for name in names if not name.split("/")[0].endswith(".dist-info")}
    assert tops == PACKAGES
    top_level = next(n for n in names if n.endswith(".dist-info/top_level.txt"))
    assert sorted(zipfile.ZipFile(wheel).read(top_level).decode().split()) == sorted(PACKAGES)


def test_every_module_sits_at_its_source_path_in_the_wheel(wheel: Path) -> None:
    names = set(zipfile.ZipFile(wheel).namelist())
    for module in (
        "contracts/keys.py",
        "shared/world/geometry.py",
        "services/world/service.py",
        "crossllm/__init__.py",
    ):
        assert module in names, module
    assert "crossllm/view/static/index.html" in names  # the live view's page ships as package data
    assert not any(
        n.startswith(("crossllm/shared/", "crossllm/services/", "crossllm/contracts/")) for n in names
    )


def test_the_installed_wheel_imports_from_its_own_files(wheel: Path, tmp_path: Path) -> None:
    """Install the wheel into a fresh target and import every layer from there, not from the tree."""
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True, capture_output=True, timeout=300,
    )  # fmt: skip
    code = (
        "import contracts.keys, shared.world.geometry, services.bus, crossllm\n"
        "for m in (contracts.keys, shared.world.geometry, services.bus, crossllm):\n"
        "    print(m.__file__)\n"
    )
    env = {"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"}
    done = subprocess.run(
        [sys.executable, "-c", code], env=env, cwd=tmp_path, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    files = done.stdout.splitlines()
    assert len(files) == 4 and all(f.startswith(str(target)) for f in files), files
