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
  backoffLimit: 10
  template:
    metadata:
      labels:
        app.kubernetes.io/name: robot
        app.kubernetes.io/part-of: crossllm
    spec:
      restartPolicy: OnFailure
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
            - name: CHECKPOINT_DIR
              value: /data/checkpoints
            - name: LLM_STUB_URL
              value: http://llm-stub:8000/v1
          # No probes: a run-to-completion process with no port; the world notices a robot that
          # is gone (liveliness tokens) and a failed container is restarted in place.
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
            - name: tmp
              mountPath: /tmp
            - name: data
              mountPath: /data/checkpoints
              subPath: checkpoints
      volumes:
        - name: tmp
          emptyDir: {}
        - name: data
          persistentVolumeClaim:
            claimName: crossllm-data
