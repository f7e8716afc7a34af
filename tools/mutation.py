"""Mutation testing of the pure core with mutmut (issue #13 item 3): `make mutation`, `make mutation-sample`.

mutmut runs inside a *snapshot* of the work tree, outside the repository (default
$TMPDIR/crossllm-mutation): mutmut reads its settings only from pyproject.toml, and the snapshot's
copy names the selected modules' files and tests (`write_config`) without editing the repository's;
other engineers edit the tree meanwhile, and mutmut's ./mutants folder lives in the snapshot.

The tests are the FAST unit tests (`-m "not slow"`) that exercise each module (MODULES below);
within them mutmut 3 runs, per mutant, only the tests that called the mutated function during its
stats run. One worker, `nice -n 19`, a CPU-time limit per mutant (mutmut's timeout settings in
[tool.mutmut] of pyproject.toml) and a wall-clock budget for the whole run.

Guards against the "no tests ran" trap (a mutant that survives because the tests import other code):
mutmut's own forced-fail run (every trampoline raises: the tests must fail), a CANARY per module (a
named mutant that the tests must kill, found by its diff), and "no tests" mutants count as not
killed in the score.

    python tools/mutation.py                       # every module, every mutant
    python tools/mutation.py --modules control,ucb # some modules
    python tools/mutation.py --sample 40 --seed 0 --min-score 80   # the seeded sample (CI)

Exit status: 0, or 1 if the score is below --min-score, a canary survived, or mutmut failed.
"""

from __future__ import annotations

import difflib
import json
import os
import random
import re
import shutil
import signal
import subprocess
import sys
import time
import tomllib
from collections import Counter
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path

import click

REPO = Path(__file__).resolve().parent.parent


@dataclass(frozen=True)
class Module:
    files: tuple[str, ...]  # paths under the snapshot, shared/...
    tests: tuple[str, ...]  # fast unit tests (tests/unit/<name>.py) that exercise them
    canary: tuple[str, str]  # (function, regex on the mutant's added line): a mutant the tests must kill
    kills: tuple[str, ...] = ()  # the tests written to kill surviving mutants (left out by --baseline)


MODULES: dict[str, Module] = {
    "control": Module(
        files=tuple(f"shared/control/{f}.py" for f in ("encoding", "rewards", "controllers", "tick_llm")),
        tests=(
            "test_rules",
            "test_controllers",
            "test_hand_cases",
            "test_boundary",
            "test_boundary_credit_and_history",
        ),
        canary=("x_c4_reward", r"r \+= -1\.02"),
        kills=("test_tick_llm_and_rewards",),
    ),
    "ucb": Module(
        files=("shared/robot/ucb.py",),
        tests=("test_rules", "test_boundary_credit_and_history", "test_boundary"),
        canary=("xǁUcbStateǁcredit", r"counts\[arm\] \+= 2"),
        kills=("test_ucb",),
    ),
    "learning": Module(
        files=tuple(
            f"shared/learning/{f}.py"
            for f in ("__init__", "agent", "buffer", "fast", "network", "reference", "spec", "torch_fast")
        ),
        tests=("test_learning", "test_learning_torch"),
        canary=("xǁReplayBufferǁadd", r"."),
        kills=("test_learning_checkpoints_and_specs", "test_learning_precision"),
    ),
    "metrics": Module(
        files=tuple(f"shared/metrics/{f}.py" for f in ("aggregate", "report_data", "summary", "tables")),
        tests=("test_metrics", "test_report", "test_campaign", "test_oracle_metrics"),
        canary=("x_success_rate", r"."),
        kills=("test_metrics_aggregate", "test_metrics_tables"),
    ),
    "world": Module(
        files=("shared/world/geometry.py", "shared/world/rollout.py"),
        tests=(
            "test_world",
            "test_hand_cases",
            "test_controllers",
            "test_boundary_credit_and_history",
            "test_obstacles",  # issue #11: obstacle motion, platforms and their noise, evaluation streams
            "test_platform",
            "test_eval",
        ),
        canary=("x_patch_of", r"."),
        kills=("test_world_box", "test_world_edges", "test_world_torus"),
    ),
    "policy": Module(
        files=tuple(f"shared/policy/{f}.py" for f in ("schema", "parsing", "prompts")),
        tests=(
            "test_policy",
            "test_stub_llm",
            "test_llm_client_limits",
            "test_boundary_credit_and_history",
            "test_platform",  # issue #11: platform caps, obstacle and platform prompt text
            "test_obstacles",
            "test_prompt_history",  # issue #12: the compact (table) history of a refinement prompt
        ),
        canary=("x_parse_policy_reply", r"."),
        # the first kills of policy and of its history table now live in test_policy, test_prompt_history
        kills=("test_policy_parser_edges", "test_policy_platform_prompt"),
    ),
}
ORDER = ("control", "ucb", "learning", "metrics", "world", "policy")  # nobody else edits the first four


