"""The documentation site builds with `mkdocs build --strict` (what `make docs` runs): a broken link
or anchor, a page left out of the nav or a nav entry without a page fails it (mkdocs.yml's
`validation` makes each a warning; --strict makes warnings fatal)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import REPO


def _build(config: Path, site: Path) -> subprocess.CompletedProcess[str]:
    pytest.importorskip("material", reason="the docs extra is not installed: make install-docs")
    return subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--config-file", config, "--site-dir", site],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )


def test_the_site_builds_strict(tmp_path: Path) -> None:
    built = _build(REPO / "mkdocs.yml", tmp_path / "site")
    assert built.returncode == 0, built.stderr
    assert "WARNING" not in built.stderr, built.stderr
    index = (tmp_path / "site" / "index.html").read_text(encoding="utf-8")
    assert "make run" in index
    architecture = (tmp_path / "site" / "architecture" / "index.html").read_text(encoding="utf-8")
    assert '<pre class="mermaid">' in architecture, "the layer picture is a Mermaid diagram"
    assert "crossllm/@v1/{run_id}/robot/{robot_id}/step" in architecture, "the topic map is on the page"


def test_a_broken_link_and_a_page_left_out_fail_the_strict_build(tmp_path: Path) -> None:
    docs = tmp_path / "docs"
    docs.mkdir()
    (docs / "index.md").write_text("# home\n\n[there](missing.md) and [here](#no-such-anchor)\n")
    (docs / "orphan.md").write_text("# not in the nav\n")
    config = tmp_path / "mkdocs.yml"
    config.write_text(
        (REPO / "mkdocs.yml").read_text(encoding="utf-8").split("\nnav:")[0] + "\nnav:\n  - Home: index.md\n"
    )
    built = _build(config, tmp_path / "site")
    assert built.returncode != 0
    assert "missing.md" in built.stderr
    assert "no-such-anchor" in built.stderr
    assert "orphan.md" in built.stderr
