# One learner: a StatefulSet of one, so its run directory lives on a volume
# that outlives the pod. `--resume auto` continues the run from last/ (or
# last.prev/) after any restart and starts fresh only on an empty volume;
# `--when-done hold` keeps the finished run's final metrics and health up
# (dialnav.v1.Learner NOT_SERVING, so the pod reads not-ready) instead of
# exiting into a restart loop. SIGTERM writes a final checkpoint: the grace
# period (120 s) is above the learner's own stop bound (60 s for the engine,
# then 5 s for the streams).
apiVersion: v1
kind: Service
metadata:
  name: dialnav-learner
  labels: {app.kubernetes.io/name: dialnav-learner}
spec:
  # Headless: the StatefulSet's governing Service; the name resolves to the
  # one pod. Not-ready addresses too, so an actor started after the run
  # finished still reaches the learner and hears that it is complete.
  clusterIP: None
  publishNotReadyAddresses: true
  selector: {app.kubernetes.io/name: dialnav-learner}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: metrics, port: 9100, targetPort: metrics}
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: dialnav-learner
  labels: {app.kubernetes.io/name: dialnav-learner}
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
      terminationGracePeriodSeconds: 120
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: learner
          image: dialnav
          imagePullPolicy: IfNotPresent
          args:
            - serve
            - --resume
            - auto
            - --config
            - /etc/dialnav/run.toml
            - --run-dir
            - /runs/serve
            - --listen
            - 0.0.0.0:50051
            - --metrics-listen
            - 0.0.0.0:9100
            - --token-file
            - /etc/dialnav/token
            - --min-actors
            - "1"
            - --when-done
            - hold
            - --stall-timeout
            - "300"
          env:
            - {name: RUST_LOG, value: info}
            - {name: HOME, value: /tmp}
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9100}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
          # Ready while training (dialnav.v1.Learner SERVING); not ready once
          # the run is complete or while the engine is stalled.
          readinessProbe:
            grpc: {port: 50051, service: dialnav.v1.Learner}
            periodSeconds: 10
          # Restarted when one update (with its evaluation and checkpoint)
          # has run past --stall-timeout: /healthz answers 503 then.
          livenessProbe:
            httpGet: {path: /healthz, port: metrics}
            initialDelaySeconds: 30
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {memory: 4Gi}
          volumeMounts:
            - {name: runs, mountPath: /runs}
            - {name: tmp, mountPath: /tmp}
            - {name: run-config, mountPath: /etc/dialnav/run.toml, subPath: run.toml, readOnly: true}
            - {name: token, mountPath: /etc/dialnav/token, subPath: token, readOnly: true}
      volumes:
        - name: tmp
          emptyDir: {sizeLimit: 1Gi}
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
