# Replicas follow CPU: the service is CPU-bound (one plan keeps one core busy) and a full pod
# refuses with 503 rather than queueing, so CPU utilisation is the load signal. Needs the
# metrics server (`kubectl top pods` works). Utilisation is of the pod's 2-core request.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: imagine
  labels:
    app.kubernetes.io/name: imagine
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: imagine
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    # Up at once (a new pod is ready within seconds), at most doubling per minute.
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Percent
          value: 100
          periodSeconds: 60
    # Down only after 5 minutes below target, one pod a minute.
    scaleDown:
      stabilizationWindowSeconds: 300
      policies:
        - type: Pods
          value: 1
          periodSeconds: 60
