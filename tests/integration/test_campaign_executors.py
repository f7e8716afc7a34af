"""Campaign executors in processes of their own: CLI job pods, Ray, the emitted k8s Job under
kubernetes-validate, the CLI's mode errors."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest
import yaml

from crossllm.campaign import CampaignSpec, load_spec, run_campaign
from crossllm.campaign.spec import SPEC_FILE, write_spec
from tests.helpers import CELL_FILES, REPO, TINY, TINY_FLAGS, run_cli


def _cell_bytes(out: Path, spec: CampaignSpec) -> dict[str, bytes]:
    found = {}
    for cell in spec.cells():
        for name in CELL_FILES:
            found[f"{cell.key}/{name}"] = (out / cell.rel_dir() / name).read_bytes()
    return found


def _doc(out: Path) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((out / "campaign.json").read_text(encoding="utf-8"))
    return doc


def _pod_argv(job: dict[str, Any], index: int, spec_path: Path, out: Path) -> list[str]:
    """A pod's command line as the kubelet builds it, with the volumes mapped to local paths."""
    container = job["spec"]["template"]["spec"]["containers"][0]
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    mapped = {f"{mounts['spec']}/{SPEC_FILE}": str(spec_path), mounts["results"]: str(out)}
    argv = [arg.replace("$(JOB_COMPLETION_INDEX)", str(index)) for arg in container["args"]]
    return [mapped.get(arg, arg) for arg in argv]


def test_cells_run_one_by_one_as_job_pods_collect_to_the_local_campaign(tmp_path: Path) -> None:
    grid = ("--config", "C1,C4", "--seeds", "0-1", "--name", "idx", *TINY_FLAGS)
    # The manifest the cluster would run: 4 cells, and the pods' own command lines.
    emitted = run_cli("campaign", *grid, "--out", "/results", "--jobs", "2", "--emit", "k8s-job")
    assert emitted.returncode == 0, emitted.stderr
    config_map, job = yaml.safe_load_all(emitted.stdout)
    spec_path = tmp_path / "configmap" / SPEC_FILE
    spec_path.parent.mkdir()
    spec_path.write_text(config_map["data"][SPEC_FILE])
    assert job["spec"]["completions"] == 4
    pods = tmp_path / "volume"
    for index in (3, 0, 2):  # one process per index, out of order; cell 1 not yet
        proc = run_cli(*_pod_argv(job, index, spec_path, pods), timeout=300)
        assert proc.returncode == 0, proc.stderr
    assert (pods / SPEC_FILE).read_text() == config_map["data"][SPEC_FILE]
    # Collecting now: three cells done, C1/s1 listed as missing, not dropped.
    partial = run_cli("campaign", "--collect", str(pods))
    assert partial.returncode == 1 and "(3 done, 1 missing, 0 failed)" in partial.stdout, partial.stdout
    doc = _doc(pods)
    assert doc["status"] == "incomplete" and doc["counts"]["missing"] == 1 and doc["mode"] == "collected"
    assert [c["status"] for c in doc["cells"]] == ["done", "missing", "done", "done"]
    assert doc["aggregate"]["C1"]["seeds"] == [0] and doc["aggregate"]["C4"]["seeds"] == [0, 1]
    md = (pods / "campaign.md").read_text()
    assert "## Missing cells (1 of 4)" in md and "- `C1/s1` (cell index 1)" in md
    # The last pod, then a retried pod of a finished index: a no-op.
    for index, word in ((1, "done"), (1, "skipped (done)")):
        proc = run_cli(*_pod_argv(job, index, spec_path, pods), timeout=300)
        assert proc.returncode == 0 and f"cell 1 C1/s1: {word} (" in proc.stdout, proc.stdout + proc.stderr
    collected = run_cli("campaign", "--collect", str(pods))
    assert collected.returncode == 0 and "(4 done, 0 missing, 0 failed)" in collected.stdout
    # The same grid as a normal local campaign.
    local = tmp_path / "local"
    proc = run_cli("campaign", *grid, "--out", str(local), "--jobs", "1", "--quiet", timeout=600)
    assert proc.returncode == 0, proc.stderr
    got, want = _doc(pods), _doc(local)
    assert got["aggregate"] == want["aggregate"] and got["spec"] == want["spec"]
    assert got["statistics"] == want["statistics"]  # IQM, profiles, P(improvement): a function of the cells
    assert (pods / "campaign_records.csv").read_bytes() == (local / "campaign_records.csv").read_bytes()
    strip = ("wall_s", "status")  # collected cells are "done", resumed ones would be "skipped (done)"
    assert [{k: v for k, v in c.items() if k not in strip} for c in got["cells"]] == [
        {k: v for k, v in c.items() if k not in strip} for c in want["cells"]
    ]
    spec = load_spec(local)
    assert _cell_bytes(pods, spec) == _cell_bytes(local, spec)
    assert (pods / SPEC_FILE).read_bytes() == (local / SPEC_FILE).read_bytes()


