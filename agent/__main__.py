"""Entry point of `python -m agent`."""

import sys

from agent.main import main

sys.exit(main(sys.argv[1:]))
