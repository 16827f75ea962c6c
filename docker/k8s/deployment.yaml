# drape on Kubernetes: kubectl apply -k docker/k8s   (the image: docker/Dockerfile, pushed to your registry)
apiVersion: apps/v1
kind: Deployment
metadata:
  name: drape
  labels: {app.kubernetes.io/name: drape}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: drape}
  strategy:
    type: RollingUpdate
    rollingUpdate: {maxSurge: 1, maxUnavailable: 0}
  template:
    metadata:
      labels: {app.kubernetes.io/name: drape}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8000"
        prometheus.io/path: /metrics
    spec:
      # Longer than DRAPE_DRAIN_S + the longest request; the kubelet sends SIGTERM to PID 1 (the server).
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
      containers:
        - name: drape
          image: drape:latest
          imagePullPolicy: IfNotPresent
          args: ["--host", "0.0.0.0", "--port", "8000"]
          ports:
            - {name: http, containerPort: 8000, protocol: TCP}
          env:
            # 2 intra-op threads = the CPU request and limit (one worker, one lane).
            - {name: DRAPE_THREADS, value: "2"}
            - {name: DRAPE_WORKERS, value: "1"}
            - {name: DRAPE_LANES, value: "1"}
            - {name: DRAPE_MAX_IN_FLIGHT, value: "4"}
            # Not-ready this long after SIGTERM, so the endpoints controller removes the pod first.
            - {name: DRAPE_DRAIN_S, value: "5"}
            - {name: DRAPE_LOG_FORMAT, value: json}
            - {name: DRAPE_BUNDLE, value: /opt/drape/bundles/default}
          resources:
            requests: {cpu: "2", memory: 1Gi}
            limits: {cpu: "2", memory: 2Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: home, mountPath: /home/drape}
            - {name: tmp, mountPath: /tmp}
          # Loading and checking the bundle plus the warm-up inference: allow up to 2 minutes.
          startupProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 5
            timeoutSeconds: 2
            failureThreshold: 1
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
      volumes:
        - {name: home, emptyDir: {}}
        - {name: tmp, emptyDir: {}}
