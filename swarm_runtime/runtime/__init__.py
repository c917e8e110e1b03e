"""The distributed runtime: run configs, the agent and simulation-server nodes, the launcher.

The nodes import NumPy, msgpack and zenoh but never torch, so a hundred agent
processes fit in memory and start fast.
"""
