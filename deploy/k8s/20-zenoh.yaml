# The Zenoh router every service connects to (ZENOH_CONNECT=tcp/zenoh:7447).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: zenoh
  namespace: crossllm
  labels: &labels
    app.kubernetes.io/name: zenoh
    app.kubernetes.io/part-of: crossllm
spec:
  replicas: 1
  selector:
    matchLabels: *labels
  template:
    metadata:
      labels: *labels
    spec:
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: zenohd
          image: eclipse/zenoh:1.10.2
          args: ["--listen", "tcp/0.0.0.0:7447", "--no-multicast-scouting", "--rest-http-port", "none"]
          ports:
            - name: zenoh
              containerPort: 7447
              protocol: TCP
          env:
            - name: RUST_LOG
              value: info
          # zenohd has no HTTP health endpoint here (REST plugin off): a TCP connect tells enough.
          readinessProbe:
            tcpSocket:
              port: zenoh
            periodSeconds: 5
          livenessProbe:
            tcpSocket:
              port: zenoh
            initialDelaySeconds: 10
            periodSeconds: 20
          resources:
            requests:
              cpu: 100m
              memory: 64Mi
            limits:
              cpu: "1"
              memory: 256Mi
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities:
              drop: ["ALL"]
---
apiVersion: v1
kind: Service
metadata:
  name: zenoh
  namespace: crossllm
  labels:
    app.kubernetes.io/name: zenoh
    app.kubernetes.io/part-of: crossllm
spec:
  selector:
    app.kubernetes.io/name: zenoh
    app.kubernetes.io/part-of: crossllm
  ports:
    - name: zenoh
      port: 7447
      targetPort: zenoh
      protocol: TCP
