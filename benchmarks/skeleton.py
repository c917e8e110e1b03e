"""The floor for the runtime: a bare zenoh-python lockstep exchange with its message pattern.

One coordinator process and N agent processes, clients of one router, on the runtime's keys
(``swarm/skel/data/obs/{i}``, ``…/agg/{i}``, ``…/act/{i}``, ``…/ctl/…``) and with its sizes.
Per step the coordinator sends each agent an observation-sized message naming its neighbours;
each agent waits for the aggregates of its neighbours for that step (one wildcard subscription,
as the runtime has), answers with an action, and *then* publishes its aggregate for the next
step, as the runtime does (its aggregate for t + 1 is ready once it has acted at t), so the
aggregate exchange overlaps the coordinator's turn instead of sitting on the critical path.
The coordinator waits for every action. Both act inside the Zenoh callback that completes a
step, so no step waits for a thread to wake (the runtime wakes its main loop once per step;
handing every message to a main thread made the skeleton slower than that, so not a floor).
msgpack only: no validation, no GGNN, no impairment, no recording. The transport is the
runtime's own (``swarm_runtime.comm.session``): TCP without shared memory, batched (not
express), blocking, observations and actions at interactive priority.

ROUTING is the runtime's ``aggregate_routing`` (``auto`` resolved by the same rule): broadcast
(one put on ``agg/{i}``, every agent subscribed to ``agg/*``) or addressed (one put per
neighbour on ``agg/{i}/{j}``, each agent subscribed to ``agg/*/{j}``; the graph is fixed, so
the candidates are the neighbours, the fewest any addressed scheme can send).

With a MODEL (a safetensors file) the skeleton also does the work a run cannot do without,
and nothing else: the *work floor*. Every message is the runtime's own, decoded and validated
by its msgspec definition; each agent steps the NumPy GGNN (``DelayedAgent``) with the taps of
its neighbours and sends its real action and taps; the coordinator steps the flocking world
(graph, features, dynamics) from the actions and sends real observations. No freshness rules,
impairment, counters, ages, recording or watchdogs: what the runtime spends beyond this floor
is its protocol's bookkeeping, what this floor spends beyond the bare one is the work itself.

    python benchmarks/skeleton.py coordinator ENDPOINT N STEPS [ROUTING [MODEL]]
    python benchmarks/skeleton.py agent ENDPOINT N ID [ROUTING [MODEL]]
"""

from __future__ import annotations

import json
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from swarm_runtime.comm.keys import RunKeys
from swarm_runtime.run_config import ADDRESSED_FROM_AGENTS

KEYS = RunKeys("skel")

AGG_BYTES = 8 * 2 * (50 + 128 + 50)  # taps 0..K-1 (K=2) of x, u and the output input, float64


def open_client(endpoint: str) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
    conf.insert_json5("scouting/multicast/enabled", "false")
    # The same transport as the runtime's sessions (swarm_runtime.comm.session): TCP, no
    # shared memory, so the comparison measures our own overhead and nothing else.
    conf.insert_json5("transport/shared_memory/enabled", "false")
    return zenoh.open(conf)


def addressed(n: int, routing: str) -> bool:
    """The runtime's rule (RunConfig.addressed), without building a RunConfig."""
    return routing == "addressed" or (routing == "auto" and n > ADDRESSED_FROM_AGENTS)


def neighbours_of(n: int, step: int) -> list[list[int]]:
    """A fixed random geometric graph (as a team of the flocking task at R = 4 m would give)."""
    rng = np.random.default_rng(0)
    pos = rng.uniform(0, 2.0 * np.sqrt(n), (n, 2))
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)
    return [[int(j) for j in np.flatnonzero((d[i] <= 4.0) & (np.arange(n) != i))] for i in range(n)]


class World:
    """The work floor's world: the flocking task's state, stepped from the agents' actions."""

    def __init__(self, n: int) -> None:
        from swarm_runtime.tasks import task_with_overrides

        self.task = task_with_overrides("flocking", {})
        self.state = self.task.sample_initial_states(n, 1, np.random.default_rng(0))
        self.control = np.zeros((1, n, 2))

    def observations(self, t: int) -> list[bytes]:
        """Step t's observation of every agent (the sim's fields, encoded as the sim encodes them)."""
        from swarm_runtime.comm.messages import ObservationMsg, encode_fields

        adjacency = self.task.adjacency(self.state)[0]
        features = self.task.observations(self.state)[0]
        positions = self.state.positions[0]
        lengths = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
        now = time.time()
        out = []
        for i in range(len(adjacency)):
            nbr = np.flatnonzero(adjacency[i])
            out.append(
                encode_fields(
                    ObservationMsg,
                    step=t,
                    features=features[i].tolist(),
                    neighbours=nbr.tolist(),
                    distances=lengths[i, nbr].tolist(),
                    sent_at=now,
                )
            )
        return out

    def act(self, payload: bytes, step: int) -> bool:
        """Validate one action and keep it if it is for ``step``."""
        from swarm_runtime.comm.messages import ActionMsg, decode

        msg = decode(payload, ActionMsg)
        if msg.step != step:
            return False
        self.control[0, msg.agent] = msg.action
        return True

    def step(self) -> None:
        self.state = self.task.step(self.state, self.control)


