"""Agents on a host without the model file get the weights from the sim, chunked and hash-checked."""

from __future__ import annotations

import json
from pathlib import Path

from swarm_runtime import exit_codes
from swarm_runtime.config import dump_yaml_config
from tests.system.conftest import run_config


def test_agents_without_the_model_file_fetch_the_weights_from_the_sim(
    swarm_factory, model_file: Path
) -> None:  # type: ignore[no-untyped-def]
    config = run_config(model_file, agents=2, steps=30, run_id="fetch")
    swarm = swarm_factory(config)
    # the agents' copy of the run config names a path this "host" does not have
    agents_yaml = swarm.folder / "agents.yaml"
    elsewhere = config.replace(model=str(swarm.folder / "elsewhere.safetensors"))
    agents_yaml.write_text(dump_yaml_config(elsewhere))
    swarm.start_sim()
    sim_yaml = swarm.config_path
    swarm.config_path = agents_yaml
    try:
        for i in range(2):
            swarm.start_agent(i)
    finally:
        swarm.config_path = sim_yaml
    assert swarm.sim is not None
    assert swarm.sim.process.wait(timeout=120) == exit_codes.OK
    messages = json.loads((swarm.folder / "messages.json").read_text())
    assert [messages["per_agent"][str(i)].get("weights_fetched") for i in range(2)] == [1, 1]
    metrics = json.loads((swarm.folder / "metrics.json").read_text())
    assert metrics["status"] == "finished" and metrics["certificate_reported"]["agents"] == 2
