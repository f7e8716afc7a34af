# The shared board: collects round summaries, publishes B^k, answers history queries.
apiVersion: batch/v1
kind: Job
metadata:
  name: board
  namespace: crossllm
  labels:
    app.kubernetes.io/name: board
    app.kubernetes.io/part-of: crossllm
spec:
  backoffLimit: 5
  template:
    metadata:
      labels:
        app.kubernetes.io/name: board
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
        - name: board
          image: crossllm:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "board"]
          envFrom:
            - configMapRef:
                name: crossllm-env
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
      volumes:
        - name: tmp
          emptyDir: {}
