"""``swarm demo``: the main job on its embedded defaults.

Until the distributed runtime lands this runs the most complete pipeline
available in one process: the flocking expert and a GGNN controller (the shipped
sGGNN if present, else an untrained one) on the same 10-agent team, the GGNN
run by per-agent NumPy controllers with unit-delayed exchanges, and the
controller's certificate.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from swarm_runtime.model.numpy_ggnn import DelayedAgent
from swarm_runtime.model.weights import ModelWeights, load_weights, random_weights
from swarm_runtime.stability.certificate import certify
from swarm_runtime.tasks import get_task
from swarm_runtime.tasks.base import Array, WorldState

SHIPPED_MODEL = Path(__file__).resolve().parent.parent / "models" / "flocking_sggnn.safetensors"


def _agents_policy(weights: ModelWeights, num_agents: int):  # type: ignore[no-untyped-def]
    agents = [DelayedAgent(weights) for _ in range(num_agents)]

    def act(state: WorldState, observations: Array, adjacency: Array, t: int) -> Array:
        neighbours = [np.flatnonzero(adjacency[0, i]) for i in range(num_agents)]
        messages = [a.outgoing(len(neighbours[i])) for i, a in enumerate(agents)]
        return np.stack(
            [
                agents[i].step(observations[0, i], [messages[j] for j in neighbours[i]])
                for i in range(num_agents)
            ]
        )[None]

    return act


def run_demo(out: Path, json_output: bool, num_agents: int = 10, seed: int = 0) -> int:
    """Run the demo, print metrics; returns an exit code."""
    task = get_task("flocking")
    if SHIPPED_MODEL.is_file():
        weights, label = load_weights(SHIPPED_MODEL), f"shipped sGGNN ({SHIPPED_MODEL.name})"
    else:
        weights, label = random_weights(task.default_architecture(), seed=seed), "untrained GGNN"
    initial = task.sample_initial_states(num_agents, 1, np.random.default_rng(seed))
    results = {
        "expert": task.metrics(task.rollout(initial, task.expert_policy(), record_expert=False))[0],
        "ggnn": task.metrics(task.rollout(initial, _agents_policy(weights, num_agents), record_expert=False))[
            0
        ],
        "model": label,
        "certificate": certify(weights).summary(),
    }
    out.mkdir(parents=True, exist_ok=True)
    (out / "demo.json").write_text(json.dumps(results, indent=2))
    if json_output:
        print(json.dumps(results))
    else:
        print(f"flocking, {num_agents} agents, model: {label}")
        for who in ("expert", "ggnn"):
            m = results[who]
            assert isinstance(m, dict)
            print(
                f"  {who:>6}: flocking error {m['flocking_error']:.3f} m²/s², "
                f"leader error {m['leader_error']:.3f}, failure {m['failure']}"
            )
        print(f"  certified δISS: {results['certificate']['diss']}")  # type: ignore[index]
        print(f"results written to {out / 'demo.json'}")
    return 0