def log(msg: str) -> None:
    print(f"[mutation {time.strftime('%H:%M:%S')}] {msg}", flush=True)


def make_snapshot(work: Path) -> Path:
    """Copy the work tree's tracked and untracked-not-ignored files."""
    snap = work / "snapshot"
    if snap.exists():
        shutil.rmtree(snap)
    snap.mkdir(parents=True)
    listed = subprocess.run(
        ["git", "-C", str(REPO), "ls-files", "-co", "--exclude-standard", "-z"],
        check=True,
        capture_output=True,
    ).stdout.decode()
    for rel in filter(None, listed.split("\0")):
        src = REPO / rel
        if rel.startswith("mutants/") or not src.is_file():
            continue  # deleted in the work tree, or mutmut's own folder
        dst = snap / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)
    return snap


def toml_value(v: object) -> str:
    return json.dumps(v, ensure_ascii=False)  # strings, numbers, booleans and lists: valid TOML as JSON


def write_config(snap: Path, names: list[str], baseline: bool = False) -> list[str]:
    """The snapshot's [tool.mutmut]: the repository's settings plus the selected modules' files/tests."""
    text = (snap / "pyproject.toml").read_text()
    base = dict(tomllib.loads(text).get("tool", {}).get("mutmut", {}))
    files = [f for n in names for f in MODULES[n].files if (snap / f).exists()]
    tests: list[str] = []
    for n in names:
        for t in (*MODULES[n].tests, *(() if baseline else MODULES[n].kills)):
            path = f"tests/unit/{t}.py"
            if (snap / path).exists() and path not in tests:
                tests.append(path)
    # the other packages are copied whole into mutants/ too: tests import them and read their files
    also = ["crossllm", "contracts", "services"]
    base.update(
        source_paths=["shared"], also_copy=also, only_mutate=files, pytest_add_cli_args_test_selection=tests
    )
    body = "\n".join(f"{k} = {toml_value(v)}" for k, v in base.items())
    text = re.sub(r"(?ms)^\[tool\.mutmut\]\n.*?(?=^\[|\Z)", "", text)
    (snap / "pyproject.toml").write_text(f"{text.rstrip()}\n\n[tool.mutmut]\n{body}\n")
    return files


def list_mutants(snap: Path, files: list[str]) -> dict[str, tuple[str, str]]:
    """mutant name -> (file, diff), generated the way `mutmut run` generates them (same mutmut API)."""
    from mutmut.mutation.data import LineSpan
    from mutmut.mutation.file_mutation import mutate_file_contents
    from mutmut.utils.format_utils import get_mutant_name

    out: dict[str, tuple[str, str]] = {}
    for f in files:
        mutated = mutate_file_contents(f, (snap / f).read_text())
        lines = mutated.code.splitlines()
        spans = mutated.line_span_by_function_name

        def body(fn: str, lines: list[str] = lines, spans: Mapping[str, LineSpan] = spans) -> list[str]:
            span = spans[fn]
            return [ln.replace(fn, "") for ln in lines[span.start - 1 : span.end]]

        for m in mutated.mutant_names:
            orig = m.partition("__mutmut_")[0] + "__mutmut_orig"
            diff = difflib.unified_diff(body(orig), body(m), f, f, lineterm="", n=1)
            out[get_mutant_name(Path(f), m)] = (f, "\n".join(diff))
    return out


def module_of(file: str) -> str:
    return next(n for n, m in MODULES.items() if file in m.files)


