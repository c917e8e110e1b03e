"""``python -m swarm_runtime.cli``: the ``swarm`` command."""

import sys

from swarm_runtime.cli.app import main

sys.exit(main())
