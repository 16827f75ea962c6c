# Alternative to hpa.yaml (use one, not both): scale on admitted requests per pod, the
# drape_inflight_requests gauge of /metrics.  Needs a custom-metrics adapter (e.g. prometheus-adapter)
# serving it as a pods metric; while a metric is missing the HPA does not scale down.
# Target 2 = half of DRAPE_MAX_IN_FLIGHT (4): a pod above it is queueing.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: drape
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: drape}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric: {name: drape_inflight_requests}
        target: {type: AverageValue, averageValue: "2"}
