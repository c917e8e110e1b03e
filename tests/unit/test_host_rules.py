"""The launcher–host rules without a network (protocol/hosts.py), the placement check, and the
encryption of the secrets a launch hands a host."""

from __future__ import annotations

import pytest

from swarm_runtime.comm.auth import Key, host_key
from swarm_runtime.comm.messages import DecodeError, HostEventMsg, HostLaunchMsg, HostStopMsg
from swarm_runtime.nodes.host_launcher import Placement, check_placements
from swarm_runtime.protocol.hosts import DaemonLaunches, LaunchEvents, LaunchVerdict

NONCE = "a" * 32


def launch(nonce: str = NONCE, name: str = "run") -> HostLaunchMsg:
    return HostLaunchMsg(
        launch=name, nonce=nonce, config={}, model_sha256="0" * 64, sim=False, agents=[1], secrets=b""
    )


def test_a_launch_counts_with_the_current_nonce_while_nothing_runs_and_never_twice() -> None:
    daemon = DaemonLaunches(NONCE)
    assert daemon.on_launch(launch(nonce="b" * 32)) is LaunchVerdict.STALE  # a replay of another answer
    assert daemon.on_launch(launch()) is LaunchVerdict.START
    assert daemon.on_launch(launch()) is LaunchVerdict.BUSY  # the same launch again: nothing more
    daemon.finished("c" * 32)
    assert daemon.on_launch(launch()) is LaunchVerdict.STALE  # a recorded launch, replayed later
    assert daemon.on_launch(launch(nonce="c" * 32)) is LaunchVerdict.START


def test_a_stop_counts_only_for_the_running_launch_with_its_nonce() -> None:
    daemon = DaemonLaunches(NONCE)
    assert not daemon.obeys_stop(HostStopMsg(launch="run", nonce=NONCE, reason="x"))  # nothing runs
    daemon.on_launch(launch())
    assert not daemon.obeys_stop(HostStopMsg(launch="run", nonce="b" * 32, reason="x"))
    assert not daemon.obeys_stop(HostStopMsg(launch="other", nonce=NONCE, reason="x"))
    assert daemon.obeys_stop(HostStopMsg(launch="run", nonce=NONCE, reason="x"))


def event(seq: int, kind: str = "log", **changes: object) -> HostEventMsg:
    fields: dict[str, object] = {"launch": "run", "nonce": NONCE, "seq": seq, "process": "sim", "kind": kind}
    return HostEventMsg(**{**fields, **changes})  # type: ignore[arg-type]


def test_events_are_taken_in_sequence_for_the_launch_and_record_exits_and_done() -> None:
    events = LaunchEvents("run", NONCE)
    assert events.take(event(0))
    assert not events.take(event(0))  # replayed
    assert not events.take(event(2))  # out of order
    assert not events.take(event(1, nonce="b" * 32))  # another launch's
    assert not events.take(event(1, launch="other"))
    assert events.take(event(1, "log", code=7)) and events.exits == {}  # a log line is no exit
    assert events.take(event(2, "exit")) and events.exits == {}  # an exit without its code: none known
    assert events.take(event(3, "exit", code=5)) and events.exits == {"sim": 5}
    assert not events.finished
    assert events.take(event(4, "done", process="host")) and events.finished
    assert events.refused == 4
    lost = LaunchEvents("run", NONCE)
    lost.lost = True
    assert lost.finished and lost.done is None


def test_placements_run_the_sim_once_and_every_agent_once() -> None:
    check_placements([Placement("a", True, (0, 1)), Placement("b", False, (2,))], 3)
    with pytest.raises(ValueError, match="exactly one host runs the sim, not 0"):
        check_placements([Placement("a", False, (0, 1, 2))], 3)
    with pytest.raises(ValueError, match="exactly one host runs the sim, not 2"):
        check_placements([Placement("a", True, (0, 1)), Placement("b", True, (2,))], 3)
    with pytest.raises(ValueError, match=r"agents 0 … 2 once each, not \[0, 1, 1, 2\]"):
        check_placements([Placement("a", True, (0, 1)), Placement("b", False, (1, 2))], 3)
    with pytest.raises(ValueError, match=r"not \[0, 1\]"):
        check_placements([Placement("a", True, (0, 1))], 3)
    with pytest.raises(ValueError, match="named twice"):
        check_placements([Placement("a", True, (0, 1)), Placement("a", False, (2,))], 3)


