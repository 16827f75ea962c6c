# kubectl apply -k docker/k8s  -- the plain Kubernetes set (inferenceservice.yaml and
# hpa-inflight.yaml are applied on their own where KServe / a custom-metrics adapter exist).
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - deployment.yaml
  - service.yaml
  - hpa.yaml
  - pdb.yaml
