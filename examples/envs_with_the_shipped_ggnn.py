"""Step the PettingZoo and Gymnasium environments with the shipped flocking sGGNN; trains nothing.

1. ``SwarmParallelEnv``: every agent runs its own NumPy GGNN (``DelayedAgent``, what an agent
   process runs) and exchanges its aggregates only with the neighbours ``info`` names: the
   environment is the simulation server, the loop below the network.
2. ``ControlledAgentVectorEnv``: B teams in one batch, the GGNN flying the followers, and the
   leader's action taken from the expert the environment offers in ``info`` (a stand-in for
   the policy you would train).

Run: python examples/envs_with_the_shipped_ggnn.py [--agents 10] [--teams 4] [--seed 0]
"""

from __future__ import annotations

import argparse
from importlib.resources import files
from pathlib import Path

import numpy as np

from swarm_runtime.envs import ControlledAgentVectorEnv, SwarmParallelEnv, ggnn_team
from swarm_runtime.model.numpy_ggnn import DelayedAgent
from swarm_runtime.model.weights import load_weights

SHIPPED = Path(str(files("swarm_runtime") / "assets" / "flocking_sggnn.safetensors"))


def run_parallel(model: Path, agents: int, seed: int, duration: float | None) -> dict[str, float | bool]:
    """One team, one NumPy GGNN per agent; returns the task's metrics of the episode."""
    config = {"duration": duration} if duration else None
    env = SwarmParallelEnv("flocking", agents, task_config=config, expert=False)
    weights = load_weights(model)
    env.task.check_weights(weights)
    controllers = {name: DelayedAgent(weights) for name in env.possible_agents}
    observations, infos = env.reset(seed=seed)
    metrics: dict[str, float | bool] = {}
    while env.agents:
        # The unit-delayed exchange: what each agent publishes at a step is its taps of the last.
        sent = {
            name: controllers[name].outgoing(degree=len(infos[name]["neighbours"]))
            for name in env.agents
        }
        actions = {
            name: controllers[name].step(
                observations[name], [sent[env.possible_agents[j]] for j in infos[name]["neighbours"]]
            )
            for name in env.agents
        }
        observations, _rewards, _terminated, _truncated, infos = env.step(actions)
        metrics = next(iter(infos.values())).get("metrics", metrics)
    env.close()
    return metrics


def run_vector(
    model: Path, teams: int, agents: int, seed: int, duration: float | None
) -> list[dict[str, float | bool]]:
    """B teams: the GGNN flies the followers, the expert (from ``info``) the leader."""
    config = {"duration": duration} if duration else None
    env = ControlledAgentVectorEnv(
        "flocking", teams, agents, task_config=config, team=ggnn_team(load_weights(model))
    )
    _observations, info = env.reset(seed=seed)
    returns = np.zeros(teams)
    while True:
        _observations, rewards, _terminated, truncated, info = env.step(info["expert_action"])
        returns += rewards
        if truncated.all():
            break
    env.close()
    print(f"  leader's return per team: {np.array2string(returns, precision=1)}")
    return list(info["metrics"])


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--model", type=Path, default=SHIPPED, help="a flocking GGNN (.safetensors)")
    parser.add_argument("--agents", type=int, default=10)
    parser.add_argument("--teams", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--duration", type=float, default=None, help="episode length [s] (task default)")
    args = parser.parse_args(argv)
    print(f"PettingZoo, {args.agents} agents, one NumPy GGNN each:")
    m = run_parallel(args.model, args.agents, args.seed, args.duration)
    print(f"  flocking error {float(m['flocking_error']):.3f} m²/s², failure {m['failure']}")
    print(f"Gymnasium vector env, {args.teams} teams, the expert leading a GGNN team:")
    for k, record in enumerate(run_vector(args.model, args.teams, args.agents, args.seed, args.duration)):
        error = float(record["flocking_error"])
        print(f"  team {k}: flocking error {error:.3f}, failure {record['failure']}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
