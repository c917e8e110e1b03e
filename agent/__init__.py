"""Thin process package: `python -m agent`; the logic lives in swarm_runtime."""
