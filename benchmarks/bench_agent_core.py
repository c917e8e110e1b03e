"""An agent's per-step Python, without a network: ours against the work floor's controller.

One process drives N agents over the work floor's fixed graph (``skeleton.neighbours_of``) for
``--steps`` lockstep steps: each gets its observation (the runtime's ``ObservationMsg``), every
other agent's aggregate of that step, and acts. *Ours* is the protocol core
(``AgentProtocol``: validation, freshness rules, impairment decisions, counters, ages, the
latency sample, the GGNN); *the floor* is ``skeleton.Controller`` (msgspec validation and the
same GGNN step, nothing else). Both are fed the same features (and must end with the same
actions, to 1e-9, or the run stops), and the figure is CPU time
(``time.process_time``) per agent and step, alternating ours and the floor in ``--rounds``;
medians and their ratio go to ``benchmarks/results/agent_core.json``. In a live run the same
work costs more per step (a dozen processes share two cores' caches); this isolates what our
protocol adds to the work itself.

    python benchmarks/bench_agent_core.py [--agents 10] [--steps 600] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from skeleton import Controller, neighbours_of  # noqa: E402 - after the path fix

from swarm_runtime.comm.keys import RunKeys  # noqa: E402
from swarm_runtime.comm.messages import ActionMsg, ObservationMsg, decode, encode_fields  # noqa: E402
from swarm_runtime.model.weights import load_weights  # noqa: E402
from swarm_runtime.protocol.agent import AgentProtocol  # noqa: E402
from swarm_runtime.run_config import RunConfig, RunMode  # noqa: E402
from swarm_runtime.tasks import task_with_overrides  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"


def observation(step: int, features: np.ndarray, neighbours: list[int]) -> bytes:
    return encode_fields(
        ObservationMsg,
        step=step,
        features=features.tolist(),
        neighbours=neighbours,
        distances=[1.0] * len(neighbours),
        sent_at=time.time(),
    )


def actions_of(payloads: list[bytes]) -> np.ndarray:
    return np.array([decode(p, ActionMsg).action for p in payloads])


def ours(model: Path, n: int, steps: int, features: np.ndarray) -> tuple[float, np.ndarray]:
    """CPU µs per agent and step of n protocol cores exchanging their real aggregates, and the
    actions of the last step."""
    task = task_with_overrides("flocking", {})
    config = RunConfig(
        run_id="core", task="flocking", agents=n, model=str(model), mode=RunMode.LOCKSTEP, steps=steps
    )
    weights = load_weights(model)
    cores = [AgentProtocol(config, i, weights, task.time_step, steps, clock=time.time) for i in range(n)]
    for core in cores:
        core.warm_up()
    keys, graph = RunKeys("core"), neighbours_of(n, 0)

    last: list[bytes] = [b""] * n

    def deliver(sender: int, sends: list[Any]) -> None:
        for send in sends:
            if send.kind == "act":
                last[sender] = send.payload
            elif send.kind == "agg":
                for receiver, core in enumerate(cores):
                    if receiver != sender:
                        core.on_aggregate(keys.aggregate(sender), send.payload, time.time())

    began = time.process_time()
    for t in range(steps):
        for i, core in enumerate(cores):
            deliver(i, core.on_observation(observation(t, features[t, i], graph[i]), time.time()))
        for i, core in enumerate(cores):
            sends = core.poll()
            if core.pending is not None:
                raise RuntimeError(f"agent {i} did not act at step {t}")
            deliver(i, sends)
    return (time.process_time() - began) / (steps * n) * 1e6, actions_of(last)


def floor(model: Path, n: int, steps: int, features: np.ndarray) -> tuple[float, np.ndarray]:
    """:func:`ours` for n work-floor controllers."""
    controllers = [Controller(str(model), i) for i in range(n)]
    graph = neighbours_of(n, 0)
    outgoing = [c.outgoing(0, len(graph[i])) for i, c in enumerate(controllers)]
    last: list[bytes] = [b""] * n
    began = time.process_time()
    for t in range(steps):
        for i in range(n):
            for j, c in enumerate(controllers):
                if j != i:
                    c.hold(Controller.aggregate(outgoing[i]))
        for i, c in enumerate(controllers):
            last[i], outgoing[i] = c.act(c.observation(observation(t, features[t, i], graph[i])))
    return (time.process_time() - began) / (steps * n) * 1e6, actions_of(last)


def main() -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--agents", type=int, default=10)
    parser.add_argument("--steps", type=int, default=600)
    parser.add_argument("--rounds", type=int, default=5)
    args = parser.parse_args()
    from swarm_runtime.cli import main as swarm_main

    with tempfile.TemporaryDirectory() as tmp:
        model = Path(tmp) / "model.safetensors"
        swarm_main(["model", "init", "--task", "flocking", "--out", str(model)])
        size = load_weights(model).config.input_features
        features = np.random.default_rng(0).normal(size=(args.steps, args.agents, size))
        runs: dict[str, list[float]] = {"ours": [], "floor": []}
        for _ in range(args.rounds):
            ours_us, ours_actions = ours(model, args.agents, args.steps, features)
            floor_us, floor_actions = floor(model, args.agents, args.steps, features)
            # The same work on both sides: the same final actions, or the comparison means nothing.
            if not np.allclose(ours_actions, floor_actions, rtol=0.0, atol=1e-9):
                raise SystemExit(f"ours and the floor act differently: {ours_actions} vs {floor_actions}")
            runs["ours"].append(ours_us)
            runs["floor"].append(floor_us)
            print(f"ours {runs['ours'][-1]:.1f} µs, floor {runs['floor'][-1]:.1f} µs", flush=True)
    o, f = statistics.median(runs["ours"]), statistics.median(runs["floor"])
    result = {
        "command": "python benchmarks/bench_agent_core.py " + " ".join(sys.argv[1:]),
        "agents": args.agents,
        "steps": args.steps,
        "rounds": args.rounds,
        "ours_us_per_agent_step": o,
        "floor_us_per_agent_step": f,
        "ours_over_floor": o / f,
        "paired_ratios": [a / b for a, b in zip(runs["ours"], runs["floor"], strict=True)],
        "runs": runs,
    }
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "agent_core.json").write_text(json.dumps(result, indent=2) + "\n")
    print(f"CPU per agent and step: ours {o:.1f} µs, floor {f:.1f} µs ({o / f:.2f}x)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
