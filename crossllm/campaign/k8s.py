"""`crossllm campaign ... --emit k8s-job`: a campaign as a Kubernetes Indexed Job, one index per cell.

The emitted manifest holds two documents: a ConfigMap with the campaign's `campaign.spec.json`
(the spec, so a pod needs neither the command line's flags nor its config file) and an Indexed Job
with `completions` = the number of cells. Pod `i` runs

    crossllm campaign --spec /spec/campaign.spec.json --out OUT --cell-index $(JOB_COMPLETION_INDEX)

i.e. exactly cell `spec.cells()[i]`, idempotently (a complete cell is a no-op), into OUT on a
PersistentVolumeClaim mounted there. `crossllm campaign --collect OUT` then builds the report
from the volume. A cell is retried at most `backoff_per_index` times (backoffLimitPerIndex); exit
2 (a bad spec or index: retrying cannot help) fails that index at once (podFailurePolicy
FailIndex), an eviction does not count, and the other indices run on (no maxFailedIndexes).
The pods meet the `restricted` Pod Security Standard, as the deployment in deploy/k8s/ does.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping, Sequence
from pathlib import PurePosixPath
from typing import Any

from crossllm.campaign.spec import SPEC_FILE, CampaignSpec, spec_document

DEFAULT_IMAGE = "crossllm:latest"
"""The image deploy/k8s/ uses (`docker build -t crossllm:latest .`)."""
DEFAULT_NAMESPACE = "crossllm"
DEFAULT_PVC = "crossllm-results"
DEFAULT_BACKOFF_PER_INDEX = 2
SPEC_MOUNT = "/spec"
CONTAINER = "cell"
DNS_LABEL = re.compile(r"^[a-z0-9]([-a-z0-9]*[a-z0-9])?$")
MAX_JOB_NAME = 50
"""An Indexed Job's pods get the hostname `<job>-<index>`: keep the job name well below 63."""


def job_name(spec: CampaignSpec) -> str:
    """`crossllm-campaign-<name>`, lowercased, with `_` and `.` as `-` (a DNS-1123 label)."""
    slug = re.sub(r"[^a-z0-9-]+", "-", spec.name.lower()).strip("-") or "campaign"
    return f"crossllm-campaign-{slug}"[:MAX_JOB_NAME].rstrip("-")


def _check(what: str, value: str, pattern: re.Pattern[str] = DNS_LABEL, limit: int = 63) -> None:
    if not pattern.match(value) or len(value) > limit:
        raise ValueError(
            f"{what} {value!r} is not a valid Kubernetes name: lowercase letters, digits and '-', "
            f"starting and ending with a letter or digit, at most {limit} characters"
        )


def k8s_job_documents(
    spec: CampaignSpec,
    out_dir: str,
    *,
    parallelism: int,
    pvc: str = DEFAULT_PVC,
    image: str = DEFAULT_IMAGE,
    namespace: str = DEFAULT_NAMESPACE,
    in_process: bool = True,
    backoff_per_index: int = DEFAULT_BACKOFF_PER_INDEX,
) -> list[dict[str, Any]]:
    """The ConfigMap and the Indexed Job for `spec`. `out_dir` is the out dir as the pods see it
    (an absolute path: the PVC is mounted there). ValueError for a bad name, path or count."""
    spec.validate()
    cells = len(spec.cells())
    mount = PurePosixPath(out_dir)
    if not mount.is_absolute() or ".." in mount.parts or str(mount) == "/":
        raise ValueError(
            f"--out {out_dir!r}: with --emit k8s-job it is the out dir inside the pods, where the PVC is "
            "mounted: an absolute path such as /results"
        )
    if str(mount) == SPEC_MOUNT or str(mount).startswith(SPEC_MOUNT + "/") or str(mount) == "/tmp":
        raise ValueError(f"--out {out_dir!r}: {SPEC_MOUNT} and /tmp are taken in the pod; use e.g. /results")
    if parallelism < 1:
        raise ValueError(f"parallelism must be >= 1, got {parallelism}")
    if backoff_per_index < 0:
        raise ValueError(f"backoff per index must be >= 0, got {backoff_per_index}")
    if not image.strip() or any(ch.isspace() for ch in image):
        raise ValueError(f"image {image!r}: expected a container image reference such as crossllm:latest")
    _check("namespace", namespace)
    _check("PVC name", pvc, re.compile(r"^[a-z0-9]([-a-z0-9.]*[a-z0-9])?$"), 253)
    name = job_name(spec)
    labels = {
        "app.kubernetes.io/name": "crossllm-campaign",
        "app.kubernetes.io/part-of": "crossllm",
        "app.kubernetes.io/instance": name,
    }
    args = ["campaign", "--spec", f"{SPEC_MOUNT}/{SPEC_FILE}", "--out", str(mount)]
    args += ["--cell-index", "$(JOB_COMPLETION_INDEX)", "--quiet"]
    # A distributed cell starts its own router in the pod on a free loopback port.
    args += ["--in-process"] if in_process else ["--endpoint", "tcp/127.0.0.1:0"]
    config_map = {
        "apiVersion": "v1",
        "kind": "ConfigMap",
        "metadata": {"name": f"{name}-spec", "namespace": namespace, "labels": labels},
        "data": {SPEC_FILE: spec_document(spec).decode("utf-8")},
    }
    threads = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
    thread_env = [{"name": key, "value": "1"} for key in threads]
    container = {
        "name": CONTAINER,
        "image": image,
        "imagePullPolicy": "IfNotPresent",
        "args": args,
        "env": [*thread_env, {"name": "MPLCONFIGDIR", "value": "/tmp/matplotlib"}],
        "resources": {
            "requests": {"cpu": "1" if in_process else "2", "memory": "512Mi" if in_process else "2Gi"},
            "limits": {"cpu": "1" if in_process else "4", "memory": "2Gi" if in_process else "6Gi"},
        },
        "securityContext": {
            "allowPrivilegeEscalation": False,
            "readOnlyRootFilesystem": True,
            "capabilities": {"drop": ["ALL"]},
        },
        "volumeMounts": [
            {"name": "tmp", "mountPath": "/tmp"},
            {"name": "results", "mountPath": str(mount)},
            {"name": "spec", "mountPath": SPEC_MOUNT, "readOnly": True},
        ],
    }
    job = {
        "apiVersion": "batch/v1",
        "kind": "Job",
        "metadata": {"name": name, "namespace": namespace, "labels": labels},
        "spec": {
            "completionMode": "Indexed",
            "completions": cells,
            "parallelism": min(parallelism, cells),
            "backoffLimitPerIndex": backoff_per_index,
            "podFailurePolicy": {
                "rules": [
                    {
                        "action": "FailIndex",
                        "onExitCodes": {"containerName": CONTAINER, "operator": "In", "values": [2]},
                    },
                    {"action": "Ignore", "onPodConditions": [{"type": "DisruptionTarget"}]},
                ]
            },
            "template": {
                "metadata": {"labels": labels},
                "spec": {
                    "restartPolicy": "Never",
                    "automountServiceAccountToken": False,
                    "securityContext": {
                        "runAsNonRoot": True,
                        "runAsUser": 10001,
                        "runAsGroup": 10001,
                        "fsGroup": 10001,
                        "seccompProfile": {"type": "RuntimeDefault"},
                    },
                    "containers": [container],
                    "volumes": [
                        {"name": "tmp", "emptyDir": {}},
                        {"name": "results", "persistentVolumeClaim": {"claimName": pvc}},
                        {"name": "spec", "configMap": {"name": f"{name}-spec"}},
                    ],
                },
            },
        },
    }
    return [config_map, job]


