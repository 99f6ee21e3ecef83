# Stateless actors: scale with `kubectl -n dialnav scale deploy/dialnav-actor --replicas N`.
# Everything they run comes from the learner's Join; they reconnect by
# themselves when the learner restarts, and exit 0 when its run is complete
# (the Deployment then starts fresh ones that wait, backing off, for the next run).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: dialnav-actor
spec:
  replicas: 4
  selector:
    matchLabels: {app.kubernetes.io/name: dialnav-actor}
  template:
    metadata:
      labels: {app.kubernetes.io/name: dialnav-actor}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9101"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 10
      securityContext: {runAsNonRoot: true, runAsUser: 10001}
      containers:
        - name: actor
          image: dialnav
          command: ["/usr/local/bin/actor"]
          args:
            - --connect
            - http://dialnav-learner:50051
            - --envs
            - "8"
            - --metrics-listen
            - 0.0.0.0:9101
            - --token-file
            - /etc/dialnav/token
          env:
            - {name: RUST_LOG, value: info}
          ports:
            - {name: metrics, containerPort: 9101}
          resources:
            requests: {cpu: "1", memory: 512Mi}
            limits: {memory: 1Gi}
          volumeMounts:
            - {name: token, mountPath: /etc/dialnav/token, subPath: token, readOnly: true}
      volumes:
        - name: token
          secret: {secretName: dialnav-token}
