# The robots: N pods, each claiming a free roster slot from the world (no ROBOT_SLOT), like
# `docker compose --profile scale up --scale robot=N`. completions = parallelism = N = the number
# of [[roster]] slots in 10-config.yaml. To pin slots to pod indices instead, add to env:
#   - name: ROBOT_SLOT
#     valueFrom: {fieldRef: {fieldPath: "metadata.annotations['batch.kubernetes.io/job-completion-index']"}}
apiVersion: batch/v1
kind: Job
metadata:
  name: robot
  namespace: crossllm
  labels:
    app.kubernetes.io/name: robot
    app.kubernetes.io/part-of: crossllm
spec:
  completionMode: Indexed
  completions: 3
  parallelism: 3
  # Like the launcher: each robot (index) is replaced at most 5 times when it fails
  # (backoffLimitPerIndex), and the run fails when one robot used them up (maxFailedIndexes 0);
  # a replacement claims the freed slot and restores its checkpoint from the PVC. Exit 2 (bad
  # configuration) and 3 (stopped at a round commit: resumable) end the Job; evictions do not count.
  backoffLimitPerIndex: 5
  maxFailedIndexes: 0
  podFailurePolicy:
    rules:
      - action: FailJob
        onExitCodes:
          containerName: robot
          operator: In
          values: [2, 3, 4]
      - action: Ignore
        onPodConditions:
          - type: DisruptionTarget
  template:
    metadata:
      labels:
        app.kubernetes.io/name: robot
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
        - name: robot
          image: crossllm:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "robot"]
          envFrom:
            - configMapRef:
                name: crossllm-env
          env:
            - name: CROSSLLM_RUN_KEY_FILE
              value: /run-key/run.key
            - name: CHECKPOINT_DIR
              value: /data/checkpoints
            - name: LLM_STUB_URL
              value: http://llm-stub:8000/v1
          # No probes: a run-to-completion process with no port; the world notices a robot that
          # is gone (liveliness tokens) and a failed robot is replaced (podFailurePolicy).
          resources:
            requests:
              cpu: 500m
              memory: 512Mi
            limits:
              cpu: "2"
              memory: 2Gi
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
            - name: data
              mountPath: /data/checkpoints
              subPath: checkpoints
      volumes:
        - name: run-key
          secret:
            secretName: crossllm-run-key  # kubectl create secret (docs/deployment.md)
            defaultMode: 0400
        - name: tmp
          emptyDir: {}
        - name: data
          persistentVolumeClaim:
            claimName: crossllm-data
