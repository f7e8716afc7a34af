"""Campaigns past one machine (issue #12 item 4): cells by index, the Ray executor, the Kubernetes
Indexed Job and `--collect`. Each executor must give the same cells byte for byte as the local pool,
and a report collected from cells run one by one must equal a normal campaign's."""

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

from crossllm.campaign import (
    SPEC_FILE,
    CampaignSpec,
    collect_campaign,
    load_spec,
    run_campaign,
    run_cell_index,
    spec_document,
    write_spec,
)
from crossllm.campaign.k8s import job_name, k8s_job_documents, k8s_job_yaml
from tests.helpers import REPO, run_cli

TINY = (("rounds", 3), ("max_ticks", 200))
TINY_FLAGS = ("--rounds", "3", "--max-ticks", "200", "--in-process")
CELL_FILES = ("records.csv", "ticks.csv", "llm_calls.jsonl", "llm_transcripts.jsonl", "summary.json")
"""Every export but config.json, whose provenance block names the code commit and package versions."""


def _cell_bytes(out: Path, spec: CampaignSpec) -> dict[str, bytes]:
    found = {}
    for cell in spec.cells():
        for name in CELL_FILES:
            found[f"{cell.key}/{name}"] = (out / cell.rel_dir() / name).read_bytes()
    return found


def _doc(out: Path) -> dict[str, Any]:
    doc: dict[str, Any] = json.loads((out / "campaign.json").read_text(encoding="utf-8"))
    return doc


# ------------------------------------------------------------------------------------ the spec file


def test_the_spec_round_trips_through_campaign_spec_json(tmp_path: Path) -> None:
    spec = CampaignSpec(
        "rt",
        ["C4", "C2"],
        [3, 0],
        variants={"c2.8": [("ucb_c", 2.8)], "g": [("goal", [3, 4])]},
        include_baseline=True,
        overrides=[("rounds", 2)],
        file_values={"max_ticks": 150},
        assignments=2,
    )
    path = write_spec(spec, tmp_path)
    assert path == tmp_path / SPEC_FILE and path.read_bytes() == spec_document(spec)
    back = load_spec(tmp_path)
    assert back.to_dict() == spec.to_dict()
    assert back.cells() == spec.cells() and len(spec.cells()) == 2 * 3 * 2 * 2  # configs x (base+2) x a x s
    assert [back.resolve(c) for c in back.cells()] == [spec.resolve(c) for c in spec.cells()]
    doc = json.loads(path.read_text())
    assert doc["cells"][0] == {"index": 0, "key": "C4-a012/s3"} and doc["cells"][-1]["index"] == 23


@pytest.mark.parametrize(
    ("body", "message"),
    [
        ("not json", "not a readable campaign spec"),
        ('{"format": 1}', "not a campaign spec"),
        ('{"format": 1, "spec": {"name": "x", "configs": ["C4"], "seeds": ["a"]}}', "'seeds' must be"),
        ('{"format": 1, "spec": {"name": "x", "configs": ["C4"], "seeds": [0], "speed": 2}}', "['speed']"),
        ('{"format": 1, "spec": {"name": "x", "configs": ["C9"], "seeds": [0]}}', "unknown configuration"),
        ('{"format": 1, "spec": {"name": "x", "configs": ["C4"], "seeds": [0], "overrides": [1]}}',
         "'overrides' must be a list of [KEY, VALUE] pairs"),
    ],
)  # fmt: skip
def test_a_bad_spec_file_says_what_is_wrong(tmp_path: Path, body: str, message: str) -> None:
    (tmp_path / SPEC_FILE).write_text(body)
    with pytest.raises(ValueError) as err:
        load_spec(tmp_path)
    assert message in str(err.value) and str(tmp_path / SPEC_FILE) in str(err.value)


def test_collect_without_a_spec_is_a_clear_error(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match=f"{SPEC_FILE} does not exist"):
        collect_campaign(tmp_path)


