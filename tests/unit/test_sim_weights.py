"""The sim serves each weights version's current bytes, and only the latest two versions."""

from __future__ import annotations

from pathlib import Path

from swarm_runtime.comm.session import ZenohOptions
from swarm_runtime.model.weights import random_weights
from swarm_runtime.nodes.sim import SimServer
from swarm_runtime.run_config import RunConfig, RunMode
from swarm_runtime.tasks.flocking import paper_architecture
from tests.unit.fake_session import RecordingSession


def test_a_version_re_served_with_other_bytes_replaces_the_old_copy(tmp_path: Path) -> None:
    model = tmp_path / "m.safetensors"
    random_weights(paper_architecture(), seed=0).save(model)
    config = RunConfig(
        run_id="w", task="flocking", agents=2, model=str(model), mode=RunMode.LOCKSTEP, steps=5
    )
    sim = SimServer(config, ZenohOptions(), tmp_path / "out")
    session = RecordingSession()
    sim._serve_weights(session, 1, b"first")  # type: ignore[arg-type]
    first = sim._weight_servers[1]
    sim._serve_weights(session, 1, b"first")  # type: ignore[arg-type]
    assert sim._weight_servers[1] is first and len(session.live) == 1  # same bytes: kept
    sim._serve_weights(session, 1, b"second")  # type: ignore[arg-type]
    assert sim._weight_servers[1][0] != first[0] and len(session.live) == 1  # replaced, not doubled
    sim._serve_weights(session, 2, b"v2")  # type: ignore[arg-type]
    sim._serve_weights(session, 3, b"v3")  # type: ignore[arg-type]
    assert sorted(sim._weight_servers) == [2, 3] and len(session.live) == 2
    sim._close_weight_servers()
    assert session.live == [] and sim._weight_servers == {}
