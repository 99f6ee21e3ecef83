# Alert rules for a dialnav run (Prometheus rule file; the same groups are
# the PrometheusRule in prometheusrule.yaml — a check in deploy/check keeps
# them equal). A finished run (dialnav_learner_run_complete 1) alerts on
# nothing: its actors have left and it writes no more checkpoints.
#   promtool check rules deploy/monitoring/alerts.yaml
#   promtool test rules deploy/monitoring/alerts.test.yaml
groups:
  - name: dialnav
    rules:
      - alert: DialnavNoActorConnected
        expr: (dialnav_learner_connected_actors == 0) unless on(namespace, pod) (dialnav_learner_run_complete == 1)
        for: 5m
        labels: {severity: warning}
        annotations:
          summary: "No actor has followed the learner {{ $labels.pod }} for 5 minutes"
          description: "Training waits for actors: check the actor Job, the token and the NetworkPolicy."
      - alert: DialnavTrainingStalled
        expr: (increase(dialnav_learner_env_steps_total[10m]) == 0) unless on(namespace, pod) (dialnav_learner_run_complete == 1)
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "The learner {{ $labels.pod }} has trained on no env step for 10 minutes"
          description: "No batch reached the engine: actors gone, chunks all stale or refused, or the engine hung (see /healthz)."
      - alert: DialnavChunksRejected
        expr: sum by (namespace, pod, reason) (rate(dialnav_learner_rejected_chunks_total[5m])) > 0
        for: 1m
        labels: {severity: warning}
        annotations:
          summary: "The learner {{ $labels.pod }} refuses chunks ({{ $labels.reason }})"
          description: "An actor sends chunks the learner cannot use: a version mismatch, a bug or a hostile client."
      - alert: DialnavCheckpointOld
        expr: ((time() - dialnav_learner_last_checkpoint_timestamp_seconds) > 3 * dialnav_learner_checkpoint_interval_seconds) unless on(namespace, pod) (dialnav_learner_run_complete == 1)
        for: 1m
        labels: {severity: critical}
        annotations:
          summary: "The learner {{ $labels.pod }} has written no checkpoint for 3 intervals"
          description: "RUN_DIR/last is older than 3 x --checkpoint-seconds: a full or failing volume? A restart now would lose the work since."
