"""Every Zenoh key expression of the project, in one place.

All keys of one run live under ``swarm/{run_id}/``; control traffic (readiness,
STOP, reports) is under ``…/ctl/`` and data traffic (observations, aggregates,
actions) under ``…/data/``, so routers and ACLs can treat them apart.
"""

from __future__ import annotations

import re

ROOT = "swarm"
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


def check_run_id(run_id: str) -> str:
    """A run id is a single key chunk: letters, digits, '-' and '_' only."""
    if not _RUN_ID.match(run_id):
        raise ValueError(f"run id {run_id!r} must be 1-64 characters of [A-Za-z0-9_-]")
    return run_id


class RunKeys:
    """The key expressions of one run."""

    def __init__(self, run_id: str) -> None:
        self.run_id = check_run_id(run_id)
        self.prefix = f"{ROOT}/{run_id}"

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

    def report(self, agent: int) -> str:
        """An agent's final message statistics, sent after STOP."""
        return f"{self.prefix}/ctl/report/{agent}"

    @property
    def reports(self) -> str:
        return f"{self.prefix}/ctl/report/*"

    @property
    def weights(self) -> str:
        """New model weights pushed to agents (trainer coordinator)."""
        return f"{self.prefix}/ctl/weights"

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

    def action(self, agent: int) -> str:
        """Agent → simulation server: the control for one step."""
        return f"{self.prefix}/data/act/{agent}"

    @property
    def actions(self) -> str:
        return f"{self.prefix}/data/act/*"

    @staticmethod
    def last_index(key: str) -> int | None:
        """The trailing integer of a key (the agent id), or None when it is not one."""
        tail = key.rsplit("/", 1)[-1]
        return int(tail) if tail.isdigit() else None
