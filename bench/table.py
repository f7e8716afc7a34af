"""One benchmark table: every section of `make bench` in one run, every ratio against its anchor.

`collect(config)` runs the sections (each still prints its own output), `rows(results)` turns
their numbers into the table's rows, `render(results)` prints them as Markdown and `write` puts
that and a JSON twin (every rep's raw numbers) in runs/bench/. A ratio in the table is always the
quotient of the two medians printed beside it; the learner section's own "vs SB3" column is the
median of per-rep ratios, so the two can differ slightly.

    python -m bench [--quick] [--out runs/bench]
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import platform
import statistics
import time
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from services.provenance import git_state


@dataclass(frozen=True)
class BenchConfig:
    name: str = "full"
    learner_steps: int = 2000
    learner_reps: int = 5
    learner_warmup: int = 1000
    inproc_reps: int = 3  # the in-process C4 section (K = 30)
    c4_rounds: int = 30
    c4_max_ticks: int | None = None  # None: C4's T_max (1000)
    c4_reps: int = 3  # interleaved reps of every whole-command variant (bench/fair.py)
    memory_robots: tuple[int, ...] = (24,)  # robot PSS / RSS at these N too (N = 3: the C4 runs')
    memory_rounds: int = 2
    boundary_latency_ms: float = 500.0
    boundary_rounds: int = 4
    scaling_robots: tuple[int, ...] = (3, 8, 24, 48)
    scaling_grouped: tuple[tuple[int, int], ...] = ((24, 4), (48, 4))  # (N, robots per process)
    scaling_rounds: int = 4
    scaling_timeout_s: float = 1800.0
    bus_n: int = 2000
    tls: bool = True
    tls_n: int = 500  # bench/tls.py's --n, --reps and --runs
    tls_reps: int = 5
    tls_runs: int = 2
    durability_rounds: int = 10  # bench/durability.py: fsync on vs off
    durability_reps: int = 3
    durability_saves: int = 30
    signing: bool = True
    signing_n: int = 500  # bench/signing.py's --n and --reps
    signing_reps: int = 5
    floors_ticks: int = 3000  # bench/floors.py: one 3-robot tick per transport (0: skipped)
    recording_runs: int = 3  # bench/recording.py's --runs and --rounds: C4 without and with --record
    recording_rounds: int = 3


FULL = BenchConfig()
QUICK = BenchConfig(
    name="quick", learner_steps=500, learner_reps=1, learner_warmup=300, inproc_reps=1, c4_rounds=10,
    c4_reps=1, memory_robots=(), boundary_rounds=3, scaling_robots=(3, 8),
    scaling_grouped=((8, 4),), scaling_rounds=3,
    bus_n=500,
    tls_n=200, tls_reps=1, tls_runs=1, durability_rounds=3, durability_reps=1, durability_saves=10,
    signing_n=200, signing_reps=1, floors_ticks=1000, recording_runs=1, recording_rounds=2,
)  # fmt: skip


def _cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def _mem_gib() -> float:
    try:
        for line in Path("/proc/meminfo").read_text().splitlines():
            if line.startswith("MemTotal:"):
                return int(line.split()[1]) / 2**20
    except OSError:
        pass
    return float("nan")


def host() -> dict[str, Any]:
    import torch  # the learner's version is part of the setting

    code = git_state()  # what config.json's provenance records too
    return {
        "cpu": _cpu_model(),
        "cores": os.cpu_count(),
        "mem_gib": round(_mem_gib(), 1),
        "python": platform.python_version(),
        "torch": torch.__version__,
        "commit": (code["commit"] or "unknown")[:12],
        "dirty": bool(code["dirty"]),
    }


def collect(config: BenchConfig) -> dict[str, Any]:
    """Run every section once, in the order of `make bench`; return their numbers."""
    from bench import bus, distributed, durability, fair, floors, learner, recording, signing, tls

    started = time.time()
    meta: dict[str, Any] = {
        "date": datetime.now(UTC).strftime("%Y-%m-%d %H:%M UTC"),
        "config": config.name,
        "load_start": list(os.getloadavg()),
        **host(),
    }
    res: dict[str, Any] = {"meta": meta, "settings": dataclasses.asdict(config)}
    res["learner"] = learner.step_rates(config.learner_steps, config.learner_reps, config.learner_warmup)
    res["inproc"] = distributed.c4_wall_time(config.inproc_reps, config.c4_rounds, config.c4_max_ticks)
    # the floors once, in their own section below (bench/floors.py), not interleaved here as well
    res["fair"] = fair.compare(config.c4_rounds, config.c4_reps, config.c4_max_ticks, floors=())
    mem = config.memory_robots
    res["memory"] = fair.memory(mem, config.memory_rounds, config.c4_max_ticks) if mem else []
    res["boundary"] = distributed.boundary_latency(config.boundary_latency_ms, config.boundary_rounds)
    res["scaling"] = (
        distributed.scaling(
            list(config.scaling_robots),
            config.scaling_rounds,
            config.scaling_timeout_s,
            config.scaling_grouped,
        )
        if config.scaling_robots or config.scaling_grouped
        else []
    )
    res["bus"] = bus.round_trips(config.bus_n)
    res["tls"] = tls.secure_cost(config.tls_n, config.tls_reps, config.tls_runs) if config.tls else None
    res["durability"] = durability.cost(
        config.durability_rounds, config.durability_reps, config.durability_saves, config.c4_max_ticks
    )
    res["signing"] = signing.signing_cost(config.signing_n, config.signing_reps) if config.signing else None
    res["floors"] = floors.every_floor(3, config.floors_ticks) if config.floors_ticks else None
    res["recording"] = (
        recording.recording_cost(config.recording_runs, config.recording_rounds)
        if config.recording_runs
        else None
    )
    meta["load_end"] = list(os.getloadavg())
    meta["took_s"] = time.time() - started
    return res


# -- the table ---------------------------------------------------------------------------------
@dataclass
class Row:
    what: str
    unit: str
    value: float
    anchor: str
    anchor_value: float
    reps: int

    @property
    def ratio(self) -> float:
        return self.value / self.anchor_value if self.anchor_value else float("nan")


def num(x: float) -> str:
    """At least 4 significant digits, no exponent, no separators (the table is parsed back)."""
    if x != x:  # NaN
        return "n/a"
    if x == 0:
        return "0"
    return f"{x:.{max(0, 3 - math.floor(math.log10(abs(x))))}f}"


def _med(values: list[float]) -> float:
    return statistics.median(values) if values else float("nan")


def rows(res: dict[str, Any]) -> list[Row]:
    out: list[Row] = []
    rates: dict[str, list[float]] = res["learner"]
    sb3 = rates["sb3"]
    names = {"fast": "learner step, ours (fast)", "torch": "learner step, ours (torch)",
             "reference": "learner step, reference (torch autograd)"}  # fmt: skip
    for side, what in names.items():
        if side in rates:
            out.append(Row(what, "steps/s", _med(rates[side]), "SB3 DQN", _med(sb3), len(sb3)))
    out += fair_rows(res["fair"], res["settings"]["c4_rounds"], res.get("floors"))
    out += memory_rows(res.get("memory") or [])
    b = res["boundary"]
    lat = b["latency_ms"]
    out.append(Row(f"round boundary at stub latency {lat:.0f} ms, N = 3", "ms", _med(b["boundary_ms"]),
                   "L (one LLM call)", lat, len(b["boundary_ms"])))  # fmt: skip
    bus = res["bus"]
    out.append(Row("Step -> ActionMsg round trip p50, Zenoh via router", "µs", bus["zenoh_p50_us"],
                   "in-memory bus p50", bus["memory_p50_us"], bus["n"]))  # fmt: skip
    tls = res.get("tls")
    if tls:
        rtt, runs, k_tls = tls["reps"], tls["runs"], tls["rounds"]
        out += [
            Row("Step -> ActionMsg round trip p50, mTLS + ACL", "µs", tls["tls p50"], "TCP p50",
                tls["tcp p50"], rtt),
            Row(f"C4 K = {k_tls} distributed wall, mTLS + ACL", "s", tls["tls"], "TCP", tls["tcp"], runs),
        ]  # fmt: skip
    dur = res.get("durability")
    if dur:  # issue #21: what the fsyncs of checkpoints, run.json, exports and metrics commits cost
        saves, runs, k_dur = len(dur["save_on_ms"]), len(dur["run_on_s"]), dur["rounds"]
        per_round = [1000 * s / k_dur for s in dur["run_on_s"]], [1000 * s / k_dur for s in dur["run_off_s"]]
        out += [
            Row(f"checkpoint save ({dur['checkpoint_bytes'] // 1024} KiB), fsync file + directory", "ms",
                _med(dur["save_on_ms"]), "the same without fsync", _med(dur["save_off_ms"]), saves),
            Row("metrics row commit, SQLite synchronous=FULL", "ms", dur["commit_on_ms"], "NORMAL",
                dur["commit_off_ms"], dur["commits"]),
            Row(f"C4 K = {k_dur} per round, in-memory bus, durable (fsync, SQLite FULL)", "ms",
                _med(per_round[0]), "no fsync, SQLite NORMAL", _med(per_round[1]), runs),
        ]  # fmt: skip
    sig = res.get("signing")
    if sig:
        n_sig = sig["reps"]
        out += [
            Row("Step -> ActionMsg round trip p50, run key signing on", "µs", sig["on p50"],
                "signing off p50", sig["off p50"], n_sig),
            Row("sign + verify one Step (HMAC-SHA256)", "µs", sig["sign_us"] + sig["verify_us"],
                "round trip p50, signing off", sig["off p50"], 5),
        ]  # fmt: skip
    fl = res.get("floors")
    if fl:  # bench/floors.py: one 3-robot tick, each transport a fresh command
        peer = fl["zenoh-peer"]
        out += [
            Row(f"one {peer['robots']}-robot tick p50, {name}", "µs", fl[variant]["per_tick_us_median"],
                "raw Zenoh peer floor p50", peer["per_tick_us_median"], fl[variant]["ticks"])
            for variant, name in (("bus", "this project's bus (peers, signed)"),
                                  ("zenoh-client", "raw Zenoh via a router"), ("pipe", "os.pipe"))
        ]  # fmt: skip
    rec = res.get("recording")
    if rec:  # issue #24: the recorder beside the run's services
        k_rec = rec["rounds"]
        out.append(Row(f"C4 K = {k_rec} distributed wall, --record", "s", rec["on"], "without --record",
                       rec["off"], rec["runs"]))  # fmt: skip
    return out


def fair_rows(f: dict[str, Any], k: int, fl: dict[str, Any] | None = None) -> list[Row]:
    """bench/fair.py's whole commands: every distributed variant against the in-process CLI, the
    forked start-up against the spawned one, its stages, its tick loop against the floors."""
    from bench.fair import stage_medians

    shape, reps = f"C4 K = {k}", len(f["inproc_s"])
    inproc, anchor = _med(f["inproc_s"]), f"C4 K = {k} in-process CLI wall"
    fork, spawned, grouped = (
        f[n] for n in ("distributed", "distributed, spawned", "distributed, robots in one process")
    )
    st_fork, st_spawn = stage_medians(fork), stage_medians(spawned)
    out = [
        Row(f"{shape} distributed CLI wall (services forked)", "s", _med(fork["wall_s"]), anchor, inproc,
            reps),
        Row(f"{shape} distributed CLI wall, services spawned", "s", _med(spawned["wall_s"]), anchor, inproc,
            reps),
        Row(f"{shape} distributed CLI wall, all robots in one process", "s", _med(grouped["wall_s"]), anchor,
            inproc, reps),
        Row(f"{shape} distributed CLI wall (services forked)", "s", _med(fork["wall_s"]),
            "services spawned", _med(spawned["wall_s"]), reps),
        Row(f"{shape} distributed start-up (command -> round 1), forked", "s", st_fork["startup_s"],
            "spawned", st_spawn["startup_s"], reps),
        Row(f"{shape} distributed, all robots joined, forked", "s", st_fork["joined_s"], "spawned",
            st_spawn["joined_s"], reps),
    ]  # fmt: skip
    for stage, what in (("tick_loops_s", "tick loops"), ("boundaries_s", "boundaries and last commit"),
                        ("shutdown_s", "shutdown (world done -> command exit)")):  # fmt: skip
        out.append(Row(f"{shape} distributed {what}, forked", "s", st_fork[stage], anchor, inproc, reps))
    for what in ("PSS", "RSS"):  # the C4 runs' robot processes, sampled while they ran
        key = f"{what.lower()}_mib"
        out.append(Row(f"robot process {what}, N = 3, forked", "MiB", _med(fork[key]), "spawned",
                       _med(spawned[key]), len(fork[key])))  # fmt: skip
    ticks = max(int(f["global_ticks"]), 1)
    per_tick = 1e6 * st_fork["tick_loops_s"] / ticks
    floors = {name: [r for r in runs if r] for name, runs in f["floors"].items()}  # interleaved ones
    for name, got in (fl or {}).items():  # or `make bench`'s floors section (bench/floors.py)
        floors.setdefault(name, []).append(got)
    for name, got in floors.items():
        floor = _med([r["per_tick_us_median"] for r in got])
        out.append(Row(f"{shape} distributed tick loop per global tick, forked", "µs", per_tick,
                       f"bare lock-step floor `{name}` per tick", floor, len(got)))  # fmt: skip
    return out


def memory_rows(rows_: list[dict[str, Any]]) -> list[Row]:
    """Per N: a robot process's PSS forked against spawned, and its RSS."""
    by = {(r["n"], r["start"]): r for r in rows_ if "error" not in r}
    out = []
    for n in sorted({n for n, _ in by}):
        fork, spawned = by.get((n, "fork")), by.get((n, "spawn"))
        if fork and spawned:
            out += [
                Row(f"robot process PSS, N = {n}, forked", "MiB", fork["pss_mib"], "spawned",
                    spawned["pss_mib"],
                    fork["processes"]),
                Row(f"robot process RSS, N = {n}, forked", "MiB", fork["rss_mib"], "spawned",
                    spawned["rss_mib"],
                    fork["processes"]),
            ]  # fmt: skip
    return out


