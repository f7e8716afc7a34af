# crossllm on Kubernetes: one experiment run in its own namespace.
#
#   docker build -t crossllm:latest .            # then push it, or `kind load docker-image crossllm:latest`
#   kubectl apply -f deploy/k8s/
#   kubectl -n crossllm wait --for=condition=complete job/metrics --timeout=2h
#
# The router and the stub LLM are Deployments (long-running). world, board, metrics and the robots
# are Jobs: each exits 0 when the experiment is over, and a Deployment or StatefulSet would restart
# it and run the experiment again. A container that fails is restarted in place (OnFailure).
# For a new run: change CROSSLLM_RUN_ID in 10-config.yaml, delete the Jobs, apply again.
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
