# Scale on CPU: a request is CPU-bound (ONNX Runtime) and a replica's 2 cores are busy in
# proportion to the requests computing, so CPU utilisation tracks load. Needs the metrics
# server. Above that, replicas answer 503 with Retry-After rather than queueing without end
# (LLGD_MAX_QUEUE).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: llgd
  labels:
    app.kubernetes.io/name: llgd
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: llgd
  minReplicas: 2  # one can be rescheduled or rolled while the other answers
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300  # a replica is ready in seconds, but do not flap
