"""Steps/s of a secured run (mutual TLS, per-process credentials, ACL) against an unsecured one (JSON).

Both runs have the same processes (a router, the sim, N agents, each started as the secured
deployment starts them), the same model and steps, lockstep; they alternate round by round in
one run on one machine, and the medians are compared. The secured one uses the files of
``swarm deploy plan`` for one host on loopback.

    python benchmarks/bench_secured.py [--agents 10] [--steps 300] [--rounds 3] [--out FILE.json]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from swarm_runtime.config import dump_yaml_config  # noqa: E402
from swarm_runtime.deploy.plan import HostMap, write_plan  # noqa: E402 - after the path fix
from swarm_runtime.run_config import RunConfig, RunMode  # noqa: E402
from swarm_runtime.supervise.launcher import ProcessGroup, drain_stdout, free_port, wait_for_line  # noqa: E402


def one_run(folder: Path, agents: int, steps: int, model: Path, secured: bool) -> dict[str, Any]:
    port = free_port()
    run_id = "bench"
    plan = folder / "plan"
    configs: dict[str, Path | None] = {"router": None, "sim": None}
    if secured:
        hosts = HostMap.model_validate(
            {
                "run_id": run_id,
                "agents": agents,
                "hosts": [
                    {
                        "name": "a",
                        "address": "127.0.0.1",
                        "port": port,
                        "sim": True,
                        "agents": list(range(agents)),
                    }
                ],
            }
        )
        write_plan(hosts, plan)
        configs = {"router": plan / "a" / "router.json5", "sim": plan / "a" / "sim.json5"}
    endpoint = f"{'tls' if secured else 'tcp'}/127.0.0.1:{port}"
    config = RunConfig(
        run_id=run_id, task="flocking", agents=agents, model=str(model), mode=RunMode.LOCKSTEP, steps=steps
    )
    run_yaml = folder / "run.yaml"
    run_yaml.write_text(dump_yaml_config(config))
    out = folder / "out"
    env = {**os.environ, "PYTHONPATH": str(ROOT)}

    def zenoh(name: str) -> list[str]:
        path = (plan / "a" / f"{name}.json5") if secured else None
        return ["--zenoh-config", str(path)] if path is not None else []

    group = ProcessGroup()
    try:
        router_argv = [sys.executable, "-m", "swarm_runtime.cli", "router"]
        router_argv += ["--zenoh-config", str(configs["router"])] if secured else ["--listen", endpoint]
        router = group.start("router", router_argv, stdout=-1, env=env)
        wait_for_line(router, b"READY", 30)
        drain_stdout(router)
        common = ["--config", str(run_yaml), "--connect", endpoint]
        sim = group.start(
            "sim", [sys.executable, "-m", "sim_server", *common, "--out", str(out), *zenoh("sim")], env=env
        )
        for i in range(agents):
            group.start(
                f"agent {i}",
                [sys.executable, "-m", "agent", *common, "--id", str(i), *zenoh(f"agent-{i}")],
                env=env,
            )
        code = sim.process.wait(timeout=600)
    finally:
        group.shutdown(grace=3.0)
    if code != 0:
        raise RuntimeError(f"the {'secured' if secured else 'unsecured'} run failed with exit code {code}")
    timing = json.loads((out / "metrics.json").read_text())["timing"]
    return {"steps_per_second": timing["steps_per_second"], "median_step_ms": timing["median_step_ms"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--agents", type=int, default=10)
    parser.add_argument("--steps", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--model", type=Path, default=ROOT / "models" / "flocking_sggnn.safetensors")
    parser.add_argument("--out", type=Path, default=ROOT / "benchmarks" / "results" / "secured.json")
    args = parser.parse_args()
    runs: dict[str, list[dict[str, Any]]] = {"unsecured": [], "secured": []}
    for r in range(args.rounds):
        for name in ("unsecured", "secured"):
            with tempfile.TemporaryDirectory() as tmp:
                runs[name].append(one_run(Path(tmp), args.agents, args.steps, args.model, name == "secured"))
            print(f"round {r}: {name} {runs[name][-1]['steps_per_second']:.1f} steps/s", file=sys.stderr)
    medians = {
        name: statistics.median(x["steps_per_second"] for x in values) for name, values in runs.items()
    }
    result = {
        "what": "lockstep steps/s, secured (mTLS + usrpwd + ACL) vs unsecured, alternating, one machine",
        "machine": {"cpus": os.cpu_count()},
        "agents": args.agents,
        "steps": args.steps,
        "rounds": runs,
        "median_steps_per_second": medians,
        "secured_over_unsecured": medians["secured"] / medians["unsecured"],
        "goal": "secured costs at most 10 % steps/s (ratio >= 0.9)",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(result, indent=2) + "\n")
    print(json.dumps(result, indent=2))


if __name__ == "__main__":
    main()