# ------------------------------------------------------------------------------------------ YAML
#
# A small emitter (no PyYAML at run time): block mappings and sequences; strings double-quoted as
# JSON (a JSON string is a YAML double-quoted scalar), multi-line strings as literal blocks.


def _scalar(value: Any) -> str:
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return json.dumps(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    raise TypeError(f"cannot write {type(value).__name__} as YAML")


def _emit(value: Any, indent: int, lines: list[str]) -> None:
    pad = " " * indent
    if isinstance(value, Mapping):
        for key, item in value.items():
            head = f"{pad}{_scalar(str(key)) if not re.match(r'^[A-Za-z0-9_./-]+$', key) else key}:"
            _item(head, item, indent, lines)
    else:
        for item in value:
            _item(f"{pad}-", item, indent, lines, in_list=True)


def _item(head: str, item: Any, indent: int, lines: list[str], in_list: bool = False) -> None:
    if isinstance(item, Mapping | list | tuple) and not item:
        lines.append(f"{head} {'{}' if isinstance(item, Mapping) else '[]'}")
    elif isinstance(item, Mapping | list | tuple):
        if in_list and isinstance(item, Mapping):  # "- key: value" then the rest aligned under key
            sub: list[str] = []
            _emit(item, indent + 2, sub)
            lines.append(f"{head} {sub[0].lstrip()}")
            lines.extend(sub[1:])
        else:
            lines.append(head)
            _emit(item, indent + 2, lines)
    elif isinstance(item, str) and "\n" in item.rstrip("\n") and item.endswith("\n") and "\t" not in item:
        lines.append(f"{head} |")
        lines.extend(f"{' ' * (indent + 2)}{line}" if line else "" for line in item[:-1].split("\n"))
    else:
        lines.append(f"{head} {_scalar(item)}")


def to_yaml(documents: Sequence[Mapping[str, Any]], header: str = "") -> str:
    """YAML documents separated by `---`, after `header` as comment lines."""
    out = [f"# {line}".rstrip() for line in header.splitlines()]
    for doc in documents:
        out.append("---")
        _emit(doc, 0, out)
    return "\n".join(out) + "\n"


def k8s_job_yaml(spec: CampaignSpec, out_dir: str, **options: Any) -> str:
    """The manifest as YAML, with a header saying how to apply, watch and collect it."""
    docs = k8s_job_documents(spec, out_dir, **options)
    job = docs[1]
    name, ns = job["metadata"]["name"], job["metadata"]["namespace"]
    claim = job["spec"]["template"]["spec"]["volumes"][1]["persistentVolumeClaim"]["claimName"]
    header = f"""Campaign {spec.name!r} as a Kubernetes Indexed Job: {job["spec"]["completions"]} cells, \
{job["spec"]["parallelism"]} at a time.
Written by `crossllm campaign ... --emit k8s-job`. Pod i runs cell i of the spec in the ConfigMap
(`crossllm campaign --spec ... --cell-index $(JOB_COMPLETION_INDEX)`: idempotent) into {out_dir}
on the PVC {claim!r}: create it first, in namespace {ns!r} (deploy/k8s/00-namespace.yaml creates
the namespace), ReadWriteMany when the pods may land on different nodes. Then:
  kubectl apply -f THIS_FILE
  kubectl -n {ns} wait --for=condition=complete job/{name} --timeout=24h
  # copy the volume's contents out (or mount it), then:
  crossllm campaign --collect DIR        # campaign.md/json/png; missing cells are listed
A failed cell is retried (backoffLimitPerIndex); rerunning the Job skips complete cells."""
    return to_yaml(docs, header)
