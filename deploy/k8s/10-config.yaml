# What every crossllm service reads from its environment (envFrom).
# The plain profile's workloads (30-40) also mount the Secret crossllm-run-key at /run-key (the run
# key they sign with, CROSSLLM_RUN_KEY_FILE, services/bus/signing.py). It is not in these manifests:
# a key is never committed. Create it once per run, before applying them:
#   kubectl -n crossllm create secret generic crossllm-run-key --from-file=run.key=<(head -c 32 /dev/urandom)
apiVersion: v1
kind: ConfigMap
metadata:
  name: crossllm-env
  namespace: crossllm
  labels:
    app.kubernetes.io/part-of: crossllm
data:
  CROSSLLM_RUN_ID: paper
  ZENOH_CONNECT: tcp/zenoh:7447
  CROSSLLM_LOG_LEVEL: INFO
---
# The experiment configuration the world serves to every other service (mounted at /config).
# Keys as in `crossllm config`; the robots Job's `completions` and `parallelism` (40-robots.yaml)
# must equal the number of [[roster]] slots.
apiVersion: v1
kind: ConfigMap
metadata:
  name: crossllm-experiment
  namespace: crossllm
  labels:
    app.kubernetes.io/part-of: crossllm
data:
  experiment.toml: |
    preset = "C4"
    seed = 0
    rounds = 30
    max_ticks = 1000

    # The paper's three robots, written out so that adding a slot is one more table.
    [[roster]]
    robot_id = "r1"
    start = [49.0, 40.0]
    model = "Llama-3.3-70B-Instruct"

    [[roster]]
    robot_id = "r2"
    start = [-29.0, 40.0]
    model = "Phi-4"

    [[roster]]
    robot_id = "r3"
    start = [-29.0, -50.0]
    model = "Llama-3.1-70B-Instruct"
---
# Results (metrics writes /data/results/<run id>/) and robot checkpoints (/data/checkpoints), on
# two sub-paths of one claim. ReadWriteOnce: on a multi-node cluster either give it a
# ReadWriteMany storage class or keep the metrics and robot pods on one node.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: crossllm-data
  namespace: crossllm
  labels:
    app.kubernetes.io/part-of: crossllm
spec:
  accessModes: ["ReadWriteOnce"]
  resources:
    requests:
      storage: 2Gi