def find_canary(name: str, mutants: dict[str, tuple[str, str]]) -> str:
    func, pattern = MODULES[name].canary
    for mutant, (_, diff) in sorted(mutants.items(), key=lambda kv: natural(kv[0])):
        added = [ln[1:] for ln in diff.splitlines() if ln.startswith("+") and not ln.startswith("+++")]
        if f".{func}__mutmut_" in mutant and any(re.search(pattern, ln) for ln in added):
            return mutant
    raise SystemExit(f"mutation: no canary mutant for module {name!r} ({func}, /{pattern}/): update MODULES")


def natural(s: str) -> tuple[str, int]:
    head, _, num = s.rpartition("__mutmut_")
    return head, int(num) if num.isdigit() else 0


def read_results(snap: Path, files: list[str]) -> dict[str, str]:
    from mutmut.stats import status_by_exit_code

    status: dict[str, str] = {}
    for f in files:
        meta = snap / "mutants" / (f + ".meta")
        if meta.exists():
            for k, code in json.loads(meta.read_text())["exit_code_by_key"].items():
                status[k] = status_by_exit_code[code]
    return status


def run_mutmut(snap: Path, names: list[str], budget: float) -> int:
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", PYTHONHASHSEED="0")
    env.pop("CROSSLLM_NO_SKIPS", None)
    cmd = ["nice", "-n", "19", sys.executable, "-m", "mutmut", "run", "--max-children", "1", *names]
    log(f"mutmut run in {snap} ({len(names) or 'all'} mutants named), budget {budget:.0f} s")
    with (snap / "mutmut.log").open("w") as out:
        proc = subprocess.Popen(
            cmd, cwd=snap, env=env, stdout=out, stderr=subprocess.STDOUT, start_new_session=True
        )
        try:
            return proc.wait(timeout=budget)
        except subprocess.TimeoutExpired:
            log("budget used up: stopping mutmut; the mutants not yet tried count as not checked")
            os.killpg(proc.pid, signal.SIGTERM)
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
            return -1


@click.command(help=__doc__.split("\n\n")[0])
@click.option(
    "--modules", default=",".join(ORDER), show_default=True, help=f"Comma-separated, of {', '.join(ORDER)}."
)
@click.option(
    "--sample",
    type=int,
    default=0,
    show_default=True,
    help="Test a seeded random sample of N mutants (0: all).",
)
@click.option("--seed", type=int, default=0, show_default=True)
@click.option(
    "--min-score", type=float, default=0.0, show_default=True, help="Exit 1 below this percentage killed."
)
@click.option(
    "--budget", type=float, default=4 * 3600.0, show_default=True, help="Wall-clock seconds for mutmut."
)
@click.option(
    "--workdir", type=click.Path(path_type=Path), show_default=True,
    default=Path(os.environ.get("TMPDIR", "/tmp")) / "crossllm-mutation",
)  # fmt: skip
@click.option("--json", "json_out", type=click.Path(path_type=Path), help="Also write the results here.")
@click.option("--baseline", is_flag=True, help="Leave out each module's kill tests (MODULES[...].kills).")
@click.option("--list", "list_only", is_flag=True, help="Only list the mutants per module and the canaries.")
def main(
    modules: str,
    sample: int,
    seed: int,
    min_score: float,
    budget: float,
    workdir: Path,
    json_out: Path | None,
    baseline: bool,
    list_only: bool,
) -> None:
    names = [n.strip() for n in modules.split(",") if n.strip()]
    unknown = [n for n in names if n not in MODULES]
    if unknown:
        raise click.BadParameter(
            f"unknown module(s) {unknown}; known: {', '.join(ORDER)}", param_hint="--modules"
        )
    sys.exit(mutate(names, sample, seed, min_score, budget, workdir, json_out, baseline, list_only))


