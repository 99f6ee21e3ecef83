# Stateless actors, as a Job: everything they run comes from the learner's
# Join, they reconnect by themselves when the learner restarts, and each
# exits 0 once the learner says the run is complete — which completes the
# Job (no pod restarts after a success). Scale while it runs:
#   kubectl -n dialnav patch job dialnav-actor --type merge -p '{"spec":{"parallelism":16}}'
# A failure (a refused token, a crash) restarts the container, up to
# backoffLimit times.
apiVersion: batch/v1
kind: Job
metadata:
  name: dialnav-actor
  labels: {app.kubernetes.io/name: dialnav-actor}
spec:
  parallelism: 4
  backoffLimit: 20
  template:
    metadata:
      labels: {app.kubernetes.io/name: dialnav-actor}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9101"
        prometheus.io/path: /metrics
    spec:
      restartPolicy: OnFailure
      terminationGracePeriodSeconds: 10
      automountServiceAccountToken: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: actor
          image: dialnav
          imagePullPolicy: IfNotPresent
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
            - --stall-timeout
            - "300"
          env:
            - {name: RUST_LOG, value: info}
            - {name: HOME, value: /tmp}
          ports:
            - {name: metrics, containerPort: 9101}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
          # Restarted when one rollout has run past --stall-timeout.
          livenessProbe:
            httpGet: {path: /healthz, port: metrics}
            initialDelaySeconds: 10
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests: {cpu: "1", memory: 1Gi}
            limits: {memory: 1Gi}
          volumeMounts:
            - {name: tmp, mountPath: /tmp}
            - {name: token, mountPath: /etc/dialnav/token, subPath: token, readOnly: true}
      volumes:
        - name: tmp
          emptyDir: {sizeLimit: 256Mi}
        - name: token
          secret: {secretName: dialnav-token}
