"""The ``swarm`` command line: one entry point, one module per command (``register``, ``run``).

``app`` holds the command table and ``main``; ``parsing``, ``common``, ``links`` and ``render``
are what the commands share.
"""

from swarm_runtime.cli.app import build_parser, main

__all__ = ["build_parser", "main"]
