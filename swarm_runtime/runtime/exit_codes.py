"""Exit codes of every runtime process (documented in docs/runtime.md)."""

OK = 0
"""The run finished (sim), or STOP was received (agent, router)."""
FAILED = 1
"""Unexpected error; the message is on stderr."""
BAD_INPUT = 2
"""Bad arguments, config or model file."""
NOT_READY = 3
"""Sim: not every agent became ready in time (the missing ones are named). Agent: no sim appeared."""
PEER_LOST = 4
"""Agent: the simulation server disappeared mid-run."""
INTERRUPTED = 130
"""SIGINT (Ctrl-C)."""
TERMINATED = 143
"""SIGTERM."""
