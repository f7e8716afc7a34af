# The OpenAI-compatible stub LLM the robots call (LLM_STUB_URL=http://llm-stub:8000/v1).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: llm-stub
  namespace: crossllm
  labels: &labels
    app.kubernetes.io/name: llm-stub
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
        - name: llm-stub
          image: crossllm:latest
          imagePullPolicy: IfNotPresent
          args: ["serve", "llm-stub"]
          ports:
            - name: http
              containerPort: 8000
              protocol: TCP
          env:
            - name: STUB_HOST
              value: 0.0.0.0
            - name: STUB_PORT
              value: "8000"
            - name: STUB_SEED
              value: "0"
            - name: STUB_FAULTS
              value: ""
            - name: STUB_LATENCY_MS
              value: "0"
          readinessProbe:
            httpGet:
              path: /health
              port: http
            periodSeconds: 5
          livenessProbe:
            httpGet:
              path: /health
              port: http
            initialDelaySeconds: 10
            periodSeconds: 20
          resources:
            requests:
              cpu: 100m
              memory: 128Mi
            limits:
              cpu: 500m
              memory: 512Mi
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
---
apiVersion: v1
kind: Service
metadata:
  name: llm-stub
  namespace: crossllm
  labels:
    app.kubernetes.io/name: llm-stub
    app.kubernetes.io/part-of: crossllm
spec:
  selector:
    app.kubernetes.io/name: llm-stub
    app.kubernetes.io/part-of: crossllm
  ports:
    - name: http
      port: 8000
      targetPort: http
      protocol: TCP