def test_a_cell_index_out_of_range_is_refused_before_anything_is_written(tmp_path: Path) -> None:
    spec = CampaignSpec("r", ["C4"], [0, 1], overrides=TINY)
    for index in (2, -1):
        with pytest.raises(ValueError, match=r"cell index -?\d is out of range: campaign 'r' has 2 cells"):
            run_cell_index(spec, tmp_path / "out", index)
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------------------- cells by index


@pytest.mark.slow  # runs one tiny experiment in this process
def test_a_cell_by_index_is_idempotent(tmp_path: Path) -> None:
    spec = CampaignSpec("idem", ["C1", "C4"], [0, 5], overrides=TINY)
    first = run_cell_index(spec, tmp_path, 3)  # C4/s5
    assert (first.cell.key, first.status, first.run_id) == ("C4/s5", "done", "idem-C4-s5")
    assert first.run_dir == tmp_path / "C4" / "s5"
    cfg = json.loads((first.run_dir / "config.json").read_text())
    assert (cfg["config"], cfg["seed"], cfg["rounds"]) == ("C4", 5, 3)
    stamps = {p.name: p.stat().st_mtime_ns for p in first.run_dir.iterdir()}
    again = run_cell_index(spec, tmp_path, 3)
    assert again.status == "skipped (done)" and again.outcome.summary == first.outcome.summary
    assert {p.name: p.stat().st_mtime_ns for p in first.run_dir.iterdir()} == stamps  # nothing rewritten
    assert sorted(p.name for p in tmp_path.iterdir()) == ["C4", SPEC_FILE]  # only that cell ran


def _pod_argv(job: dict[str, Any], index: int, spec_path: Path, out: Path) -> list[str]:
    """A pod's command line as the kubelet builds it, with the volumes mapped to local paths."""
    container = job["spec"]["template"]["spec"]["containers"][0]
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    mapped = {f"{mounts['spec']}/{SPEC_FILE}": str(spec_path), mounts["results"]: str(out)}
    argv = [arg.replace("$(JOB_COMPLETION_INDEX)", str(index)) for arg in container["args"]]
    return [mapped.get(arg, arg) for arg in argv]


@pytest.mark.slow  # several CLI processes, each running a tiny experiment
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
    strip = ("wall_s", "status")  # collected cells are "done", resumed ones would be "skipped (done)"
    assert [{k: v for k, v in c.items() if k not in strip} for c in got["cells"]] == [
        {k: v for k, v in c.items() if k not in strip} for c in want["cells"]
    ]
    spec = load_spec(local)
    assert _cell_bytes(pods, spec) == _cell_bytes(local, spec)
    assert (pods / SPEC_FILE).read_bytes() == (local / SPEC_FILE).read_bytes()


# ------------------------------------------------------------------------------------------- Ray


@pytest.mark.slow  # starts a local Ray instance (~10-20 s on 2 cores)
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


@pytest.mark.slow  # a CLI process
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


# ------------------------------------------------------------------------------------ Kubernetes


