"""Thin process package: `python -m sim_server`; the logic lives in swarm_runtime."""
