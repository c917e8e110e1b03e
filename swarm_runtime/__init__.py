"""swarm_runtime: gated graph neural network controllers for robot swarms.

The library is cut by concept: ``model`` (GGNN, graph filters, MLPs, in torch for
training and NumPy for agents), ``stability`` (ISS/δISS certificates and the
training regularizer Π), ``tasks`` (dynamics, experts, features and metrics),
``train`` (datasets and DAgger), ``comm`` (Zenoh sessions, keys, messages) and
``cli`` (the ``swarm`` command). Layers only point down: model, stability and
tasks never import Zenoh, and the NumPy model never imports torch.
"""

__version__ = "0.1.0"
