"""Imitation learning: expert datasets, the DAgger training loop, and its configs (needs torch)."""
