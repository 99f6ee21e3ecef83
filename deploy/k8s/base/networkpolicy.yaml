# Only what the run needs: actors reach the learner's gRPC port, scrapers
# reach both metrics ports, both resolve names; nothing else in or out.
# Scrapers are allowed from every namespace: narrow `from` to your
# Prometheus's namespace (e.g. namespaceSelector matchLabels
# kubernetes.io/metadata.name: monitoring) where you know it.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: dialnav-learner
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: dialnav-learner}
  policyTypes: [Ingress, Egress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: dialnav-actor}
      ports:
        - {protocol: TCP, port: 50051}
    - from:
        - namespaceSelector: {}
      ports:
        - {protocol: TCP, port: 9100}
  egress:
    - to:
        - namespaceSelector: {}
          podSelector:
            matchLabels: {k8s-app: kube-dns}
      ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: dialnav-actor
spec:
  podSelector:
    matchLabels: {app.kubernetes.io/name: dialnav-actor}
  policyTypes: [Ingress, Egress]
  ingress:
    - from:
        - namespaceSelector: {}
      ports:
        - {protocol: TCP, port: 9101}
  egress:
    - to:
        - podSelector:
            matchLabels: {app.kubernetes.io/name: dialnav-learner}
      ports:
        - {protocol: TCP, port: 50051}
    - to:
        - namespaceSelector: {}
          podSelector:
            matchLabels: {k8s-app: kube-dns}
      ports:
        - {protocol: UDP, port: 53}
        - {protocol: TCP, port: 53}
