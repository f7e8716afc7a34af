# crossllm on Kubernetes: one experiment run in its own namespace.
#
#   docker build -t crossllm:latest .            # then push it, or `kind load docker-image crossllm:latest`
#   kubectl apply -f deploy/k8s/
#   kubectl -n crossllm wait --for=condition=complete job/metrics --timeout=2h
#
# The router and the stub LLM are Deployments (long-running). world, board, metrics and the robots
# are Jobs: each exits 0 when the experiment is over, and a Deployment or StatefulSet would restart
# it and run the experiment again. A pod that fails is replaced, at most 5 times per service, as
# the launcher and compose restart theirs; the replacement recovers from the run's committed rounds
# (metrics' store and the robots' checkpoints live on the crossllm-data PVC). Exit 2 (bad
# configuration) and 3 (stopped at a round commit) end the Jobs (podFailurePolicy) instead.
# For a new run: change CROSSLLM_RUN_ID in 10-config.yaml, delete the Jobs, apply again.
# To stop a run cleanly at the next round commit and resume it later:
#   kubectl -n crossllm port-forward svc/zenoh 7447:7447 &
#   crossllm stop --run-id paper --connect tcp/127.0.0.1:7447
#   kubectl -n crossllm delete job world board metrics robot && kubectl apply -f deploy/k8s/   # resume
#
# The namespace enforces the `restricted` Pod Security Standard: every pod here runs as non-root,
# without privilege escalation, with all capabilities dropped and the runtime's seccomp profile.
apiVersion: v1
kind: Namespace
metadata:
  name: crossllm
  labels:
    app.kubernetes.io/part-of: crossllm
    pod-security.kubernetes.io/enforce: restricted
    pod-security.kubernetes.io/enforce-version: latest
