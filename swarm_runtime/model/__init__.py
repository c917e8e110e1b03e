"""GGNN model: graph supports, architecture config, torch and NumPy implementations.

``support`` and ``config`` and ``numpy_ggnn`` and ``weights`` use NumPy only, so agent
processes can import them without torch; ``torch_ggnn`` is the trainer's model.
"""
