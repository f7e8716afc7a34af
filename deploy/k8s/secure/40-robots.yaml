# The secure profile's robots: one Job per robot, not one Indexed Job, because an identity is one robot
# id: robot rK holds only rK's Secret (crossllm-secure-rK) and pins slot K-1 (ROBOT_SLOT), and the
# router's ACL lets it publish only on rK's keys. A roster of N: `crossllm secure init --robots N`
# and N such Jobs.
apiVersion: batch/v1
kind: Job
metadata:
  name: robot-r1
  namespace: crossllm
  labels:
    app.kubernetes.io/name: robot-r1
    app.kubernetes.io/part-of: crossllm
    crossllm/profile: secure
spec:
  backoffLimit: 5
  podFailurePolicy:
    rules:
    - action: FailJob
      onExitCodes:
        containerName: robot-r1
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
        app.kubernetes.io/name: robot-r1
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
      - name: robot-r1
        image: crossllm:latest
        imagePullPolicy: IfNotPresent
        args:
        - serve
        - robot
        envFrom:
        - configMapRef:
            name: crossllm-env
        env:
        - name: ZENOH_CONNECT
          value: tls/router:7447
        - name: CROSSLLM_SECURE_DIR
          value: /secure
        - name: CROSSLLM_IDENTITY
          value: r1
        - name: ROBOT_SLOT
          value: '0'
        - name: CHECKPOINT_DIR
          value: /data/checkpoints
        - name: LLM_STUB_URL
          value: http://llm-stub:8000/v1
        resources:
          requests:
            cpu: 500m
            memory: 512Mi
          limits:
            cpu: '2'
            memory: 2Gi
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
          mountPath: /data/checkpoints
          subPath: checkpoints
      volumes:
      - name: tmp
        emptyDir: {}
      - name: identity
        secret:
          secretName: crossllm-secure-r1
          defaultMode: 288
      - name: data
        persistentVolumeClaim:
          claimName: crossllm-data
---
apiVersion: batch/v1
kind: Job
metadata:
  name: robot-r2
  namespace: crossllm
  labels:
    app.kubernetes.io/name: robot-r2
    app.kubernetes.io/part-of: crossllm
    crossllm/profile: secure
spec:
  backoffLimit: 5
  podFailurePolicy:
    rules:
    - action: FailJob
      onExitCodes:
        containerName: robot-r2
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
        app.kubernetes.io/name: robot-r2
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
      - name: robot-r2
        image: crossllm:latest
        imagePullPolicy: IfNotPresent
        args:
        - serve
        - robot
        envFrom:
        - configMapRef:
            name: crossllm-env
        env:
        - name: ZENOH_CONNECT
          value: tls/router:7447
        - name: CROSSLLM_SECURE_DIR
          value: /secure
        - name: CROSSLLM_IDENTITY
          value: r2
        - name: ROBOT_SLOT
          value: '1'
        - name: CHECKPOINT_DIR
          value: /data/checkpoints
        - name: LLM_STUB_URL
          value: http://llm-stub:8000/v1
        resources:
          requests:
            cpu: 500m
            memory: 512Mi
          limits:
            cpu: '2'
            memory: 2Gi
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
          mountPath: /data/checkpoints
          subPath: checkpoints
      volumes:
      - name: tmp
        emptyDir: {}
      - name: identity
        secret:
          secretName: crossllm-secure-r2
          defaultMode: 288
      - name: data
        persistentVolumeClaim:
          claimName: crossllm-data
---
apiVersion: batch/v1
kind: Job
metadata:
  name: robot-r3
  namespace: crossllm
  labels:
    app.kubernetes.io/name: robot-r3
    app.kubernetes.io/part-of: crossllm
    crossllm/profile: secure
spec:
  backoffLimit: 5
  podFailurePolicy:
    rules:
    - action: FailJob
      onExitCodes:
        containerName: robot-r3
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
        app.kubernetes.io/name: robot-r3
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
      - name: robot-r3
        image: crossllm:latest
        imagePullPolicy: IfNotPresent
        args:
        - serve
        - robot
        envFrom:
        - configMapRef:
            name: crossllm-env
        env:
        - name: ZENOH_CONNECT
          value: tls/router:7447
        - name: CROSSLLM_SECURE_DIR
          value: /secure
        - name: CROSSLLM_IDENTITY
          value: r3
        - name: ROBOT_SLOT
          value: '2'
        - name: CHECKPOINT_DIR
          value: /data/checkpoints
        - name: LLM_STUB_URL
          value: http://llm-stub:8000/v1
        resources:
          requests:
            cpu: 500m
            memory: 512Mi
          limits:
            cpu: '2'
            memory: 2Gi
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
          mountPath: /data/checkpoints
          subPath: checkpoints
      volumes:
      - name: tmp
        emptyDir: {}
      - name: identity
        secret:
          secretName: crossllm-secure-r3
          defaultMode: 288
      - name: data
        persistentVolumeClaim:
          claimName: crossllm-data
