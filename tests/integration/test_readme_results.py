"""The README's results tables are what the code writes: the seed-0 run, rendered by the generator.

The README (and docs/index.md, which includes the block) shows our numbers beside the paper's.
This test runs the run the README names, renders its summary.json with `tests.contract.results`
and fails when the README's block differs, so a change to the world, the learners, the stub or
the metrics that moves a number cannot leave the README behind.
"""

from __future__ import annotations

from pathlib import Path

from tests.contract import results
from tests.helpers import REPO, run_cli


def test_the_readme_tables_are_those_of_the_seed_0_run(tmp_path: Path) -> None:
    out = tmp_path / "run"
    # crossllm run --config all --rounds 30 --max-ticks 1000 --seed 0 --in-process --out TMP
    proc = run_cli(*results.COMMAND, "--out", str(out), timeout=600)
    assert proc.returncode == 0, proc.stderr[-2000:]
    readme = (REPO / results.PAGE).read_text(encoding="utf-8")
    expected = results.tables_of(out)
    assert results.current(readme) == expected, (
        f"the results tables in {results.PAGE} are stale: run `{results.REGENERATE}` on a run of "
        f"`crossllm {' '.join(results.COMMAND)} --out RUN_DIR`"
    )


def test_the_docs_home_includes_the_readme_block_rather_than_a_copy() -> None:
    home = (REPO / "docs" / "index.md").read_text(encoding="utf-8")
    assert '--8<-- "README.md:results"' in home
    assert "| metric |" not in home, "docs/index.md holds a pasted copy of the tables"
