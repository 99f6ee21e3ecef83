# The base with the monitoring component (deploy/monitoring): PodMonitors
# and a PrometheusRule for prometheus-operator, and the Grafana dashboard as
# a ConfigMap for Grafana's dashboard sidecar.
#   kubectl apply -k deploy/k8s/overlays/monitoring
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../base
components:
  - ../../../monitoring
