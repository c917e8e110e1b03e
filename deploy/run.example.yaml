# A run config for agents on several hosts (see docs/deploy.md), for the plan of
# deploy/hosts.example.yaml (run id and team size must be the plan's). Every host needs the same
# file; the model only on the sim's host (the sim serves its weights, hash-checked, to agents
# that lack it). Fields are documented in swarm_runtime/run_config.py.
run_id: multi
task: flocking
task_config: {}
agents: 6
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
