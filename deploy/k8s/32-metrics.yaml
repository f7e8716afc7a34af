# Metrics: stores every row and writes the run directory to /data/results/<run id>/ on the PVC.
apiVersion: batch/v1
kind: Job
metadata:
  name: metrics
  namespace: crossllm
  labels:
    app.kubernetes.io/name: metrics
    app.kubernetes.io/part-of: crossllm
spec:
  backoffLimit: 5
  template:
    metadata:
      labels:
        app.kubernetes.io/name: metrics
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
        - name: metrics
          image: crossllm:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "metrics"]
          envFrom:
            - configMapRef:
                name: crossllm-env
          env:
            - name: CROSSLLM_OUT_DIR
              value: /data/results/$(CROSSLLM_RUN_ID)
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
            - name: data
              mountPath: /data/results
              subPath: results
      volumes:
        - name: tmp
          emptyDir: {}
        - name: data
          persistentVolumeClaim:
            claimName: crossllm-data
