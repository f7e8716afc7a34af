# The secure profile's router: mTLS on tls/0.0.0.0:7447, a password per service (usrpwd), the access
# control of `crossllm secure init` (its router.json5); every service connects to tls/router:7447,
# the name in the router certificate's SAN. Its files come from the Secret crossllm-secure-router.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: router
  namespace: crossllm
  labels:
    app.kubernetes.io/name: router
    app.kubernetes.io/part-of: crossllm
    crossllm/profile: secure
spec:
  replicas: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: router
      app.kubernetes.io/part-of: crossllm
      crossllm/profile: secure
  template:
    metadata:
      labels:
        app.kubernetes.io/name: router
        app.kubernetes.io/part-of: crossllm
        crossllm/profile: secure
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
      - name: router
        image: crossllm:latest
        imagePullPolicy: IfNotPresent
        args:
        - serve
        - router
        env:
        - name: ZENOH_LISTEN
          value: tls/0.0.0.0:7447
        - name: CROSSLLM_SECURE_DIR
          value: /secure
        ports:
        - name: zenoh-tls
          containerPort: 7447
          protocol: TCP
        readinessProbe:
          tcpSocket:
            port: zenoh-tls
          periodSeconds: 5
        livenessProbe:
          tcpSocket:
            port: zenoh-tls
          initialDelaySeconds: 10
          periodSeconds: 20
        resources:
          requests:
            cpu: 100m
            memory: 64Mi
          limits:
            cpu: '1'
            memory: 256Mi
        securityContext:
          allowPrivilegeEscalation: false
          readOnlyRootFilesystem: true
          capabilities:
            drop:
            - ALL
        volumeMounts:
        - name: identity
          mountPath: /secure
          readOnly: true
      volumes:
      - name: identity
        secret:
          secretName: crossllm-secure-router
          defaultMode: 288
---
apiVersion: v1
kind: Service
metadata:
  name: router
  namespace: crossllm
  labels:
    app.kubernetes.io/name: router
    app.kubernetes.io/part-of: crossllm
    crossllm/profile: secure
spec:
  selector:
    app.kubernetes.io/name: router
    app.kubernetes.io/part-of: crossllm
    crossllm/profile: secure
  ports:
  - name: zenoh-tls
    port: 7447
    targetPort: zenoh-tls
    protocol: TCP
