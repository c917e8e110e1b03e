"""Every Zenoh key expression of the project, in one place.

All keys of one run live under ``swarm/{run_id}/``; control traffic (readiness,
RESET, STOP, reports, weights) is under ``…/ctl/`` and data traffic (observations,
aggregates, actions) under ``…/data/``, so routers and ACLs can treat them apart.

A trainer coordinator's workers share one router: worker ``w``'s swarm (its sim server
and agents) lives under ``swarm/{run_id}/worker/{w}/`` with the same layout, and the
coordinator's own traffic (worker registration, jobs, results, weights) under
``swarm/{run_id}/coord/``.
"""

from __future__ import annotations

import re
from collections.abc import Callable

ROOT = "swarm"
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_run_id(run_id: str) -> str:
    """A run id is a single key chunk: letters, digits, '-' and '_' only."""
    if not _RUN_ID.match(run_id):
        raise ValueError(f"run id {run_id!r} must be 1-64 characters of [A-Za-z0-9_-]")
    return run_id


def check_worker_id(worker: str) -> str:
    """A worker id is a single key chunk, like a run id."""
    if not _RUN_ID.match(worker):
        raise ValueError(f"worker id {worker!r} must be 1-64 characters of [A-Za-z0-9_-]")
    return worker


class RunKeys:
    """The key expressions of one swarm: a run's, or one worker's of a coordinator run."""

    def __init__(self, run_id: str, worker: str | None = None) -> None:
        self.run_id = check_run_id(run_id)
        self.worker = None if worker is None else check_worker_id(worker)
        self.prefix = f"{ROOT}/{run_id}" if worker is None else f"{ROOT}/{run_id}/worker/{worker}"

    # ---------------------------------------------------------------- control
    def alive_agent(self, agent: int) -> str:
        """Liveliness token of an agent process: present while it runs and is ready."""
        return f"{self.prefix}/ctl/alive/agent/{agent}"

    @property
    def alive_agents(self) -> str:
        return f"{self.prefix}/ctl/alive/agent/*"

    @property
    def alive_sim(self) -> str:
        """Liveliness token of the simulation server."""
        return f"{self.prefix}/ctl/alive/sim"

    @property
    def stop(self) -> str:
        """STOP messages from the simulation server or the launcher."""
        return f"{self.prefix}/ctl/stop"

    @property
    def reset(self) -> str:
        """RESET: an episode starts (sim → agents)."""
        return f"{self.prefix}/ctl/reset"

    def ack(self, agent: int) -> str:
        """An agent's answer to a RESET: ready with these weights, or refusing them."""
        return f"{self.prefix}/ctl/ack/{agent}"

    @property
    def acks(self) -> str:
        return f"{self.prefix}/ctl/ack/*"

    @property
    def end(self) -> str:
        """END of an episode (sim → agents): report, then wait for the next RESET."""
        return f"{self.prefix}/ctl/end"

    def report(self, agent: int) -> str:
        """An agent's message statistics of one episode, sent at its end."""
        return f"{self.prefix}/ctl/report/{agent}"

    @property
    def reports(self) -> str:
        return f"{self.prefix}/ctl/report/*"

    def weights(self, version: int) -> str:
        """Queryable of the sim server: the chunks of weights ``version`` for its agents."""
        return f"{self.prefix}/ctl/weights/{version}"

    # ---------------------------------------------------------------- data
    def observation(self, agent: int) -> str:
        """Simulation server → agent: local sensing and neighbour set for one step."""
        return f"{self.prefix}/data/obs/{agent}"

    def aggregate(self, agent: int) -> str:
        """Agent → neighbours: its unit-delayed k-hop aggregates."""
        return f"{self.prefix}/data/agg/{agent}"

    @property
    def aggregates(self) -> str:
        return f"{self.prefix}/data/agg/*"

    def aggregate_to(self, sender: int, receiver: int) -> str:
        """Agent → one agent (addressed routing): its aggregate, for that receiver only."""
        return f"{self.prefix}/data/agg/{sender}/{receiver}"

    def aggregates_to(self, receiver: int) -> str:
        """Every aggregate addressed to ``receiver`` (``*`` matches one chunk: not the broadcast keys)."""
        return f"{self.prefix}/data/agg/*/{receiver}"

    @staticmethod
    def aggregate_sender(key: str, receiver: int | None = None) -> int | None:
        """The sender an aggregate key names: ``…/agg/{sender}`` (broadcast, ``receiver`` None) or
        ``…/agg/{sender}/{receiver}`` (addressed to ``receiver``); None for any other key. The
        prefix is the subscription's to check."""
        chunks = key.rsplit("/", 3)
        if receiver is None:
            sender, marker = chunks[-1], chunks[-2] if len(chunks) > 1 else ""
        elif len(chunks) < 3 or chunks[-1] != str(receiver):
            return None
        else:
            sender, marker = chunks[-2], chunks[-3]
        return _index(sender) if marker == "agg" else None

    def action(self, agent: int) -> str:
        """Agent → simulation server: the control for one step."""
        return f"{self.prefix}/data/act/{agent}"

    @property
    def actions(self) -> str:
        return f"{self.prefix}/data/act/*"

    @staticmethod
    def last_index(key: str) -> int | None:
        """The trailing agent id of a key, or None when it is not one (written as ``str(i)`` writes
        it: ``03``, ``+3`` or ``٣`` name no agent, so one agent has one key)."""
        return _index(key.rsplit("/", 1)[-1])

    def agent_of_token(self, key: str) -> int | None:
        """The agent whose liveliness token ``key`` is, exactly as :meth:`alive_agent` spells it."""
        agent = self.last_index(key)
        return agent if agent is not None and key == self.alive_agent(agent) else None


