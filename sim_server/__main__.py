"""Entry point of `python -m sim_server`."""

import sys

from sim_server.main import main

sys.exit(main(sys.argv[1:]))
