#!/usr/bin/env bash
# Start one host of a multi-host swarm: a Zenoh router (our own CLI, no zenohd) and a
# range of agent processes connected to it. Every process is ended on exit or Ctrl-C.
#
#   deploy/launch_host.sh RUN_YAML LISTEN_ENDPOINT [UPSTREAM_ENDPOINT] FIRST_ID LAST_ID
#
# e.g. on the host that also runs the simulation server:
#   deploy/launch_host.sh run.yaml tcp/0.0.0.0:7447 "" 0 24
#   swarm sim --config run.yaml --out runs/multi --connect tcp/127.0.0.1:7447
# and on a second host, whose router joins the first one:
#   deploy/launch_host.sh run.yaml tcp/0.0.0.0:7447 tcp/HOST_A:7447 25 49
# The run.yaml (from `swarm run --out DIR`, or written by hand, see docs/deploy.md) and the
# model file it names must exist on every host at the same path.
set -euo pipefail
run_yaml=$1 listen=$2 upstream=${3:-} first=$4 last=$5

pids=()
cleanup() {
  for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  sleep 2
  for pid in "${pids[@]}"; do kill -KILL "$pid" 2>/dev/null || true; done
}
trap cleanup EXIT INT TERM

router_args=(router --listen "$listen")
if [ -n "$upstream" ]; then router_args+=(--connect "$upstream"); fi
swarm "${router_args[@]}" &
pids+=($!)

local_endpoint="tcp/127.0.0.1:${listen##*:}"
for id in $(seq "$first" "$last"); do
  python -m agent --config "$run_yaml" --id "$id" --connect "$local_endpoint" &
  pids+=($!)
done
wait