def test_the_ray_executor_gives_the_local_cells_byte_for_byte(tmp_path: Path) -> None:
    # an optional extra (make install-ray): skipped without it, a failure in CI (CROSSLLM_NO_SKIPS=1)
    pytest.importorskip("ray", reason="Ray is not installed: make install-ray")
    spec = CampaignSpec("ray", ["C4"], [0, 1, 2], overrides=TINY)
    local = run_campaign(spec, tmp_path / "local", jobs=2, progress=False)
    cwd = Path.cwd()
    os.chdir(tmp_path)  # a relative out dir: Ray workers get absolute run dirs
    try:
        ray = run_campaign(spec, Path("ray"), jobs=2, progress=False, executor="ray")
    finally:
        os.chdir(cwd)
    assert local.ok and ray.ok and [c.status for c in ray.cells] == ["done"] * 3
    assert _cell_bytes(tmp_path / "ray", spec) == _cell_bytes(tmp_path / "local", spec)
    got, want = _doc(tmp_path / "ray"), _doc(tmp_path / "local")
    assert (got["executor"], want["executor"]) == ("ray", "local")
    assert got["aggregate"] == want["aggregate"] and got["counts"] == want["counts"]
    assert [c["run_dir"] for c in got["cells"]] == ["C4/s0", "C4/s1", "C4/s2"]
    assert "executor ray" in (tmp_path / "ray" / "campaign.md").read_text()
    resumed = run_campaign(spec, tmp_path / "ray", jobs=2, progress=False, executor="ray")
    assert [c.status for c in resumed.cells] == ["skipped (done)"] * 3


def test_ray_asked_for_but_not_installed_is_a_clear_error(tmp_path: Path) -> None:
    code = "import sys; sys.modules['ray'] = None; from crossllm.cli import main; main()"
    argv = ["campaign", "--config", "C4", "--seeds", "0", *TINY_FLAGS, "--out", str(tmp_path / "o")]
    proc = subprocess.run(
        [sys.executable, "-c", code, *argv, "--executor", "ray"],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "PYTHONPATH": str(REPO)},
    )
    assert proc.returncode == 2, proc.stderr
    assert "--executor ray needs Ray, which is not installed" in proc.stderr
    assert "pip install 'crossllm[ray]'" in proc.stderr
    assert not (tmp_path / "o").exists()  # refused before anything ran or was written


def _kubernetes_validate() -> str:
    tool = shutil.which("kubernetes-validate") or str(Path(sys.executable).with_name("kubernetes-validate"))
    assert Path(tool).is_file(), "kubernetes-validate is not installed (it is in the dev extra)"
    return tool


def test_the_emitted_k8s_job_passes_kubernetes_validate_strict(tmp_path: Path) -> None:
    path = tmp_path / "job.yaml"
    emitted = run_cli("campaign", "--config", "all", "--seeds", "0-4", "--assignments", "2", "--out",
                      "/results", "--jobs", "6", "--emit", "k8s-job", "--emit-out", str(path))  # fmt: skip
    assert emitted.returncode == 0 and "(40 cells)" in emitted.stderr, emitted.stderr
    proc = subprocess.run([_kubernetes_validate(), "--strict", str(path)], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert proc.stdout.count("passed") == 2, proc.stdout  # the ConfigMap and the Job
    job = list(yaml.safe_load_all(path.read_text()))[1]
    assert (job["spec"]["completions"], job["spec"]["parallelism"]) == (40, 6)  # 4 configs x 2 a x 5 seeds
    # and a broken manifest is rejected by the same check (the check can fail)
    bad = path.read_text().replace("completionMode:", "completionMod:")
    path.write_text(bad)
    proc = subprocess.run([_kubernetes_validate(), "--strict", str(path)], capture_output=True, text=True,
                          timeout=120)  # fmt: skip
    assert proc.returncode != 0


def test_campaign_cli_mode_errors(tmp_path: Path) -> None:
    both = run_cli("campaign", "--collect", str(tmp_path), "--cell-index", "0", "--out", str(tmp_path))
    assert both.returncode == 2 and "--cell-index and --collect cannot be combined" in both.stderr
    no_spec = run_cli("campaign", "--collect", str(tmp_path))
    assert no_spec.returncode == 2 and f"{SPEC_FILE} does not exist" in no_spec.stderr
    no_out = run_cli("campaign", "--config", "C4", "--seeds", "0")
    assert no_out.returncode == 2 and "--out is required" in no_out.stderr
    relative = run_cli("campaign", "--config", "C4", "--seeds", "0", "--out", "res", "--emit", "k8s-job")
    assert relative.returncode == 2 and "absolute path" in relative.stderr
    index = run_cli("campaign", "--config", "C4", "--seeds", "0-1", "--out", str(tmp_path / "o"),
                    "--cell-index", "2")  # fmt: skip
    assert index.returncode == 2 and "cell index 2 is out of range" in index.stderr
    write_spec(CampaignSpec("s", ["C4"], [0]), tmp_path / "s")
    spec_and_grid = run_cli("campaign", "--spec", str(tmp_path / "s" / SPEC_FILE), "--seeds", "1", "--set",
                            "ucb_c=1", "--out", str(tmp_path / "o"))  # fmt: skip
    assert spec_and_grid.returncode == 2 and "defines the grid: drop --seeds, --set" in spec_and_grid.stderr
