# prometheus-operator scrapes both kinds of pods on their `metrics` port.
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: dialnav-learner
spec:
  selector:
    matchLabels: {app.kubernetes.io/name: dialnav-learner}
  podMetricsEndpoints:
    - {port: metrics, path: /metrics, interval: 15s}
---
apiVersion: monitoring.coreos.com/v1
kind: PodMonitor
metadata:
  name: dialnav-actor
spec:
  selector:
    matchLabels: {app.kubernetes.io/name: dialnav-actor}
  podMetricsEndpoints:
    - {port: metrics, path: /metrics, interval: 15s}