def coordinator(endpoint: str, n: int, steps: int, model: str | None = None) -> None:
    """Sends step t's observations once every action of t − 1 is in, from the callback that took
    the last one: no hand-over to another thread on the step's critical path."""
    lock = threading.Lock()
    done = threading.Event()
    alive = threading.Semaphore(0)
    progress = {"step": 0, "got": 0}
    nbrs = neighbours_of(n, 0)
    world = World(n) if model else None
    with open_client(endpoint) as s:
        pubs = [
            s.declare_publisher(
                KEYS.observation(i),
                express=False,
                congestion_control=zenoh.CongestionControl.BLOCK,
                priority=zenoh.Priority.INTERACTIVE_HIGH,
            )
            for i in range(n)
        ]

        def send(t: int) -> None:
            if world is not None:
                if t > 0:
                    world.step()
                for i, payload in enumerate(world.observations(t)):
                    pubs[i].put(payload)
                return
            for i in range(n):
                pubs[i].put(
                    msgpack.packb(
                        {
                            "step": t,
                            "features": [0.1] * 10,
                            "neighbours": nbrs[i],
                            "distances": [1.0] * len(nbrs[i]),
                            "sent_at": time.time(),
                        }
                    )
                )

        def on_action(sample: zenoh.Sample) -> None:
            payload = sample.payload.to_bytes()
            with lock:
                if world is not None:
                    if not world.act(payload, progress["step"]):
                        return
                elif msgpack.unpackb(payload)["step"] != progress["step"]:
                    return
                progress["got"] += 1
                if progress["got"] < n:
                    return
                progress["step"], progress["got"] = progress["step"] + 1, 0
                t = progress["step"]
            if t < steps:
                send(t)
            else:
                done.set()

        sub = s.declare_subscriber(KEYS.actions, on_action)
        live = s.liveliness().declare_subscriber(KEYS.alive_agents, lambda _: alive.release(), history=True)
        for _ in range(n):
            if not alive.acquire(timeout=120):
                raise SystemExit("skeleton: agents not ready")
        start = time.perf_counter()
        send(0)
        if not done.wait(timeout=600):
            raise SystemExit("skeleton: the run stalled")
        elapsed = time.perf_counter() - start
        s.put(KEYS.stop, b"stop")
        if world is not None:  # to check that the floor did the runtime's work (tests/system)
            world.step()  # with the last step's actions, as the sim ends
            print("positions", json.dumps(world.state.positions[0].tolist()))
        print(f"{steps / elapsed:.3f}")
        sub.undeclare()
        live.undeclare()


class Controller:
    """The work floor's agent: the runtime's messages, validated, and its NumPy GGNN."""

    def __init__(self, model: str, me: int) -> None:
        from swarm_runtime.model.numpy_ggnn import DelayedAgent
        from swarm_runtime.model.weights import load_weights

        self.me = me
        self.agent = DelayedAgent(load_weights(model))
        self.held: dict[int, dict[int, tuple[list[bytes], int]]] = {}
        """Step → sender → (taps, degree)."""

    def observation(self, payload: bytes) -> dict[str, Any]:
        from swarm_runtime.comm.messages import ObservationMsg, decode

        msg = decode(payload, ObservationMsg)
        return {"step": msg.step, "neighbours": msg.neighbours, "features": msg.features}

    @staticmethod
    def aggregate(payload: bytes) -> Any:
        """Validate one aggregate (an ``AggregateMsg``)."""
        from swarm_runtime.comm.messages import AggregateMsg, decode

        return decode(payload, AggregateMsg)

    def hold(self, msg: Any) -> dict[str, Any]:
        """Hold an aggregate's taps (with the agent's lock held)."""
        self.held.setdefault(msg.step, {})[msg.sender] = (msg.taps, msg.degree)
        return {"step": msg.step, "sender": msg.sender}

    def act(self, obs: dict[str, Any]) -> tuple[bytes, bytes]:
        """Step the GGNN with the neighbours' taps; the action and the taps for the next step."""
        from swarm_runtime.comm.messages import ActionMsg, encode_fields

        t, used = obs["step"], sorted(obs["neighbours"])
        held = self.held.pop(t, {})
        for old in [s for s in self.held if s < t]:
            del self.held[old]
        rows = b"".join(b"".join(held[j][0]) for j in used)
        taps = np.frombuffer(rows, dtype="<f8").reshape(len(used), self.agent.packed_size)
        degrees = np.array([held[j][1] for j in used], dtype=np.float64)
        action = self.agent.step_packed(np.asarray(obs["features"]), taps, degrees)
        payload = encode_fields(
            ActionMsg, step=t, agent=self.me, action=action.tolist(), heard=len(used), expected=len(used),
            ages=[0] * len(used),
        )  # fmt: skip
        return payload, self.outgoing(t + 1, len(used))

    def outgoing(self, step: int, degree: int) -> bytes:
        from swarm_runtime.comm.messages import AggregateMsg, array_to_bytes, encode_fields

        packed = self.agent.outgoing_packed()
        taps = [array_to_bytes(packed[sl]) for sl in self.agent.signal_slices]
        return encode_fields(
            AggregateMsg, step=step, sender=self.me, degree=degree, taps=taps, sent_at=time.time()
        )


