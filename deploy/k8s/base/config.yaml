# The run config `learner serve --config` reads (the paper's values; any key
# of `[env]`, `[ppo]`, `[policy]`, `[train]` may be set, unknown keys are
# refused at start-up).
apiVersion: v1
kind: ConfigMap
metadata:
  name: dialnav-run
data:
  run.toml: |
    [ppo]
    torch_threads = 2
    [train]
    method = "joint"
    total_steps = 5000000
    seed = 0
