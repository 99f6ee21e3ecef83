# Monitoring for a dialnav run, as a kustomize Component (used by
# deploy/k8s/overlays/monitoring): PodMonitors and the alert rules for
# prometheus-operator, and dashboard.json as a ConfigMap that Grafana's
# dashboard sidecar picks up (label grafana_dashboard: "1").
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - podmonitors.yaml
  - prometheusrule.yaml
configMapGenerator:
  - name: dialnav-dashboard
    files: [dashboard.json]
    options:
      disableNameSuffixHash: true
      labels: {grafana_dashboard: "1"}
