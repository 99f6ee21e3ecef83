# promtool test rules deploy/monitoring/alerts.test.yaml
rule_files: [alerts.yaml]
evaluation_interval: 1m
tests:
  # No actor for 10 minutes: fires after 5; a finished run never does.
  - interval: 1m
    input_series:
      - series: 'dialnav_learner_connected_actors{namespace="dialnav",pod="learner-0"}'
        values: '2 0x10'
      - series: 'dialnav_learner_run_complete{namespace="dialnav",pod="learner-0"}'
        values: '0x11'
      - series: 'dialnav_learner_connected_actors{namespace="dialnav",pod="done-0"}'
        values: '0x10'
      - series: 'dialnav_learner_run_complete{namespace="dialnav",pod="done-0"}'
        values: '1x11'
    alert_rule_test:
      - eval_time: 4m
        alertname: DialnavNoActorConnected
        exp_alerts: []
      - eval_time: 7m
        alertname: DialnavNoActorConnected
        exp_alerts:
          - exp_labels: {severity: warning, namespace: dialnav, pod: learner-0}
            exp_annotations:
              summary: "No actor has followed the learner learner-0 for 5 minutes"
              description: "Training waits for actors: check the actor Job, the token and the NetworkPolicy."
  # Env steps flat from minute 5: fires once the 10-minute window is flat.
  - interval: 1m
    input_series:
      - series: 'dialnav_learner_env_steps_total{namespace="dialnav",pod="learner-0"}'
        values: '0+4096x5 20480x20'
      - series: 'dialnav_learner_run_complete{namespace="dialnav",pod="learner-0"}'
        values: '0x25'
    alert_rule_test:
      - eval_time: 10m
        alertname: DialnavTrainingStalled
        exp_alerts: []
      - eval_time: 17m
        alertname: DialnavTrainingStalled
        exp_alerts:
          - exp_labels: {severity: critical, namespace: dialnav, pod: learner-0}
            exp_annotations:
              summary: "The learner learner-0 has trained on no env step for 10 minutes"
              description: "No batch reached the engine: actors gone, chunks all stale or refused, or the engine hung (see /healthz)."
  # A refused chunk every minute.
  - interval: 1m
    input_series:
      - series: 'dialnav_learner_rejected_chunks_total{namespace="dialnav",pod="learner-0",reason="shape"}'
        values: '0+1x10'
      - series: 'dialnav_learner_rejected_chunks_total{namespace="dialnav",pod="learner-0",reason="slots"}'
        values: '0x10'
    alert_rule_test:
      - eval_time: 8m
        alertname: DialnavChunksRejected
        exp_alerts:
          - exp_labels: {severity: warning, namespace: dialnav, pod: learner-0, reason: shape}
            exp_annotations:
              summary: "The learner learner-0 refuses chunks (shape)"
              description: "An actor sends chunks the learner cannot use: a version mismatch, a bug or a hostile client."
  # The last checkpoint at t = 0, every 60 s expected: old after 3 minutes.
  - interval: 1m
    input_series:
      - series: 'dialnav_learner_last_checkpoint_timestamp_seconds{namespace="dialnav",pod="learner-0"}'
        values: '0x10'
      - series: 'dialnav_learner_checkpoint_interval_seconds{namespace="dialnav",pod="learner-0"}'
        values: '60x10'
      - series: 'dialnav_learner_run_complete{namespace="dialnav",pod="learner-0"}'
        values: '0x10'
    alert_rule_test:
      - eval_time: 2m
        alertname: DialnavCheckpointOld
        exp_alerts: []
      - eval_time: 6m
        alertname: DialnavCheckpointOld
        exp_alerts:
          - exp_labels: {severity: critical, namespace: dialnav, pod: learner-0}
            exp_annotations:
              summary: "The learner learner-0 has written no checkpoint for 3 intervals"
              description: "RUN_DIR/last is older than 3 x --checkpoint-seconds: a full or failing volume? A restart now would lose the work since."
