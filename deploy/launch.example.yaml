# A launch file: the host map with the run in it. From the launching machine, with a
# `swarm host` daemon on each host (docs/deploy.md, "One command, many hosts"):
#   swarm run --hosts deploy/launch.example.yaml --listen tcp/0.0.0.0:7447 --launcher-key launcher.key
run_id: multi
agents: 6
hosts:
  - name: a            # the sim's host
    address: 10.0.0.1
    sim: true
    agents: [0, 1, 2]
  - name: b
    address: 10.0.0.2
    agents: [3, 4, 5]
run:                   # RunConfig fields (run_config.py) but run_id and agents, which are the map's
  model: ../models/flocking_sggnn.safetensors   # relative to this file; shipped to every host
  steps: 500
  seed: 1
  mode: lockstep
