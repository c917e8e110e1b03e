"""Evaluation sweeps: controllers × conditions, CSV/JSON/plots/report (``swarm eval``)."""