def scaling_rows(res: dict[str, Any]) -> tuple[int | None, list[dict[str, Any]]]:
    ok = [r for r in res["scaling"] if "error" not in r and r.get("per_process", 1) == 1]
    anchor = next((r for r in ok if r["n"] == 3), ok[0] if ok else None)
    return (anchor["n"] if anchor else None), res["scaling"]


def _ratio(a: float, b: float) -> str:
    return "n/a" if not b or a != a or b != b else f"{a / b:.2f}×"


def render(res: dict[str, Any]) -> str:
    meta, s = res["meta"], res["settings"]
    dirty = " + uncommitted changes" if meta["dirty"] else ""
    ls, le = meta["load_start"], meta.get("load_end", [float("nan")] * 3)
    lines = [
        f"Benchmark table (`python -m bench`, {meta['config']}), {meta['date']}; "
        f"took {meta.get('took_s', 0) / 60:.0f} min",
        f"host: {meta['cpu']}, {meta['cores']} cores, {meta['mem_gib']} GiB; python {meta['python']}, "
        f"torch {meta['torch']}; commit {meta['commit']}{dirty}",
        f"load average (1/5/15 min) at start {ls[0]:.2f} / {ls[1]:.2f} / {ls[2]:.2f}, "
        f"at end {le[0]:.2f} / {le[1]:.2f} / {le[2]:.2f}",
        f"medians of n reps (n round trips for the bus rows); ratio = value / anchor value; learner "
        f"{s['learner_reps']} x {s['learner_steps']} steps; C4 variants whole commands from fresh processes, "
        f"interleaved (bench/fair.py)",
        "",
        "| measurement | unit | value | anchor | anchor value | ratio | n |",
        "|---|---|---:|---|---:|---:|---:|",
    ]  # fmt: skip
    for row in rows(res):
        value, anchor_value = num(row.value), num(row.anchor_value)
        ratio = _ratio(row.value, row.anchor_value)
        lines.append(f"| {row.what} | {row.unit} | {value} | {row.anchor} | {anchor_value} | {ratio} | "
                     f"{row.reps or '-'} |")  # fmt: skip
    anchor, scaling = scaling_rows(res)
    if scaling:
        lines += [
            "",
            f"N-scaling (C4, zero-latency stub, {s['scaling_rounds']} rounds; K = robots per process; "
            f"boundary = RoundEnd -> next round, median; RSS = the robot processes' peak VmHWM summed; "
            f"ratios vs N = {anchor}, K = 1)",
            "",
            f"| N | K | boundary ms | boundary vs N = {anchor} | aggregate steps/s | per-robot steps/s | "
            f"per-robot vs N = {anchor} | RSS MiB per robot | RSS MiB all robots | wall s |",
            "|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]  # fmt: skip
        base = next((r for r in scaling if r["n"] == anchor and r.get("per_process", 1) == 1), None)
        for r in scaling:
            k = r.get("per_process", 1)
            if "error" in r or base is None:
                lines.append(f"| {r['n']} | {k} | failed: {r.get('error', '')} | | | | | | | |")
                continue
            total = r.get("rss_mib_total", r["rss_mib_per_robot"] * r["n"])
            bound_ratio = _ratio(r["boundary_ms"], base["boundary_ms"])
            lines.append(
                f"| {r['n']} | {k} | {num(r['boundary_ms'])} | {bound_ratio} | "
                f"{num(r['agg_steps_per_s'])} | {num(r['per_robot_steps_per_s'])} | "
                f"{_ratio(r['per_robot_steps_per_s'], base['per_robot_steps_per_s'])} | "
                f"{num(r['rss_mib_per_robot'])} | {num(total)} | {num(r['wall_s'])} |"
            )
    return "\n".join(lines) + "\n"


TABLE_START, TABLE_END = "<!-- bench-table:start -->", "<!-- bench-table:end -->"
"""docs/benchmarks.md's latest table lies between these lines (`python -m bench --docs` rewrites it)."""
README_START, README_END = "<!-- bench-readme:start -->", "<!-- bench-readme:end -->"
"""The README's short table (`render_readme`): the distributed run against the in-process one."""


def splice(
    page: str, table: str, where: str = "docs/benchmarks.md", start: str = TABLE_START, end: str = TABLE_END
) -> str:
    """`page` with the text between `start` and `end` (the bench-table markers) replaced by `table`."""
    if page.count(start) != 1 or page.count(end) != 1 or page.index(start) > page.index(end):
        raise ValueError(f"{where}: wants one {start} line and one {end} line after it")
    head, rest = page.split(start)
    _, tail = rest.split(end)
    return f"{head}{start}\n\n{table.strip()}\n\n{end}{tail}"


_README_ROWS = (
    ("distributed CLI wall (services forked)", "in-process CLI wall"),
    ("distributed start-up (command -> round 1), forked", "spawned"),
    ("distributed tick loops, forked", "in-process CLI wall"),
    ("distributed boundaries and last commit, forked", "in-process CLI wall"),
    ("distributed shutdown (world done -> command exit), forked", "in-process CLI wall"),
    ("distributed tick loop per global tick, forked", "floor `zenoh-peer`"),
    ("robot process PSS, N = 24, forked", "spawned"),
)


def render_readme(res: dict[str, Any]) -> str:
    """The README's table: a few rows of `rows(res)` (the distributed C4 run against the in-process
    CLI, its stages, its tick against raw Zenoh, a robot's memory), with the run they came from."""
    meta = res["meta"]
    dirty = " + uncommitted changes" if meta["dirty"] else ""
    every = rows(res)
    picked = [r for what, vs in _README_ROWS for r in every if r.what.endswith(what) and vs in r.anchor]
    lines = [
        "| measurement | value | against | its value | ratio |",
        "|---|---:|---|---:|---:|",
        *(f"| {r.what} | {num(r.value)} {r.unit} | {r.anchor} | {num(r.anchor_value)} {r.unit} | "
          f"{_ratio(r.value, r.anchor_value)} |" for r in picked),
        "",
        f"`make bench`, {meta['date']}, commit {meta['commit']}{dirty}; {meta['cores']} cores of an "
        f"{meta['cpu']}; medians of interleaved whole commands.",
    ]  # fmt: skip
    return "\n".join(lines)


def write(res: dict[str, Any], out_dir: Path) -> tuple[Path, Path]:
    out_dir.mkdir(parents=True, exist_ok=True)
    md, js = out_dir / "latest.md", out_dir / "latest.json"
    md.write_text(render(res), encoding="utf-8")
    doc = {**res, "rows": [{**dataclasses.asdict(r), "ratio": r.ratio} for r in rows(res)]}
    js.write_text(json.dumps(doc, indent=1, default=str), encoding="utf-8")
    return md, js
