# LLGD's grasp service on Kubernetes (docs/deploy.md). Replicas are stateless: each holds
# the same read-only bundle baked into the image and keeps nothing between requests, so
# any replica can answer any request and the HorizontalPodAutoscaler may add or remove
# them freely. kubectl apply -f deploy/k8s/
apiVersion: apps/v1
kind: Deployment
metadata:
  name: llgd
  labels:
    app.kubernetes.io/name: llgd
    app.kubernetes.io/component: grasp-service
spec:
  replicas: 2
  selector:
    matchLabels:
      app.kubernetes.io/name: llgd
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0  # a new replica is ready (/readyz) before an old one stops
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: llgd
        app.kubernetes.io/component: grasp-service
    spec:
      # Stopping, in order: the pod leaves the Service's endpoints while preStop sleeps
      # (5 s for kube-proxy and ingresses to notice); then SIGTERM: /readyz turns 503 and
      # requests are still served for LLGD_DRAIN_SECONDS (1 s), the listener closes and
      # in-flight requests finish within LLGD_GRACE_SECONDS (20 s). 5 + 1 + 20 = 26 s,
      # under this limit, after which the kubelet kills the container.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: llgd
          image: llgd:0.1.0  # docker build -t llgd:0.1.0 . ; push it to your registry and name it here
          imagePullPolicy: IfNotPresent
          ports:
            - name: http
              containerPort: 8000
          env:
            - name: LLGD_HOST
              value: "0.0.0.0"
            - name: LLGD_PORT
              value: "8000"
            # 2 requests compute at once with 1 ONNX Runtime thread each = 2 cores: the CPU
            # request and limit below. Explicit, because a CPU limit does not narrow the
            # affinity mask that LLGD_THREADS=0 ("auto") reads. Change all three together.
            - name: LLGD_THREADS
              value: "1"
            - name: LLGD_MAX_CONCURRENCY
              value: "2"
            - name: LLGD_MAX_QUEUE
              value: "16"
            - name: LLGD_DRAIN_SECONDS
              value: "1"
            - name: LLGD_GRACE_SECONDS
              value: "20"
            # - name: LLGD_API_KEY      # probes stay open without it (/healthz, /readyz)
            #   valueFrom: {secretKeyRef: {name: llgd, key: api-key}}
          resources:
            # requests = limits: the Guaranteed QoS class, and whole cores for the static
            # CPU manager. Memory: 257 MiB idle, 406 MiB peak measured with 12-megapixel
            # uploads (docs/deploy.md).
            requests:
              cpu: "2"
              memory: 768Mi
            limits:
              cpu: "2"
              memory: 768Mi
          readinessProbe:  # bundle loaded and warmed up; 503 again from SIGTERM on
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 3
            failureThreshold: 2
            timeoutSeconds: 2
          livenessProbe:  # the process answers; restarts it if the event loop hangs
            httpGet:
              path: /healthz
              port: http
            initialDelaySeconds: 10
            periodSeconds: 10
            failureThreshold: 3
            timeoutSeconds: 3
          lifecycle:
            preStop:
              exec:
                command: ["sleep", "5"]
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true  # the service writes nothing; logs go to stdout
            capabilities:
              drop: ["ALL"]
