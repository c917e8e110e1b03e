"""Message keys (comm/auth.py): tags that bind a payload to its key expression and its sender."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from swarm_runtime.comm.auth import (
    KEY_ENV,
    TAG_BYTES,
    Key,
    TeamKeys,
    key_from_environment,
    open_broadcast,
    read_key_file,
    with_key,
    worker_key,
    write_key_file,
)
from swarm_runtime.comm.messages import DecodeError

KEY_EXPR = "swarm/r/data/act/1"


def test_a_sealed_payload_opens_only_with_its_key_on_its_key_expression() -> None:
    key = Key.generate()
    sealed = key.seal(KEY_EXPR, b"payload")
    assert len(sealed) == len(b"payload") + TAG_BYTES
    assert key.open(KEY_EXPR, sealed) == b"payload"
    for other_key, expr, data in (
        (Key.generate(), KEY_EXPR, sealed),  # another identity's key
        (key, "swarm/r/data/act/2", sealed),  # moved to another key expression
        (key, KEY_EXPR, b"Payload" + sealed[7:]),  # the payload changed
        (key, KEY_EXPR, sealed[:-1]),  # the tag cut
        (key, KEY_EXPR, b"short"),  # shorter than a tag
        (key, KEY_EXPR, b"payload"),  # no tag at all
    ):
        with pytest.raises(DecodeError, match="unauthenticated"):
            other_key.open(expr, data)


def test_derived_keys_are_fixed_by_their_parent_and_label_and_differ_between_labels() -> None:
    root = Key.from_hex("11" * 32)
    assert root.derive("agent/1").hex() == Key.from_hex("11" * 32).derive("agent/1").hex()
    assert len({root.derive(label).hex() for label in ("agent/1", "agent/2", "worker/1")}) == 3
    assert TeamKeys(root).agent(3).hex() == root.derive("agent/3").hex()
    assert worker_key(root, "w").hex() == root.derive("worker/w").hex()
    assert "11" not in repr(root)  # a key never prints its secret


def test_a_broadcast_carries_one_tag_per_agent_and_each_opens_only_its_own() -> None:
    team = TeamKeys(Key.generate())
    sealed = team.broadcast("swarm/r/ctl/reset", b"reset", recipients=3)
    for agent in range(3):
        assert open_broadcast(team.agent(agent), agent, "swarm/r/ctl/reset", sealed) == b"reset"
    with pytest.raises(DecodeError):
        open_broadcast(team.agent(0), 1, "swarm/r/ctl/reset", sealed)  # agent 1's tag, agent 0's key
    with pytest.raises(DecodeError, match="no tag"):
        open_broadcast(team.agent(3), 3, "swarm/r/ctl/reset", sealed)  # the boundary: 3 of 0..2
    with pytest.raises(DecodeError):
        open_broadcast(team.agent(0), 0, "swarm/r/ctl/stop", sealed)
    with pytest.raises(DecodeError):
        open_broadcast(team.agent(0), 0, "swarm/r/ctl/reset", b"x")
    with pytest.raises(ValueError):
        team.broadcast("k", b"", recipients=0)


def test_a_process_takes_its_key_from_a_file_or_the_environment_and_leaves_none_behind(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    key = Key.generate()
    monkeypatch.delenv(KEY_ENV, raising=False)
    assert key_from_environment() is None
    monkeypatch.setenv(KEY_ENV, key.hex())
    found = key_from_environment()
    assert found is not None and found.hex() == key.hex() and KEY_ENV not in os.environ
    path = tmp_path / "k" / "agent.msgkey"
    write_key_file(path, key)
    assert path.stat().st_mode & 0o777 == 0o600
    monkeypatch.setenv(KEY_ENV, Key.generate().hex())
    from_file = key_from_environment(path)  # the file wins, and the variable is gone all the same
    assert from_file is not None and from_file.hex() == key.hex() and KEY_ENV not in os.environ
    path.write_text("not hex")
    with pytest.raises(ValueError, match="not a key"):
        read_key_file(path)
    with pytest.raises(ValueError, match=r"[Nn]o such"):
        read_key_file(tmp_path / "missing")
    monkeypatch.setenv(KEY_ENV, "abc")
    with pytest.raises(ValueError, match=KEY_ENV):
        key_from_environment()
    env = with_key({"A": "1", KEY_ENV: "old"}, None)
    assert env == {"A": "1"}
    assert with_key(env, key)[KEY_ENV] == key.hex()


def test_a_team_member_s_message_opens_only_from_the_key_of_an_agent_of_the_team() -> None:
    team = TeamKeys(Key.generate())
    sealed = team.agent(2).seal("swarm/r/ctl/ack/2", b"ack")
    assert team.open_from(2, 3, "swarm/r/ctl/ack/2", sealed) == b"ack"
    for sender, size in ((None, 3), (3, 3), (-1, 3), (2, 2)):  # no agent, or outside the team
        with pytest.raises(DecodeError, match="sender_mismatch"):
            team.open_from(sender, size, "swarm/r/ctl/ack/2", sealed)
    with pytest.raises(DecodeError, match="unauthenticated"):
        team.open_from(1, 3, "swarm/r/ctl/ack/2", sealed)  # agent 1's key for agent 2's tag
