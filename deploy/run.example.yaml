# A run config for agents on several hosts (see docs/deploy.md). Every host needs the same
# file and the model at the same path. Fields are documented in swarm_runtime/run_config.py.
run_id: multi-host-demo
task: flocking
task_config: {}
agents: 50
model: /opt/swarm/models/flocking_sggnn.safetensors
mode: lockstep
steps: null            # the task's horizon (250 steps of 0.01 s)
seed: 0
impairment:
  latency_ms: 0.0      # real network latency comes on top of any emulated one
  jitter_ms: 0.0
  drop: 0.0
  drop_per_metre: 0.0
  seed: 0
record_expert: false
ready_timeout_s: 120.0
step_timeout_s: 10.0
neighbour_timeout_s: 5.0
realtime_wait_fraction: 0.5
stop_grace_s: 3.0
