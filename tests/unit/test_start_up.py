"""The forked start-up's pure parts: which command lines prestart a zygote, the start method, the
stages a fair-benchmark run is cut into, and the docs page's table splice."""

from __future__ import annotations

from pathlib import Path

import pytest

from bench import fair, table
from crossllm import prestart


@pytest.mark.parametrize(
    ("argv", "wanted"),
    [
        (["/venv/bin/crossllm", "run", "--config", "C4"], True),
        (["/repo/crossllm/__main__.py", "run"], True),
        (["/venv/bin/crossllm", "run", "--in-process"], False),
        (["/venv/bin/crossllm", "run", "--help"], False),
        (["/venv/bin/crossllm", "campaign", "run"], False),
        (["/venv/bin/pytest", "run"], False),  # a test importing the CLI
        (["/venv/bin/crossllm"], False),
    ],
)
def test_only_a_distributed_crossllm_run_prestarts_a_zygote(
    argv: list[str], wanted: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv(prestart.START_ENV, raising=False)
    assert prestart.wanted(argv) is wanted
    monkeypatch.setenv(prestart.START_ENV, "spawn")
    assert prestart.wanted(argv) is False


def test_the_start_method_is_fork_spawn_or_an_error(monkeypatch: pytest.MonkeyPatch) -> None:
    assert prestart.start_method({"CROSSLLM_START": "spawn"}) == "spawn"
    assert prestart.start_method({"CROSSLLM_START": " Fork "}) == "fork"
    assert prestart.start_method({}) == "fork"  # Linux
    with pytest.raises(ValueError, match="CROSSLLM_START='vfork': choose fork or spawn"):
        prestart.start_method({"CROSSLLM_START": "vfork"})


WORLD_LOG = """\
2026-12-25 10:00:01,000 crossllm.world INFO slot 0 (r1) claimed by a
2026-12-25 10:00:01,500 crossllm.world INFO slot 1 (r2) claimed by b
2026-12-25 10:00:02,000 crossllm.world INFO round 1 starts
2026-12-25 10:00:03,000 crossllm.world INFO round 1 rollout done after 90 ticks
2026-12-25 10:00:03,200 crossllm.world INFO boundary 1 -> 2 took 200.0 ms
2026-12-25 10:00:03,250 crossllm.world INFO round 2 starts
2026-12-25 10:00:05,250 crossllm.world INFO round 2 rollout done after 60 ticks
2026-12-25 10:00:05,750 crossllm.serve INFO world of run x finished
"""


def test_a_run_is_cut_into_start_up_tick_loops_boundaries_and_shutdown(tmp_path: Path) -> None:
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "world.log").write_text(WORLD_LOG, encoding="utf-8")
    t0 = fair._at("2026-12-25 10:00:00,000")
    got = fair.stages(tmp_path, t0, t0 + 7.0)
    assert got["startup_s"] == pytest.approx(2.0) and got["round1_s"] == pytest.approx(2.0)
    assert got["tick_loops_s"] == pytest.approx(1.0 + 2.0)
    assert got["boundaries_s"] == pytest.approx(0.25 + 0.5)  # 1 -> 2, and the last commit -> finished
    assert got["shutdown_s"] == pytest.approx(7.0 - 5.75)
    assert got["joined_s"] == pytest.approx(1.5)
    parts = ("startup_s", "tick_loops_s", "boundaries_s", "shutdown_s")
    assert sum(got[k] for k in parts) == pytest.approx(7.0)
    assert fair._global_ticks(tmp_path) == 150


def test_a_world_log_without_a_finish_is_an_error_naming_it(tmp_path: Path) -> None:
    (tmp_path / "logs").mkdir()
    (tmp_path / "logs" / "world.log").write_text(WORLD_LOG.splitlines()[0] + "\n", encoding="utf-8")
    with pytest.raises(RuntimeError, match=r"world\.log has no round start or no finish line"):
        fair.stages(tmp_path, 0.0, 1.0)


def test_the_docs_table_is_spliced_between_its_markers_only() -> None:
    start, end = table.TABLE_START, table.TABLE_END
    page = f"intro\n{start}\nold\n{end}\noutro\n"
    assert table.splice(page, "| new |\n") == f"intro\n{start}\n\n| new |\n\n{end}\noutro\n"
    for bad in ("no markers", f"{end}\n{start}", f"{start}{start}"):
        with pytest.raises(ValueError, match=r"page\.md: wants one"):
            table.splice(bad, "x", "page.md")