def mutate(
    names: list[str],
    sample: int,
    seed: int,
    min_score: float,
    budget: float,
    workdir: Path,
    json_out: Path | None,
    baseline: bool,
    list_only: bool,
) -> int:
    """The whole run; its exit status."""
    t0 = time.monotonic()
    snap = make_snapshot(workdir.resolve())
    files = write_config(snap, names, baseline)
    os.chdir(snap)
    mutants = list_mutants(snap, files)
    canaries = {n: find_canary(n, mutants) for n in names}
    log(f"snapshot ready; {len(mutants)} mutants in {len(files)} files; canaries {sorted(canaries.values())}")

    if list_only:
        for n in names:
            print(n, sum(1 for f, _ in mutants.values() if module_of(f) == n), "mutants; canary", canaries[n])
            print(mutants[canaries[n]][1])
        return 0
    chosen: list[str] = []
    if sample:
        pool = sorted(set(mutants) - set(canaries.values()), key=natural)
        chosen = sorted(random.Random(seed).sample(pool, min(sample, len(pool))), key=natural)
        chosen += sorted(canaries.values())
    rc = run_mutmut(snap, chosen, budget)
    elapsed = time.monotonic() - t0

    status = read_results(snap, files)
    tried = chosen or sorted(status, key=natural)
    counted = {m: status.get(m, "not checked") for m in tried if m not in canaries.values() or not sample}
    ok = True
    print()
    print(
        f"{'module':<10} {'mutants':>7} {'killed':>6} {'timeout':>7} {'survived':>8} {'no tests':>8} "
        f"{'unchecked':>9} {'score':>7}"
    )
    rows = {}
    for n in names:
        c = Counter(s for m, s in counted.items() if module_of(mutants[m][0]) == n)
        checked = sum(c.values()) - c["not checked"] - c["skipped"]
        killed = c["killed"] + c["timeout"] + c["caught by type check"]
        score = 100.0 * killed / checked if checked else 0.0
        rows[n] = {"status": dict(c), "score": round(score, 1)}
        print(
            f"{n:<10} {sum(c.values()):>7} {c['killed']:>6} {c['timeout']:>7} {c['survived']:>8} "
            f"{c['no tests']:>8} {c['not checked']:>9} {score:>6.1f}%"
        )
    c = Counter(counted.values())
    checked = sum(c.values()) - c["not checked"] - c["skipped"]
    killed = c["killed"] + c["timeout"] + c["caught by type check"]
    score = 100.0 * killed / checked if checked else 0.0
    print(
        f"{'total':<10} {sum(c.values()):>7} {c['killed']:>6} {c['timeout']:>7} {c['survived']:>8} "
        f"{c['no tests']:>8} {c['not checked']:>9} {score:>6.1f}%   ({elapsed:.0f} s)"
    )

    for n, canary in canaries.items():
        s = status.get(canary, "not checked")
        if s not in ("killed", "not checked"):
            print(f"CANARY {canary} ({n}) was {s}, not killed: the tests do not exercise the mutated code")
            ok = False
        elif s == "not checked" and rc != -1:
            print(f"CANARY {canary} ({n}) was not checked")
            ok = False
    if rc not in (0, -1):
        print(f"mutmut exited {rc}; see {snap / 'mutmut.log'}")
        ok = False
    if rc == -1 and sample:  # a gate must judge the whole sample and every canary, not a part
        print(f"the {budget:g} s budget ran out before the sample was done: the gate cannot pass")
        ok = False
    if checked == 0:
        print("no mutant was checked")
        ok = False

    survivors = [m for m, s in counted.items() if s not in ("killed", "timeout", "not checked", "skipped")]
    if survivors:
        print(f"\n{len(survivors)} surviving mutants (status, name, diff):")
        for m in survivors:
            print(f"\n--- {counted[m]}: {m}")
            print("\n".join(ln for ln in mutants[m][1].splitlines()[2:]))
    if json_out:
        json_out.write_text(
            json.dumps(
                {
                    "modules": rows,
                    "score": round(score, 1),
                    "elapsed_s": round(elapsed),
                    "status": counted,
                    "seed": seed,
                    "sample": sample,
                },
                indent=1,
            )
        )
    if score < min_score:
        print(f"\nscore {score:.1f}% is below --min-score {min_score}%")
        ok = False
    print(f"\nmutation: {'OK' if ok else 'FAILED'}; snapshot and mutmut.log in {snap}")
    return 0 if ok else 1


if __name__ == "__main__":
    main()