def agent(endpoint: str, n: int, me: int, routing: str = "auto", model: str | None = None) -> None:
    """Acts from the callback that completes a step (its observation, or the last awaited
    aggregate), then sends the next step's aggregate: the fewest wake-ups a step can take."""
    payload = b"\x00" * AGG_BYTES
    if model and addressed(n, routing):
        print("skeleton: the work floor sends on the broadcast keys only (the graph moves)", file=sys.stderr)
        raise SystemExit(2)  # a usage error, as argparse exits
    work = Controller(model, me) if model else None
    to_each = addressed(n, routing)
    lock = threading.Lock()
    stop = threading.Event()
    heard: dict[int, set[int]] = {}
    current: dict[str, Any] = {"obs": None, "need": set(), "started": False}
    with open_client(endpoint) as s:
        receivers: list[int | None] = list(neighbours_of(n, 0)[me]) if to_each else [None]
        aggs = [
            s.declare_publisher(
                KEYS.aggregate(me) if j is None else KEYS.aggregate_to(me, j),
                express=False,
                congestion_control=zenoh.CongestionControl.BLOCK,
            )
            for j in receivers
        ]
        act = s.declare_publisher(
            KEYS.action(me),
            express=False,
            congestion_control=zenoh.CongestionControl.BLOCK,
            priority=zenoh.Priority.INTERACTIVE_HIGH,
        )

        def publish_aggregate(step: int, degree: int, message: bytes | None = None) -> None:
            if message is None:
                message = msgpack.packb(
                    {"step": step, "sender": me, "degree": degree, "taps": [payload], "sent_at": time.time()}
                )
            for agg in aggs:
                agg.put(message)

        def ready_step() -> tuple[int, int] | None:
            """With the lock held: the step to act on now, if all its aggregates are in."""
            obs = current["obs"]
            if obs is None or not current["need"] <= heard.get(obs["step"], set()):
                return None
            heard.pop(obs["step"], None)
            current["obs"] = None
            return obs["step"], len(current["need"])

        def act_on(ready: tuple[int, int] | None, obs: dict[str, Any] | None = None) -> None:
            if ready is None:
                return
            t, degree = ready
            if work is not None:
                assert obs is not None
                with lock:  # the held taps are shared with the other callback thread
                    action, next_aggregate = work.act(obs)
                act.put(action)
                publish_aggregate(t + 1, degree, next_aggregate)
                return
            act.put(
                msgpack.packb(
                    {"step": t, "agent": me, "action": [0.0, 0.0], "heard": degree, "expected": degree}
                )
            )
            publish_aggregate(t + 1, degree)  # off the critical path, as the runtime sends it

        def on_observation(sample: zenoh.Sample) -> None:
            raw = sample.payload.to_bytes()
            obs = work.observation(raw) if work is not None else msgpack.unpackb(raw)
            with lock:
                first = not current["started"]
                current.update(obs=obs, need=set(obs["neighbours"]), started=True)
            if first:  # nothing was sent before the first step: its aggregate goes now
                degree = len(obs["neighbours"])
                publish_aggregate(obs["step"], degree, work.outgoing(obs["step"], degree) if work else None)
            with lock:
                ready = ready_step()
            act_on(ready, obs)

        def on_aggregate(sample: zenoh.Sample) -> None:
            raw = sample.payload.to_bytes()
            msg = Controller.aggregate(raw) if work is not None else msgpack.unpackb(raw)
            with lock:
                if work is not None:
                    msg = work.hold(msg)
                heard.setdefault(msg["step"], set()).add(msg["sender"])
                obs = current["obs"]
                ready = ready_step()
            act_on(ready, obs)

        subs = [
            s.declare_subscriber(KEYS.observation(me), on_observation),
            s.declare_subscriber(KEYS.aggregates_to(me) if to_each else KEYS.aggregates, on_aggregate),
            s.declare_subscriber(KEYS.stop, lambda _: stop.set()),
        ]
        token = s.liveliness().declare_token(KEYS.alive_agent(me))
        stop.wait()
        token.undeclare()
        for sub in subs:
            sub.undeclare()
        # The publishers close with the session: a callback still under way may be putting on one,
        # and undeclaring it here meanwhile fails ("Already borrowed").


if __name__ == "__main__":
    from swarm_runtime.supervise.lifeline import watch_parent

    watch_parent()  # ends with its launcher, as the runtime's processes do (and with their thread)
    role, endpoint = sys.argv[1], sys.argv[2]
    routing = sys.argv[5] if len(sys.argv) > 5 else "auto"
    model = sys.argv[6] if len(sys.argv) > 6 else None
    if role == "coordinator":
        coordinator(endpoint, int(sys.argv[3]), int(sys.argv[4]), model)
    else:
        agent(endpoint, int(sys.argv[3]), int(sys.argv[4]), routing, model)
