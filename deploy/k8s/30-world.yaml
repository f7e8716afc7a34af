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
  template:
    metadata:
      labels:
        app.kubernetes.io/name: world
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
        - name: world
          image: crossllm:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "world"]
          envFrom:
            - configMapRef:
                name: crossllm-env
          env:
            - name: CROSSLLM_CONFIG_FILE
              value: /config/experiment.toml
            - name: CROSSLLM_JOIN_TIMEOUT
              value: "300"
          # No probes: a run-to-completion process with no port; the world notices a robot that
          # is gone (liveliness tokens) and a failed container is restarted in place.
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
            - name: tmp
              mountPath: /tmp
            - name: experiment
              mountPath: /config
              readOnly: true
      volumes:
        - name: tmp
          emptyDir: {}
        - name: experiment
          configMap:
            name: crossllm-experiment
