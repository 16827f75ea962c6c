apiVersion: v1
kind: Service
metadata:
  name: drape
  labels: {app.kubernetes.io/name: drape}
spec:
  selector: {app.kubernetes.io/name: drape}
  ports:
    - {name: http, port: 80, targetPort: http, protocol: TCP}
