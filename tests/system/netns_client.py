"""A client the two-host test runs inside one of its network namespaces (the test's own process
cannot reach addresses there).

``python -m tests.system.netns_client refused ENDPOINT``: exit 0 when a session without the
deployment's credentials is refused, 1 when it gets in.

``python -m tests.system.netns_client forge CONFIG RUN_ID AGENT VICTIM COUNT``: with agent
AGENT's own credentials, once the sim is up, put COUNT forged actions for VICTIM, COUNT STOPs
and COUNT malformed actions on its own key (the control: what the ACL grants arrives), and
declare a liveliness token of an agent that does not exist; exit 0 when done.

``python -m tests.system.netns_client watch CONFIG RUN_ID STEP``: exit 0 once the sim has sent
agent 0 the observation of step STEP (a point in the run to act at), 2 after 90 s without it.
"""

from __future__ import annotations

import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path

import zenoh

from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.comm.messages import (
    ActionMsg,
    DecodeError,
    ObservationMsg,
    StopMsg,
    decode,
    encode,
    encode_fields,
)
from swarm_runtime.comm.session import ZenohOptions, ZenohSetupError, open_session

FORGED_TOKEN_AGENT = 99
"""An agent id outside every team of the test: a sim that saw its token would count it."""


def refused(endpoint: str) -> int:
    try:
        with open_session(ZenohOptions(connect=(endpoint,))):
            return 1
    except ZenohSetupError:
        return 0


def forge(config: Path, run_id: str, agent: int, victim: int, count: int) -> int:
    keys = RunKeys(run_id)
    block = zenoh.CongestionControl.BLOCK
    with open_session(ZenohOptions(config_file=config)) as session:
        deadline = time.monotonic() + 90
        while not list(session.liveliness().get(keys.alive_sim, timeout=1.0)):
            if time.monotonic() > deadline:
                print("the sim never came up", file=sys.stderr)
                return 2
        fields = {"step": 10, "agent": victim, "action": [1.0, 1.0], "heard": 0, "expected": 0, "ages": []}
        token = session.liveliness().declare_token(keys.alive_agent(FORGED_TOKEN_AGENT))
        for _ in range(count):
            session.put(keys.action(victim), encode_fields(ActionMsg, **fields), congestion_control=block)
            session.put(keys.stop, encode(StopMsg(reason="forged")), congestion_control=block)
            session.put(keys.action(agent), b"not msgpack", congestion_control=block)
        time.sleep(1.0)  # the token stays up a while: long enough for a sim to see it, were it let through
        token.undeclare()
    return 0


def watch(config: Path, run_id: str, step: int) -> int:
    reached = threading.Event()

    def on_observation(sample: zenoh.Sample) -> None:
        try:
            if decode(sample.payload.to_bytes(), ObservationMsg).step >= step:
                reached.set()
        except DecodeError:
            pass

    with open_session(ZenohOptions(config_file=config)) as session:
        subscriber = session.declare_subscriber(RunKeys(run_id).observation(0), on_observation)
        try:
            return 0 if reached.wait(timeout=90) else 2
        finally:
            subscriber.undeclare()


def main(argv: Sequence[str]) -> int:
    if argv[:1] == ["refused"] and len(argv) == 2:
        return refused(argv[1])
    if argv[:1] == ["forge"] and len(argv) == 6:
        return forge(Path(argv[1]), argv[2], int(argv[3]), int(argv[4]), int(argv[5]))
    if argv[:1] == ["watch"] and len(argv) == 4:
        return watch(Path(argv[1]), argv[2], int(argv[3]))
    print(__doc__, file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