def test_the_k8s_job_has_one_index_per_cell_and_results_on_the_volume() -> None:
    spec = CampaignSpec("Grid_1", ["C1", "C4"], [0, 1, 2], variants={"c2.8": [("ucb_c", 2.8)]},
                        include_baseline=True, overrides=TINY)  # fmt: skip
    assert len(spec.cells()) == 12
    text = k8s_job_yaml(spec, "/results/grid", parallelism=5, pvc="shared-rwx", backoff_per_index=4)
    docs = list(yaml.safe_load_all(text))
    assert docs == k8s_job_documents(spec, "/results/grid", parallelism=5, pvc="shared-rwx",
                                     backoff_per_index=4)  # fmt: skip
    config_map, job = docs
    assert config_map["kind"] == "ConfigMap" and config_map["data"][SPEC_FILE] == spec_document(spec).decode()
    assert job["metadata"]["name"] == job_name(spec) == "crossllm-campaign-grid-1"
    js = job["spec"]
    assert (js["completionMode"], js["completions"], js["parallelism"]) == ("Indexed", 12, 5)
    assert js["backoffLimitPerIndex"] == 4 and "maxFailedIndexes" not in js
    rules = js["podFailurePolicy"]["rules"]
    assert rules[0] == {"action": "FailIndex", "onExitCodes": {"containerName": "cell", "operator": "In",
                                                               "values": [2]}}  # fmt: skip
    pod = js["template"]["spec"]
    (container,) = pod["containers"]
    assert container["image"] == "crossllm:latest" and pod["restartPolicy"] == "Never"
    want = ["campaign", "--spec", f"/spec/{SPEC_FILE}", "--out", "/results/grid"]
    assert container["args"] == [*want, "--cell-index", "$(JOB_COMPLETION_INDEX)", "--quiet", "--in-process"]
    mounts = {m["name"]: m["mountPath"] for m in container["volumeMounts"]}
    volumes = {v["name"]: v for v in pod["volumes"]}
    assert mounts["results"] == "/results/grid" and volumes["results"]["persistentVolumeClaim"] == {
        "claimName": "shared-rwx"
    }
    assert volumes["spec"]["configMap"]["name"] == config_map["metadata"]["name"]
    # parallelism never above the cells; distributed cells get their own router in the pod
    small = k8s_job_documents(CampaignSpec("s", ["C4"], [0]), "/r", parallelism=8, in_process=False)[1]
    assert small["spec"]["parallelism"] == 1 and small["spec"]["completions"] == 1
    args = small["spec"]["template"]["spec"]["containers"][0]["args"]
    assert args[-2:] == ["--endpoint", "tcp/127.0.0.1:0"]


@pytest.mark.parametrize(
    ("options", "message"),
    [
        ({"out_dir": "results"}, "an absolute path such as /results"),
        ({"out_dir": "/spec"}, "/spec and /tmp are taken"),
        ({"namespace": "Bad_NS"}, "namespace 'Bad_NS' is not a valid Kubernetes name"),
        ({"pvc": "UPPER"}, "PVC name 'UPPER'"),
        ({"image": "a b"}, "image 'a b'"),
    ],
)
def test_bad_k8s_job_options_say_what_is_wrong(options: dict[str, Any], message: str) -> None:
    kwargs: dict[str, Any] = {"out_dir": "/results", "parallelism": 2, **options}
    with pytest.raises(ValueError, match=None) as err:
        k8s_job_documents(CampaignSpec("x", ["C4"], [0]), **kwargs)
    assert message in str(err.value)


def _kubernetes_validate() -> str:
    tool = shutil.which("kubernetes-validate") or str(Path(sys.executable).with_name("kubernetes-validate"))
    assert Path(tool).is_file(), "kubernetes-validate is not installed (it is in the dev extra)"
    return tool


@pytest.mark.slow  # CLI processes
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


@pytest.mark.slow  # CLI processes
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


def test_distributed_cells_on_a_ray_cluster_are_refused_before_anything_runs(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Every cell would get the driver's loopback router, which other nodes cannot reach."""
    pytest.importorskip("ray", reason="Ray is not installed: make install-ray")
    from crossllm.campaign import ExecutorUnavailable

    monkeypatch.setenv("RAY_ADDRESS", "ray://head.invalid:10001")
    spec = CampaignSpec("cluster", ["C4"], [0], overrides=TINY)
    with pytest.raises(ExecutorUnavailable, match=r"Ray cluster \(RAY_ADDRESS\).*--in-process"):
        run_campaign(spec, tmp_path / "c", jobs=1, progress=False, executor="ray", distributed=True)
    assert not (tmp_path / "c").exists()  # nothing written, nothing started


def test_the_spec_file_is_written_whole_by_concurrent_writers(tmp_path: Path) -> None:
    """Pods on a shared volume all run as pid 1: each write must use its own scratch file."""
    spec = CampaignSpec("w", ["C4"], [0, 1], overrides=TINY)
    import threading

    threads = [threading.Thread(target=write_spec, args=(spec, tmp_path)) for _ in range(8)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(30)
    assert (tmp_path / SPEC_FILE).read_bytes() == spec_document(spec)
    assert [p.name for p in tmp_path.iterdir()] == [SPEC_FILE]  # no scratch file left
