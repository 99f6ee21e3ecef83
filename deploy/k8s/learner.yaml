# One learner: a StatefulSet of one with a volume for its run directory, so
# a restarted pod resumes from RUN_DIR/last. SIGTERM writes a final
# checkpoint; the grace period leaves room for it.
apiVersion: v1
kind: Service
metadata:
  name: dialnav-learner
  labels: {app.kubernetes.io/name: dialnav-learner}
spec:
  selector: {app.kubernetes.io/name: dialnav-learner}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: metrics, port: 9100, targetPort: metrics}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dialnav-learner
spec:
  serviceName: dialnav-learner
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: dialnav-learner}
  template:
    metadata:
      labels: {app.kubernetes.io/name: dialnav-learner}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9100"
        prometheus.io/path: /metrics
    spec:
      terminationGracePeriodSeconds: 60
      securityContext: {runAsNonRoot: true, runAsUser: 10001, fsGroup: 10001}
      containers:
        - name: learner
          image: dialnav
          command: ["/bin/sh", "-c"]
          # Resume when the volume already holds a run (a restarted pod).
          args:
            - |
              common="--listen 0.0.0.0:50051 --metrics-listen 0.0.0.0:9100 --run-dir /runs/serve --token-file /etc/dialnav/token --min-actors 1"
              # --resume reads last/, or last.prev/ where a save stopped
              # between its renames.
              if [ -e /runs/serve/last ] || [ -e /runs/serve/last.prev ]; then
                exec /usr/local/bin/learner serve --resume $common
              else
                # Nothing to resume: logs of a run killed before its first
                # checkpoint are started over.
                exec /usr/local/bin/learner serve --config /etc/dialnav/run.toml --overwrite $common
              fi
          env:
            - {name: RUST_LOG, value: info}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9100}
          readinessProbe:
            grpc: {port: 50051, service: dialnav.v1.Learner}
            periodSeconds: 10
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 30
            periodSeconds: 20
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: runs, mountPath: /runs}
            - {name: run-config, mountPath: /etc/dialnav/run.toml, subPath: run.toml, readOnly: true}
            - {name: token, mountPath: /etc/dialnav/token, subPath: token, readOnly: true}
      volumes:
        - name: run-config
          configMap: {name: dialnav-run}
        - name: token
          secret: {secretName: dialnav-token}
  volumeClaimTemplates:
    - metadata: {name: runs}
      spec:
        accessModes: [ReadWriteOnce]
        resources:
          requests: {storage: 5Gi}
