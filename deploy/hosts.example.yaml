# A host map for `swarm deploy plan deploy/hosts.example.yaml --out plan/` (docs/deploy.md).
run_id: multi
agents: 6
daemons: false      # true: a `swarm host --plan-dir` daemon per host, `swarm run --hosts PLAN` (docs/deploy.md)
hosts:
  - name: a            # the sim's host; its router is the hub the others connect to
    address: 10.0.0.1
    port: 7447
    sim: true
    agents: [0, 1, 2]
  - name: b
    address: 10.0.0.2
    port: 7447
    agents: [3, 4, 5]
