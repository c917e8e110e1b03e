"""What a node's inbox can hold: one kind per subscription, so a typo is a type error."""

from __future__ import annotations

from enum import StrEnum


class EventKind(StrEnum):
    """The kind of a delivery (the value is what recordings store)."""

    WAKE = "wake"
    """The inbox's marker: held deliveries are waiting (``Inbox.take_held``)."""
    OBSERVATION = "obs"
    """Agent: the sim's observation of this agent for a step."""
    AGGREGATE = "agg"
    """Agent: a neighbour's aggregate (held, not waking the loop per message)."""
    RESET = "reset"
    """Agent: the sim's RESET (an episode starts)."""
    END = "end"
    """Agent: the sim's END (the episode is over)."""
    STOP = "stop"
    """Agent: the sim's STOP (leave)."""
    SIM_ALIVE = "alive_sim"
    """Agent: the sim's liveliness token appeared or went away."""
    AGENT_ALIVE = "alive_agent"
    """Agent and sim: an agent's liveliness token appeared or went away."""
    ACTION = "act"
    """Sim: an agent's action for a step (held)."""
    REPORT = "report"
    """Sim: an agent's end-of-episode report."""
    ACK = "ack"
    """Sim: an agent's ack of a RESET."""
    JOB = "job"
    """Worker: a job from the coordinator."""
    WORKER = "worker"
    """Coordinator: a worker's liveliness token appeared or went away."""
    RESULT = "result"
    """Coordinator: a worker's result or failure."""
