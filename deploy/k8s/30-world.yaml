# The world: owns poses, ticks and rounds; serves the experiment configuration from the ConfigMap.
apiVersion: batch/v1
kind: Job
metadata:
  name: world
  namespace: crossllm
  labels:
    app.kubernetes.io/name: world
    app.kubernetes.io/part-of: crossllm
spec:
  backoffLimit: 5
  # Like the launcher (crossllm/launch/processes.py RestartPolicy) and compose's on-failure:5: a failed
  # container gets a new pod (restartPolicy Never: the pod failure policy needs it), at most 5
  # times, with the Job controller's backoff (10 s doubling); exit 2 (bad arguments or
  # configuration), 3 (stopped at a round commit by `crossllm stop`: resumable), 4 (out of disk)
  # and 5 (a failure no restart mends: two conflicting authentic boards, no usable checkpoint;
  # services/world/state.py Unrecoverable) end the Job
  # instead; an eviction (drain, preemption) does not count.
  podFailurePolicy:
    rules:
      - action: FailJob
        onExitCodes:
          containerName: world
          operator: In
          values: [2, 3, 4, 5]
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
  template:
    metadata:
      labels:
        app.kubernetes.io/name: world
        app.kubernetes.io/part-of: crossllm
    spec:
      restartPolicy: Never
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: world
          image: crossllm:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "world"]
          envFrom:
            - configMapRef:
                name: crossllm-env
          env:
            - name: CROSSLLM_RUN_KEY_FILE
              value: /run-key/run.key
            - name: CROSSLLM_CONFIG_FILE
              value: /config/experiment.toml
            - name: CROSSLLM_JOIN_TIMEOUT
              value: "300"
          # No probes: a run-to-completion process with no port; the world notices a robot that
          # is gone (liveliness tokens) and a failed container is replaced (podFailurePolicy).
          resources:
            requests:
              cpu: 250m
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 1Gi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: run-key  # CROSSLLM_RUN_KEY_FILE (crossllm-env): the run key it signs with
              mountPath: /run-key
              readOnly: true
            - name: tmp
              mountPath: /tmp
            - name: experiment
              mountPath: /config
              readOnly: true
      volumes:
        - name: run-key
          secret:
            secretName: crossllm-run-key  # kubectl create secret (docs/deployment.md)
            defaultMode: 0400
        - name: tmp
          emptyDir: {}
        - name: experiment
          configMap:
            name: crossllm-experiment
