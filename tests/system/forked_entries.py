"""Entry points the fork-server tests fork (``module:function``, each taking its argv)."""

from __future__ import annotations

import json
import os
import sys
import time
from pathlib import Path


def report(argv: list[str]) -> int:
    """Print what the child is (READY first, as an agent does), write to stderr, exit with argv[0]."""
    print("READY", flush=True)
    facts = {
        "argv": argv,
        "marker": os.environ.get("FORKED_MARKER"),
        "parent_recorded": os.environ.get("SWARM_PARENT_PID"),
        "parent": os.getppid(),
        "own_group": os.getpgid(0) == os.getpid(),
        "cmdline": Path(f"/proc/{os.getpid()}/cmdline").read_bytes().replace(b"\0", b" ").decode().strip(),
    }
    print(json.dumps(facts), flush=True)
    print("this goes to stderr", file=sys.stderr, flush=True)
    return int(argv[0])


def sleep(argv: list[str]) -> int:
    """Sleep (default signal handling: SIGTERM ends it with −15)."""
    print("READY", flush=True)
    time.sleep(float(argv[0]) if argv else 600.0)
    return 0


def fail_usage(argv: list[str]) -> int:
    """Exit as argparse does on a bad option, or (``argv`` given) as ``sys.exit("why")`` does."""
    raise SystemExit(argv[0] if argv else 2)


def sleep_with_lifeline(argv: list[str]) -> int:
    """Sleep as an agent does, with the lifeline that ends it when its parent goes."""
    from swarm_runtime.supervise.lifeline import watch_parent

    assert watch_parent()
    print("READY", flush=True)
    time.sleep(600.0)
    return 0
