"""The Python API (docs/python-api.md): the page's example is run as it is written, so the doc
cannot rot (tests/integration/test_python_api.py: the services path and the import cost)."""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from tests.helpers import REPO

PAGE = REPO / "docs" / "python-api.md"


def _python_blocks(text: str) -> list[str]:
    return re.findall(r"^```python\n(.*?)^```$", text, flags=re.DOTALL | re.MULTILINE)


def test_the_page_s_example_runs(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocks = _python_blocks(PAGE.read_text(encoding="utf-8"))
    assert len(blocks) == 1, "docs/python-api.md should hold exactly one python example"
    monkeypatch.chdir(tmp_path)  # its relative runs/ paths land here
    exec(compile(blocks[0], str(PAGE), "exec"), {"__name__": "docs_example"})
    assert (tmp_path / "runs" / "api" / "c4-rule" / "report" / "report.md").is_file()
    assert (tmp_path / "runs" / "api" / "campaign" / "campaign.md").is_file()


def test_load_says_what_is_missing(tmp_path: Path) -> None:
    import crossllm

    with pytest.raises(ValueError, match=r"config.json does not exist: not a finished run directory"):
        crossllm.load(tmp_path)
    with pytest.raises(AttributeError, match="no attribute 'campain'"):
        crossllm.campain  # noqa: B018  # a typo is an AttributeError, not an import
