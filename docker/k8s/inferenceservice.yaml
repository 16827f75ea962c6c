# KServe: the same image as a custom predictor.  Its Open Inference Protocol routes (/v2/health/*,
# /v2/models/drape[/ready], /v2/models/drape/infer, binary tensor extension) make it look like any
# v2 runtime:  POST http://<isvc host>/v2/models/drape/infer.  Not in kustomization.yaml (needs KServe).
apiVersion: serving.kserve.io/v1beta1
kind: InferenceService
metadata:
  name: drape
spec:
  predictor:
    minReplicas: 1
    maxReplicas: 4
    containerConcurrency: 4            # = DRAPE_MAX_IN_FLIGHT: Knative queues the rest
    timeout: 120
    containers:
      - name: kserve-container
        image: drape:latest
        args: ["--host", "0.0.0.0", "--port", "8080"]
        ports:
          - {containerPort: 8080, protocol: TCP}
        env:
          - {name: DRAPE_THREADS, value: "2"}
          - {name: DRAPE_MAX_IN_FLIGHT, value: "4"}
          - {name: DRAPE_DRAIN_S, value: "5"}
          - {name: DRAPE_LOG_FORMAT, value: json}
        resources:
          requests: {cpu: "2", memory: 1Gi}
          limits: {cpu: "2", memory: 2Gi}
        readinessProbe:
          httpGet: {path: /v2/health/ready, port: 8080}
          periodSeconds: 5
        livenessProbe:
          httpGet: {path: /v2/health/live, port: 8080}
          periodSeconds: 10
