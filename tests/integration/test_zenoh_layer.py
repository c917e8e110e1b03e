"""The Zenoh layer on real sessions over loopback: router, typed messages, liveliness, config."""

from __future__ import annotations

import queue
import time
from pathlib import Path

import pytest
import zenoh

from swarm_runtime import exit_codes
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import ObservationMsg, decode, encode
from swarm_runtime.comm.session import ZenohOptions, ZenohSetupError, build_config, open_session
from swarm_runtime.supervise.launcher import ProcessGroup, free_port, start_router

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture
def router_endpoint() -> object:
    group = ProcessGroup()
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = start_router(group, endpoint)
    try:
        yield endpoint
    finally:
        group.shutdown(grace=2.0)
        assert router.process.returncode == 0  # SIGTERM → clean exit


def test_typed_messages_cross_a_router(router_endpoint: str) -> None:
    keys = RunKeys("itest")
    received: queue.Queue[bytes] = queue.Queue()
    with (
        open_session(ZenohOptions(connect=(router_endpoint,))) as a,
        open_session(ZenohOptions(connect=(router_endpoint,))) as b,
    ):
        sub = b.declare_subscriber(keys.observation(1), lambda s: received.put(s.payload.to_bytes()))
        token = b.liveliness().declare_token(keys.alive_agent(1))
        # b's token is visible to a once its declarations reached the router: then a's put reaches b.
        # The declaration travels asynchronously, so ask until it shows or the deadline passes.
        deadline = time.monotonic() + 10.0
        while not list(a.liveliness().get(keys.alive_agents, timeout=1.0)):
            assert time.monotonic() < deadline, "b's liveliness token never reached the router"
        msg = ObservationMsg(step=0, features=[1.0] * 10, neighbours=[0], distances=[0.7], sent_at=0.0)
        a.put(keys.observation(1), encode(msg))
        assert decode(received.get(timeout=10), ObservationMsg) == msg
        token.undeclare()
        sub.undeclare()


def test_liveliness_reports_departure(router_endpoint: str) -> None:
    keys = RunKeys("itest2")
    events: queue.Queue[tuple[str, bool]] = queue.Queue()
    with open_session(ZenohOptions(connect=(router_endpoint,))) as watcher:
        sub = watcher.liveliness().declare_subscriber(
            keys.alive_agents,
            lambda s: events.put((str(s.key_expr), s.kind == zenoh.SampleKind.PUT)),
            history=True,
        )
        with open_session(ZenohOptions(connect=(router_endpoint,))) as agent:
            agent.liveliness().declare_token(keys.alive_agent(4))
            assert events.get(timeout=10) == (keys.alive_agent(4), True)
        assert events.get(timeout=10) == (keys.alive_agent(4), False)  # session closed → token gone
        sub.undeclare()


def test_config_turns_scouting_and_shared_memory_off_and_applies_flags(tmp_path: Path) -> None:
    config = build_config(ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7999",)))
    assert config.get_json("scouting/multicast/enabled") == "false"
    assert config.get_json("transport/shared_memory/enabled") == "false"
    assert "tcp/127.0.0.1:7999" in config.get_json("connect/endpoints")
    custom = tmp_path / "z.json5"
    custom.write_text(
        "{ scouting: { multicast: { enabled: true } }, transport: { shared_memory: { enabled: true } } }"
    )
    config = build_config(ZenohOptions(mode="peer", config_file=custom))
    assert config.get_json("scouting/multicast/enabled") == "true"  # the file wins where it speaks
    assert config.get_json("transport/shared_memory/enabled") == "true"
    with pytest.raises(ZenohSetupError, match=r"missing\.json5: no such file") as bad:
        build_config(ZenohOptions(config_file=tmp_path / "missing.json5"))
    assert bad.value.exit_code == exit_codes.BAD_INPUT  # a bad config is the user's input
    port = free_port()  # nothing listens there
    with (
        pytest.raises(ZenohSetupError) as gone,
        open_session(ZenohOptions(connect=(f"tcp/127.0.0.1:{port}",))),
    ):
        pass
    assert gone.value.unreachable and gone.value.exit_code == exit_codes.NOT_READY


def test_links_outlive_a_router_busy_for_longer_than_zenohs_default_lease(tmp_path: Path) -> None:
    for mode in ("router", "client"):
        config = build_config(ZenohOptions(mode=mode, connect=("tcp/127.0.0.1:7999",)))
        assert config.get_json("transport/link/tx/lease") == "30000"
        assert config.get_json("routing/interests/timeout") == "30000"
    assert zenoh.Config().get_json("transport/link/tx/lease") == "10000"  # what it replaces
    custom = tmp_path / "z.json5"  # a deploy plan's file sets its own lease: the file wins
    custom.write_text(
        "{ transport: { link: { tx: { lease: 1000 } } }, routing: { interests: { timeout: 500 } } }"
    )
    mine = build_config(ZenohOptions(mode="client", config_file=custom))
    assert mine.get_json("transport/link/tx/lease") == "1000"
    assert mine.get_json("routing/interests/timeout") == "500"


def test_a_router_takes_a_whole_swarm_connecting_at_once(tmp_path: Path) -> None:
    router = build_config(ZenohOptions(mode="router", listen=("tcp/127.0.0.1:7999",)))
    assert router.get_json("transport/unicast/accept_pending") == "1000"
    default = zenoh.Config().get_json("transport/unicast/accept_pending")
    client = build_config(ZenohOptions(mode="client", connect=("tcp/127.0.0.1:7999",)))
    assert client.get_json("transport/unicast/accept_pending") == default != "1000"  # clients accept nobody
    custom = tmp_path / "z.json5"
    custom.write_text("{ transport: { unicast: { accept_pending: 7 } } }")
    mine = build_config(ZenohOptions(mode="router", config_file=custom))
    assert mine.get_json("transport/unicast/accept_pending") == "7"  # the file wins


def test_a_router_with_nothing_to_connect_to_opens_without_the_scouting_delay(tmp_path: Path) -> None:
    def delay(**options: object) -> str:
        return build_config(ZenohOptions(**options)).get_json("scouting/delay")

    default = zenoh.Config().get_json("scouting/delay")
    assert delay(mode="router", listen=("tcp/127.0.0.1:7999",)) == "0" != default
    # one that connects upstream (a spoke of a deployment), and every other mode, keep Zenoh's
    assert delay(mode="router", connect=("tcp/127.0.0.1:7999",)) == default
    assert delay(mode="client", connect=("tcp/127.0.0.1:7999",)) == default
    assert delay(mode="peer", listen=("tcp/127.0.0.1:7999",)) == default
    upstream = tmp_path / "spoke.json5"  # as is one whose file connects it
    upstream.write_text('{ connect: { endpoints: ["tcp/127.0.0.1:7999"] } }')
    assert delay(mode="router", config_file=upstream) == default
    own = tmp_path / "own.json5"  # and a file's own delay wins
    own.write_text("{ scouting: { delay: 250 } }")
    assert delay(mode="router", config_file=own) == "250"


def test_the_launchers_router_entry_refuses_a_bad_endpoint_as_swarm_router_does(
    capsys: pytest.CaptureFixture[str],
) -> None:
    from swarm_runtime.comm import router

    assert router.main(["--listen", "tcp/127.0.0.1:99999"]) == exit_codes.BAD_INPUT
    assert "a port 0 … 65535" in capsys.readouterr().err