def _index(chunk: str) -> int | None:
    """A key chunk that is an index in its one canonical spelling (ASCII digits, no leading zero)."""
    if not chunk or not chunk.isascii() or not chunk.isdigit() or (chunk[0] == "0" and len(chunk) > 1):
        return None
    return int(chunk)


class KeyIndex:
    """The agent each key names, parsed once per key: a wildcard subscription brings the team's keys
    every step. Only keys that name a team member are remembered, at most ``capacity`` of them, so
    forged spellings of a key are parsed each time instead of growing the table."""

    def __init__(self, parse: Callable[[str], int | None], team: int, capacity: int) -> None:
        self._parse = parse
        self._team = team
        self._capacity = capacity
        self._known: dict[str, int] = {}

    def of(self, key: str) -> int | None:
        """The agent ``key`` names (None: it names none)."""
        found: int | None = self._known.get(key, -1)
        if found == -1:
            found = self._parse(key)
            if found is not None and found < self._team and len(self._known) < self._capacity:
                self._known[key] = found
        return found

    def __len__(self) -> int:
        return len(self._known)


class CoordinatorKeys:
    """The key expressions between a trainer coordinator and its workers."""

    def __init__(self, run_id: str) -> None:
        self.run_id = check_run_id(run_id)
        self.prefix = f"{ROOT}/{run_id}/coord"

    def worker(self, worker: str) -> str:
        """Liveliness token of a worker (its sim server): present while it can take jobs."""
        return f"{self.prefix}/worker/{check_worker_id(worker)}"

    @property
    def workers(self) -> str:
        return f"{self.prefix}/worker/*"

    def info(self, worker: str) -> str:
        """Queryable of a worker: what it can run (team sizes, host)."""
        return f"{self.prefix}/info/{check_worker_id(worker)}"

    def job(self, worker: str) -> str:
        """Coordinator → worker: the episode to run next."""
        return f"{self.prefix}/job/{check_worker_id(worker)}"

    def result(self, worker: str) -> str:
        """Worker → coordinator: a job's trajectory (chunks) or its failure."""
        return f"{self.prefix}/result/{check_worker_id(worker)}"

    @property
    def results(self) -> str:
        return f"{self.prefix}/result/*"

    def weights(self, version: int) -> str:
        """Queryable of the coordinator: the chunks of weights ``version``."""
        return f"{self.prefix}/weights/{version}"

    @staticmethod
    def last_chunk(key: str) -> str:
        """The last chunk of a key (a worker id)."""
        return key.rsplit("/", 1)[-1]


class HostKeys:
    """The key expressions between a launcher (``swarm run --hosts``) and one host daemon
    (``swarm host``), under ``swarm/host/{host}/``: host names are single key chunks."""

    def __init__(self, host: str) -> None:
        self.host = check_worker_id(host)
        self.prefix = f"{ROOT}/host/{host}"

    @property
    def alive(self) -> str:
        """Liveliness token of the host daemon: present while it waits for or runs a launch."""
        return f"{self.prefix}/alive"

    @property
    def info(self) -> str:
        """Queryable of the daemon: who it is and the nonce its next launch must carry."""
        return f"{self.prefix}/info"

    @property
    def launch(self) -> str:
        """Launcher → daemon: the processes to start (sealed with the host's key)."""
        return f"{self.prefix}/launch"

    @property
    def stop(self) -> str:
        """Launcher → daemon: end the launch's processes."""
        return f"{self.prefix}/stop"

    @property
    def events(self) -> str:
        """Daemon → launcher: its processes' starts, log lines and exit codes (sealed)."""
        return f"{self.prefix}/event"

    def launcher(self, launch: str) -> str:
        """Liveliness token of the launcher of ``launch``: the daemon ends the launch without it."""
        return f"{self.prefix}/launcher/{check_worker_id(launch)}"

    def model(self, launch: str) -> str:
        """Queryable of the launcher: the chunks of the launch's model file."""
        return f"{self.prefix}/model/{check_worker_id(launch)}"

    def result(self, launch: str) -> str:
        """Queryable of the sim's daemon: the chunks of the finished run folder (a zip)."""
        return f"{self.prefix}/result/{check_worker_id(launch)}"
