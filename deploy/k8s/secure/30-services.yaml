# The secure profile's world, board and metrics: the plain Jobs of deploy/k8s/30-32 (same names: apply
# one profile or the other), each its own identity of the profile (CROSSLLM_IDENTITY) with its
# certificate, key and password from its Secret crossllm-secure-<identity> mounted at /secure.
apiVersion: batch/v1
kind: Job
metadata:
  name: world
  namespace: crossllm
  labels:
    app.kubernetes.io/name: world
    app.kubernetes.io/part-of: crossllm
    crossllm/profile: secure
spec:
  backoffLimit: 5
  podFailurePolicy:
    rules:
    - action: FailJob
      onExitCodes:
        containerName: world
        operator: In
        values:
        - 2
        - 3
    - action: Ignore
      onPodConditions:
      - type: DisruptionTarget
  template:
    metadata:
      labels:
        app.kubernetes.io/name: world
        app.kubernetes.io/part-of: crossllm
        crossllm/profile: secure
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
        args:
        - serve
        - world
        envFrom:
        - configMapRef:
            name: crossllm-env
        env:
        - name: ZENOH_CONNECT
          value: tls/router:7447
        - name: CROSSLLM_SECURE_DIR
          value: /secure
        - name: CROSSLLM_IDENTITY
          value: world
        - name: CROSSLLM_CONFIG_FILE
          value: /config/experiment.toml
        - name: CROSSLLM_JOIN_TIMEOUT
          value: '300'
        resources:
          requests:
            cpu: 250m
            memory: 256Mi
          limits:
            cpu: '1'
            memory: 1Gi
        securityContext:
          allowPrivilegeEscalation: false
          readOnlyRootFilesystem: true
          capabilities:
            drop:
            - ALL
        volumeMounts:
        - name: tmp
          mountPath: /tmp
        - name: identity
          mountPath: /secure
          readOnly: true
        - name: experiment
          mountPath: /config
          readOnly: true
      volumes:
      - name: tmp
        emptyDir: {}
      - name: identity
        secret:
          secretName: crossllm-secure-world
          defaultMode: 288
      - name: experiment
        configMap:
          name: crossllm-experiment
---
apiVersion: batch/v1
kind: Job
metadata:
  name: board
  namespace: crossllm
  labels:
    app.kubernetes.io/name: board
    app.kubernetes.io/part-of: crossllm
    crossllm/profile: secure
spec:
  backoffLimit: 5
  podFailurePolicy:
    rules:
    - action: FailJob
      onExitCodes:
        containerName: board
        operator: In
        values:
        - 2
        - 3
    - action: Ignore
      onPodConditions:
      - type: DisruptionTarget
  template:
    metadata:
      labels:
        app.kubernetes.io/name: board
        app.kubernetes.io/part-of: crossllm
        crossllm/profile: secure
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
      - name: board
        image: crossllm:latest
        imagePullPolicy: IfNotPresent
        args:
        - serve
        - board
        envFrom:
        - configMapRef:
            name: crossllm-env
        env:
        - name: ZENOH_CONNECT
          value: tls/router:7447
        - name: CROSSLLM_SECURE_DIR
          value: /secure
        - name: CROSSLLM_IDENTITY
          value: board
        resources:
          requests:
            cpu: 250m
            memory: 256Mi
          limits:
            cpu: '1'
            memory: 1Gi
        securityContext:
          allowPrivilegeEscalation: false
          readOnlyRootFilesystem: true
          capabilities:
            drop:
            - ALL
        volumeMounts:
        - name: tmp
          mountPath: /tmp
        - name: identity
          mountPath: /secure
          readOnly: true
      volumes:
      - name: tmp
        emptyDir: {}
      - name: identity
        secret:
          secretName: crossllm-secure-board
          defaultMode: 288
---
apiVersion: batch/v1
kind: Job
metadata:
  name: metrics
  namespace: crossllm
  labels:
    app.kubernetes.io/name: metrics
    app.kubernetes.io/part-of: crossllm
    crossllm/profile: secure
spec:
  backoffLimit: 5
  podFailurePolicy:
    rules:
    - action: FailJob
      onExitCodes:
        containerName: metrics
        operator: In
        values:
        - 2
        - 3
    - action: Ignore
      onPodConditions:
      - type: DisruptionTarget
  template:
    metadata:
      labels:
        app.kubernetes.io/name: metrics
        app.kubernetes.io/part-of: crossllm
        crossllm/profile: secure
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
      - name: metrics
        image: crossllm:latest
        imagePullPolicy: IfNotPresent
        args:
        - serve
        - metrics
        envFrom:
        - configMapRef:
            name: crossllm-env
        env:
        - name: ZENOH_CONNECT
          value: tls/router:7447
        - name: CROSSLLM_SECURE_DIR
          value: /secure
        - name: CROSSLLM_IDENTITY
          value: metrics
        - name: CROSSLLM_OUT_DIR
          value: /data/results/$(CROSSLLM_RUN_ID)
        resources:
          requests:
            cpu: 250m
            memory: 256Mi
          limits:
            cpu: '1'
            memory: 1Gi
        securityContext:
          allowPrivilegeEscalation: false
          readOnlyRootFilesystem: true
          capabilities:
            drop:
            - ALL
        volumeMounts:
        - name: tmp
          mountPath: /tmp
        - name: identity
          mountPath: /secure
          readOnly: true
        - name: data
          mountPath: /data/results
          subPath: results
      volumes:
      - name: tmp
        emptyDir: {}
      - name: identity
        secret:
          secretName: crossllm-secure-metrics
          defaultMode: 288
      - name: data
        persistentVolumeClaim:
          claimName: crossllm-data
