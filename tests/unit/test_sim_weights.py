"""The sim serves each weights version's current bytes, and only the latest two versions."""

from __future__ import annotations

from swarm_runtime.comm.blobs import sha256
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.session import ZenohOptions
from swarm_runtime.nodes.sim import SimCore
from tests.unit.fake_session import RecordingSession


def test_a_version_re_served_with_other_bytes_replaces_the_old_copy() -> None:
    core = SimCore(RunKeys("w"), 2, ZenohOptions())
    session = RecordingSession()
    core.serve_weights(session, 1, b"first")  # type: ignore[arg-type]
    core.serve_weights(session, 1, b"first")  # type: ignore[arg-type]
    assert core.weights_served == {1: sha256(b"first")}
    assert len(session.live) == 1 and len(session.ever) == 1  # same bytes: kept, not declared again
    core.serve_weights(session, 1, b"second")  # type: ignore[arg-type]
    assert core.weights_served == {1: sha256(b"second")}
    assert len(session.live) == 1 and len(session.ever) == 2  # replaced, not doubled
    core.serve_weights(session, 2, b"v2")  # type: ignore[arg-type]
    core.serve_weights(session, 3, b"v3")  # type: ignore[arg-type]
    assert sorted(core.weights_served) == [2, 3] and len(session.live) == 2
    core.close_weight_servers()
    assert session.live == [] and core.weights_served == {}
