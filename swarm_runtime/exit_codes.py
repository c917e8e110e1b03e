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
AGENTS_LOST = 5
"""Sim (and so ``swarm run``): every agent was lost and none came back; the run controlled nothing."""
ROUTER_LOST = 6
"""``swarm run``: the Zenoh router died during the run."""
MODEL_REFUSED = 7
"""Sim (and so ``swarm run``): an agent refused the model (e.g. ``--require-diss`` and the model
is not certified δISS, or weights that do not fit the task); the refusal is on stderr."""
REPLAY_MISMATCH = 8
"""``swarm replay``: an agent's replayed sends differ from the recorded ones (the first is named)."""
FORGED = 9
"""Sim (and so ``swarm run``): two different messages claimed one sender and exchange (two acks of
one agent for one RESET, or an agent sent two different RESETs): traffic was forged, or two
simulation servers share a run id. The run stops rather than guess which is genuine; the agent
and the exchange are named on stderr."""
HOST_LOST = 10
"""``swarm run --hosts``: a host daemon went before its processes were done (the host is named);
the other hosts' processes were stopped."""
INTERRUPTED = 130
"""SIGINT (Ctrl-C)."""
PIPE_CLOSED = 141
"""``swarm`` (a command's output): the reader of its output left (``swarm … | head``), as a death by
SIGPIPE reads in the shell; nothing else was wrong."""
TERMINATED = 143
"""SIGTERM."""


def from_returncode(returncode: int) -> int:
    """A child's exit status as a code of ours: a death by signal N (Popen's −N) is 128 + N."""
    return 128 - returncode if returncode < 0 else returncode


def describe(code: int) -> str:
    """One line on what an exit code means (docs/runtime.md, 'Exit codes')."""
    known = {
        OK: "finished",
        FAILED: "unexpected error",
        BAD_INPUT: "bad arguments, config or model file",
        NOT_READY: "not every process became ready in time",
        PEER_LOST: "the simulation server disappeared",
        AGENTS_LOST: "every agent was lost; the run controlled nothing",
        ROUTER_LOST: "the Zenoh router died during the run",
        MODEL_REFUSED: "an agent refused the model (not certified δISS under --require-diss, or unfit)",
        REPLAY_MISMATCH: "a replayed agent did not reproduce its recorded messages",
        FORGED: "forged or conflicting control traffic (two senders claim one identity)",
        HOST_LOST: "a host daemon was lost during the run",
        INTERRUPTED: "interrupted (SIGINT)",
        PIPE_CLOSED: "the reader of the output left (SIGPIPE)",
        TERMINATED: "terminated (SIGTERM)",
    }
    if code in known:
        return known[code]
    if code > 128:
        import signal

        try:
            return f"killed by {signal.Signals(code - 128).name}"
        except ValueError:
            pass
    return f"exit code {code}"
