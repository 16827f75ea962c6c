# Scale on CPU: inference keeps the 2 requested CPUs busy, so utilisation is a direct load measure.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: drape
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: drape}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
