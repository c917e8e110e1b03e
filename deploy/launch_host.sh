#!/usr/bin/env bash
# Start one host of a multi-host swarm (unsecured; for TLS, credentials and an ACL use
# `swarm deploy plan` and launch_planned_host.sh): a Zenoh router (our own CLI, no zenohd) and a
# range of agent processes connected to it, started once the router listens. The script exits
# when its agents have (they leave after the run's STOP), with the first failure's code; every
# process it started ends on exit, Ctrl-C or SIGTERM, also if the script is killed.
#
#   deploy/launch_host.sh RUN_YAML LISTEN_ENDPOINT [UPSTREAM_ENDPOINT] FIRST_ID LAST_ID
#
# e.g. on the host that also runs the simulation server:
#   deploy/launch_host.sh run.yaml tcp/0.0.0.0:7447 "" 0 2
#   swarm sim --config run.yaml --out runs/multi --connect tcp/127.0.0.1:7447
# and on a second host, whose router joins the first one:
#   deploy/launch_host.sh run.yaml tcp/0.0.0.0:7447 tcp/HOST_A:7447 3 5
# The run.yaml (deploy/run.example.yaml, or the config.yaml a `swarm run` wrote) must be the
# same on every host; the model need not be there: the sim serves its weights (docs/deploy.md).
set -euo pipefail
if [ $# -ne 5 ]; then
  echo "usage: $0 RUN_YAML LISTEN_ENDPOINT UPSTREAM_ENDPOINT|\"\" FIRST_ID LAST_ID" >&2
  exit 2
fi
run_yaml=$1 listen=$2 upstream=$3 first=$4 last=$5
if ! command -v swarm >/dev/null; then
  echo "$0: no swarm on PATH: activate the venv (source .venv/bin/activate) or install the package" >&2
  exit 2
fi
[ -f "$run_yaml" ] || { echo "$0: $run_yaml: no such file" >&2; exit 2; }
export SWARM_PARENT_PID=$$  # every process below ends itself if this script dies, SIGKILL included

pids=()
cleanup() {
  trap - EXIT INT TERM
  for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
  for _ in 1 2 3 4 5 6; do
    alive=0
    for pid in "${pids[@]}"; do kill -0 "$pid" 2>/dev/null && alive=1; done
    [ "$alive" = 0 ] && return
    sleep 0.5
  done
  for pid in "${pids[@]}"; do kill -KILL "$pid" 2>/dev/null || true; done
}
trap cleanup EXIT
trap 'exit 130' INT
trap 'exit 143' TERM

router_args=(router --listen "$listen")
if [ -n "$upstream" ]; then router_args+=(--connect "$upstream"); fi
# The router first, and only once it listens: an agent gives up if its router is not there.
coproc ROUTER { exec swarm "${router_args[@]}" 2>&1; }
pids+=("$ROUTER_PID")
ready=
while IFS= read -r line <&"${ROUTER[0]}"; do
  case $line in READY*) ready=1; echo "router $line" >&2; break ;; *) echo "router: $line" >&2 ;; esac
done
if [ -z "$ready" ]; then
  echo "$0: the router did not start (its output is above)" >&2
  exit 3
fi
exec {router_out}<&"${ROUTER[0]}"
cat <&"$router_out" >/dev/null &  # its later output must not fill the pipe
pids+=($!)

local_endpoint="tcp/127.0.0.1:${listen##*:}"
agents=()
for id in $(seq "$first" "$last"); do
  swarm agent --config "$run_yaml" --id "$id" --connect "$local_endpoint" &
  pids+=($!) agents+=($!)
done
code=0
for pid in "${agents[@]}"; do
  status=0
  wait "$pid" || status=$?
  if [ "$code" = 0 ]; then code=$status; fi
done
exit "$code"
