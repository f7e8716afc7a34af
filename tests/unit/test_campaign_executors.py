"""Campaigns past one machine (issue #12 item 4): cells by index, the Ray executor, the Kubernetes
Indexed Job and `--collect`. Each executor must give the same cells byte for byte as the local pool,
and a report collected from cells run one by one must equal a normal campaign's."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest
import yaml

from crossllm.campaign import CampaignSpec, collect_campaign, load_spec, run_campaign, run_cell_index
from crossllm.campaign.k8s import job_name, k8s_job_documents, k8s_job_yaml
from crossllm.campaign.spec import SPEC_FILE, spec_document, write_spec
from tests.helpers import TINY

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


# ------------------------------------------------------------------------------------------- Ray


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
