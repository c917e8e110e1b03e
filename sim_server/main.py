"""Simulation server process (filled in by the distributed runtime)."""

from __future__ import annotations

import sys
from collections.abc import Sequence


def main(argv: Sequence[str]) -> int:
    """Not built yet: the runtime issue provides the Zenoh simulation server."""
    print("sim_server: the distributed runtime is not built yet", file=sys.stderr)
    return 3