def test_secrets_are_encrypted_for_one_host_and_its_key_expression() -> None:
    launcher = Key.generate()
    a, b = host_key(launcher, "a"), host_key(launcher, "b")
    sealed = a.encrypt("swarm/host/a/launch", b"agent keys")
    assert b"agent keys" not in sealed
    assert a.decrypt("swarm/host/a/launch", sealed) == b"agent keys"
    with pytest.raises(DecodeError, match="unauthenticated"):
        b.decrypt("swarm/host/a/launch", sealed)  # another host cannot read it
    with pytest.raises(DecodeError, match="unauthenticated"):
        a.decrypt("swarm/host/b/launch", sealed)  # nor can it be moved to another key
    with pytest.raises(DecodeError, match="unauthenticated"):
        a.decrypt("swarm/host/a/launch", sealed[:-1] + bytes([sealed[-1] ^ 1]))
    assert host_key(launcher, "a").hex() == a.hex() and a.hex() != b.hex()


def bare_launch(**fields: object) -> HostLaunchMsg:
    return HostLaunchMsg(launch="r", nonce=NONCE, secrets=b"", **fields)  # type: ignore[arg-type]


def test_a_launch_is_a_run_or_workers_never_both_nor_half_of_one() -> None:
    run = {"config": {}, "model_sha256": "0" * 64}
    assert bare_launch(**run, sim=True).workers == []
    assert bare_launch(workers=["w0"], compute=True).config is None
    assert bare_launch(workers=["w0"], agents_max=3).agents_max == 3
    for wrong, said in [
        ({}, "carries its config and its model's hash"),
        ({"config": {}}, "carries its config and its model's hash"),
        ({**run, "workers": ["w0"], "compute": True}, "carries no run"),
        ({"config": {}, "workers": ["w0"], "compute": True}, "carries no run"),
        ({"workers": ["w0"], "compute": True, "sim": True}, "starts no sim or agent"),
        ({"workers": ["w0"], "compute": True, "agents": [1]}, "starts no sim or agent"),
        ({"workers": ["w0"]}, "at least one agent"),
    ]:
        with pytest.raises(ValueError, match=said):
            bare_launch(**wrong)
    # and on the wire: a daemon decodes a half launch as invalid, never as a run without a model
    import msgspec

    from swarm_runtime.comm.messages import PROTOCOL_VERSION, decode

    half = {
        "type": "host_launch",
        "v": PROTOCOL_VERSION,
        "launch": "r",
        "nonce": "n",
        "secrets": b"",
        "config": {},
    }
    with pytest.raises(DecodeError, match="invalid_fields"):
        decode(msgspec.msgpack.encode(half), HostLaunchMsg)


def test_a_placement_of_a_host_map_keeps_its_workers() -> None:
    from swarm_runtime.deploy.plan import HostMap
    from swarm_runtime.nodes.host_launcher import HostWorkers, placements_of

    hostmap = HostMap.model_validate(
        {"run_id": "r", "hosts": [{"name": "a", "address": "127.0.0.1", "coordinator": True},
                                  {"name": "b", "address": "127.0.0.2", "workers": ["b0", "b1"]}]}
    )  # fmt: skip
    assert placements_of(hostmap) == [Placement("a", False, ()), Placement("b", False, (), ("b0", "b1"))]
    with pytest.raises(ValueError, match="no host of the map names a worker"):
        HostWorkers([Placement("a", False, ())], "r", Key.generate(), None, None, None, True, 0)  # type: ignore[arg-type]
