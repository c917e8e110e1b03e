#!/usr/bin/env bash
# Start one host of a deployment planned by `swarm deploy plan` (docs/deploy.md): its router,
# then every process the plan put on this host, each with its own credentials. Every process
# is ended on exit, Ctrl-C or SIGTERM.
#
#   deploy/launch_planned_host.sh HOST_DIR RUN_YAML [OUT_DIR]
#
# HOST_DIR is this host's folder of the plan (plan/a); RUN_YAML the run config (on every host);
# OUT_DIR the sim's run folder (default runs/planned), used only on the host that runs the sim.
# The script returns the sim's exit code on the sim's host; elsewhere it serves until the
# processes end (agents leave after the run's STOP) or until it is stopped.
# ROUTER_LOG=FILE keeps the router's output (with RUST_LOG set: `swarm deploy denials FILE`).
# A training plan's workers (worker-W.json5) are started here too; the coordinator is
# `swarm train … --collector zenoh --workers 0 --connect ROUTER --zenoh-config HOST_DIR/coordinator.json5
#  --key-file HOST_DIR/coordinator.msgkey`.
set -euo pipefail
if [ $# -lt 1 ]; then
  echo "usage: $0 HOST_DIR RUN_YAML [OUT_DIR]" >&2
  exit 2
fi
host_dir=$1 run_yaml=${2:-} out=${3:-runs/planned}
if ! command -v swarm >/dev/null; then
  echo "$0: no swarm on PATH: activate the venv (source .venv/bin/activate) or install the package" >&2
  exit 2
fi
# the run id of this host's plan, and a run config that is of that run (else exit 2, named)
run_id=$(swarm deploy check "$host_dir" ${run_yaml:+"$run_yaml"})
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

# The router first, and only once it listens: a client gives up if its router is not there.
coproc ROUTER { exec swarm router --zenoh-config "$host_dir/router.json5" 2>&1; }
pids+=("$ROUTER_PID")
while IFS= read -r line <&"${ROUTER[0]}"; do
  case $line in READY*) echo "$(basename "$host_dir"): router $line" >&2; break ;; esac
done
# Its later output (a RUST_LOG log) must not fill the pipe; a coproc's own descriptors do not
# reach a background job, a copy does.
exec {router_out}<&"${ROUTER[0]}"
cat <&"$router_out" >"${ROUTER_LOG:-/dev/null}" &
pids+=($!)

sim_pid=
if [ -f "$host_dir/sim.json5" ]; then
  swarm sim --config "$run_yaml" --out "$out" --zenoh-config "$host_dir/sim.json5" --key-file "$host_dir/sim.msgkey" &
  sim_pid=$!
  pids+=("$sim_pid")
fi
members=()
for config in "$host_dir"/agent-*.json5; do
  [ -e "$config" ] || continue
  id=${config##*/agent-}; id=${id%.json5}
  swarm agent --config "$run_yaml" --id "$id" --zenoh-config "$config" --key-file "${config%.json5}.msgkey" &
  pids+=($!) members+=($!)
done
for config in "$host_dir"/worker-*.json5; do
  [ -e "$config" ] || continue
  worker=${config##*/worker-}; worker=${worker%.json5}
  swarm worker --run "$run_id" --worker-id "$worker" --zenoh-config "$config" --key-file "${config%.json5}.msgkey" &
  pids+=($!) members+=($!)
done

code=0
if [ -n "$sim_pid" ]; then
  wait "$sim_pid" || code=$?
  exit "$code"
fi
# Elsewhere: until every agent and worker has ended; the first failure is the script's code.
for pid in "${members[@]}"; do
  status=0
  wait "$pid" || status=$?
  if [ "$code" = 0 ]; then code=$status; fi
done
exit "$code"
