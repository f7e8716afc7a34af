"""`make bench`'s table on a tiny configuration: every section runs for real (learner, in-process,
the fair benchmark's whole commands (in-process, distributed forked / spawned / one robot process,
the bus floor) with the robots' PSS and RSS, a boundary at 500 ms stub latency, N-scaling at N = 2, the
bus round trip; not the secure profile), then the table's structure is checked and every ratio it
prints is checked against the quotient of the two values printed beside it."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

from tests.helpers import REPO

pytest.importorskip("stable_baselines3", reason="the bench extra is not installed: make install-bench")

pytestmark = pytest.mark.timeout(600)

ROW_HEAD = "| measurement | unit | value | anchor | anchor value | ratio | n |"


def _cells(line: str) -> list[str]:
    return [c.strip() for c in line.strip().strip("|").split("|")]


def _number(text: str) -> float:
    return float(text.rstrip("×"))


def _close(printed_ratio: str, a: str, b: str) -> bool:
    """The printed ratio (2 decimals) equals a / b of the printed values (>= 4 significant digits)."""
    quotient = _number(a) / _number(b)
    return abs(_number(printed_ratio) - quotient) <= 0.0051 + 0.002 * quotient


def test_close_is_strict_enough() -> None:
    assert _close("2.00×", "1000", "500.0")
    assert not _close("2.02×", "1000", "500.0")
    assert not _close("0.50×", "1000", "500.0")


def test_tiny_table(tmp_path: Path) -> None:
    from bench import table

    tiny = table.BenchConfig(
        name="tiny", learner_steps=40, learner_reps=1, learner_warmup=40, inproc_reps=1, c4_rounds=1,
        c4_max_ticks=60, c4_reps=1, memory_robots=(), memory_rounds=1,
        boundary_rounds=2, scaling_robots=(2,), scaling_grouped=((2, 2),),
        scaling_rounds=2, scaling_timeout_s=300, bus_n=50, tls=False, durability_rounds=2, durability_reps=1,
        durability_saves=3, signing_n=50, signing_reps=1, floors_ticks=50, recording_runs=1,
        recording_rounds=1,
    )  # fmt: skip
    results = table.collect(tiny)
    md, js = table.write(results, tmp_path)
    text = md.read_text(encoding="utf-8")
    lines = text.splitlines()

    # the header: date, host, load at start and end, commit
    assert re.match(r"Benchmark table .*tiny.*\d{4}-\d\d-\d\d \d\d:\d\d UTC", lines[0])
    assert re.match(r"host: .+, \d+ cores, [\d.]+ GiB; python [\d.]+, torch .+; commit \w+", lines[1])
    assert re.match(r"load average \(1/5/15 min\) at start [\d.]+ / [\d.]+ / [\d.]+, at end [\d.]+", lines[2])

    # the ratio table: every row, every ratio = value / anchor value as printed
    start = lines.index(ROW_HEAD)
    body = []
    for line in lines[start + 2 :]:
        if not line.startswith("|"):
            break
        body.append(_cells(line))
    names = [row[0] for row in body]
    for wanted in ("learner step, ours (fast)", "learner step, ours (torch)", "learner step, reference",
                   "distributed CLI wall (services forked)", "distributed CLI wall, services spawned",
                   "distributed CLI wall, all robots in one process",
                   "distributed start-up (command -> round 1)",
                   "distributed tick loops, forked", "distributed boundaries and last commit, forked",
                   "distributed shutdown", "distributed tick loop per global tick, forked",
                   "robot process PSS, N = 3, forked", "robot process RSS, N = 3, forked",
                   "round boundary at stub latency 500 ms",
                   "Step -> ActionMsg round trip p50, Zenoh", "checkpoint save (",
                   "per round, in-memory bus, durable (fsync, SQLite FULL)",
                   "round trip p50, run key signing on", "sign + verify one Step",
                   "one 3-robot tick p50, this project's bus", "one 3-robot tick p50, os.pipe",
                   "C4 K = 1 distributed wall, --record"):  # fmt: skip
        assert any(wanted in name for name in names), (wanted, names)
    anchors = {row[0]: row[3] for row in body}
    assert anchors["learner step, ours (fast)"] == "SB3 DQN"
    assert anchors["C4 K = 1 distributed CLI wall, services spawned"] == "C4 K = 1 in-process CLI wall"
    assert anchors["robot process PSS, N = 3, forked"] == "spawned"
    floors = [row for row in body if row[3].startswith("bare lock-step floor")]
    assert [row[3].split("`")[1] for row in floors] == ["bus", "zenoh-peer", "zenoh-client", "pipe"]
    assert anchors["round boundary at stub latency 500 ms, N = 3"] == "L (one LLM call)"
    assert anchors["one 3-robot tick p50, this project's bus (peers, signed)"] == "raw Zenoh peer floor p50"
    for what, _unit, value, _anchor, anchor_value, ratio, _reps in body:
        assert _number(value) > 0 and _number(anchor_value) > 0, what
        assert ratio.endswith("×") and _close(ratio, value, anchor_value), (what, value, anchor_value, ratio)
    boundary = next(row for row in body if row[0].startswith("round boundary"))
    assert boundary[4] == "500.0"

    # the N-scaling table: ratios vs the first N, aggregate = N x per-robot
    head = next(i for i, line in enumerate(lines) if line.startswith("| N | K | boundary ms"))
    scaling = [_cells(line) for line in lines[head + 2 :] if line.startswith("|")]
    assert [row[:2] for row in scaling] == [["2", "1"], ["2", "2"]]  # then both robots in one process
    for n, _k, bound, bound_ratio, agg, per_robot, per_ratio, rss, rss_all, wall in scaling:
        assert abs(_number(agg) / 2 - _number(per_robot)) <= 0.002 * _number(per_robot) + 0.06
        assert 20 < _number(rss) < 2000 and _number(wall) > 0 and _number(bound) > 0
        assert abs(_number(rss_all) / int(n) - _number(rss)) <= 0.002 * _number(rss) + 0.06
        assert _close(bound_ratio, bound, scaling[0][2]) and _close(per_ratio, per_robot, scaling[0][5])
    assert scaling[0][3] == "1.00×" and scaling[0][6] == "1.00×"
    grouped = next(r for r in json.loads(js.read_text(encoding="utf-8"))["scaling"] if r["per_process"] == 2)
    assert grouped["robot_processes"] == 1  # two robots, one process

    # the JSON twin holds the same rows, and the ratio as the quotient of the unrounded medians
    doc = json.loads(js.read_text(encoding="utf-8"))
    assert [r["what"] for r in doc["rows"]] == names
    for r in doc["rows"]:
        assert r["ratio"] == pytest.approx(r["value"] / r["anchor_value"])

    # the fair benchmark's stages add up to each distributed command's wall
    fair = doc["fair"]
    for name in ("distributed", "distributed, spawned", "distributed, robots in one process"):
        (wall,), (stages,) = fair[name]["wall_s"], fair[name]["stages"]
        parts = ("startup_s", "tick_loops_s", "boundaries_s", "shutdown_s")
        assert sum(stages[k] for k in parts) == pytest.approx(wall, abs=0.05), (name, stages, wall)
        assert 0 < stages["router_up_s"] <= stages["services_started_s"] <= stages["round1_s"], (name, stages)
    assert fair["global_ticks"] > 3 and len(fair["distributed"]["pss_mib"]) == 3  # one process per robot
    assert len(fair["distributed, robots in one process"]["pss_mib"]) == 1

    # the docs page's table is re-rendered from the JSON twin between its markers, and the
    # README's short one (the distributed run against the in-process CLI, with ratios) between its own
    page, readme = tmp_path / "page.md", tmp_path / "README.md"
    page.write_text(f"# Benchmarks\n\nbefore\n{table.TABLE_START}\nold table\n{table.TABLE_END}\nafter\n")
    readme.write_text(f"# crossllm\n{table.README_START}\nold\n{table.README_END}\nrest\n")
    argv = [sys.executable, "-m", "bench", "--from-json", str(js), "--docs", str(page),
            "--readme", str(readme)]  # fmt: skip
    proc = subprocess.run(argv, cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr[-2000:]
    spliced = page.read_text(encoding="utf-8")
    assert "old table" not in spliced and spliced.startswith("# Benchmarks\n\nbefore\n")
    assert text.strip() in spliced and spliced.endswith(f"{table.TABLE_END}\nafter\n")
    short = readme.read_text(encoding="utf-8")
    assert "old" not in short and short.startswith("# crossllm\n") and short.endswith("\nrest\n")
    short_rows = [_cells(line) for line in short.splitlines() if line.startswith("| C4")]
    assert [row[0] for row in short_rows] == [
        f"C4 K = 1 distributed {what}"
        for what in ("CLI wall (services forked)", "start-up (command -> round 1), forked",
                     "tick loops, forked", "boundaries and last commit, forked",
                     "shutdown (world done -> command exit), forked", "tick loop per global tick, forked")
    ]  # fmt: skip
    inproc = "C4 K = 1 in-process CLI wall"
    floor = "bare lock-step floor `zenoh-peer` per tick"
    assert [row[2] for row in short_rows] == [inproc, "spawned", inproc, inproc, inproc, floor]
    for what, value, _anchor, anchor_value, ratio in short_rows:  # the same numbers as the big table
        assert value.split()[0] == next(r[2] for r in body if r[0] == what), what
        assert _close(ratio, value.split()[0], anchor_value.split()[0]), (what, ratio)
    assert f"commit {doc['meta']['commit']}" in short
