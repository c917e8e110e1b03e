# A host map of workers for `swarm train|eval|sweep … --collector zenoh --hosts deploy/workers.example.yaml`
# (docs/deploy.md, "Workers on host daemons"): each host runs `swarm host --name NAME …`.
run_id: study-1      # the coordinator's run id, unless --run-id
hosts:
  - name: a          # the launching machine: its coordinator, and here one worker beside it
    address: 10.0.0.1
    coordinator: true
    workers: [a0]
  - name: b
    address: 10.0.0.2
    workers: [b0, b1]
