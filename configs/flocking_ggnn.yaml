# Flocking with a leader, paper Sect. VI-A: plain GGNN, no stability regularizer.
# Train: swarm train flocking --config configs/flocking_ggnn.yaml --out runs/flocking_ggnn
task: flocking
task_config: {}            # the paper's task: T = 0.01 s, 2.5 s, 5 m/s², R = 4 m, R_CA = 1 m
dataset:
  trajectories: 120
  team_sizes: [4, 6, 10, 12, 15]
  split: [0.7, 0.1, 0.2]
  seed: 0
architecture:
  support: random_walk_laplacian   # the normalized Laplacian with ‖S‖∞ = 2 on every graph (docs/stability.md)
  taps: 2
  ggnn_features: [50]
epochs: 120
batch_size: 16
optimizer:
  learning_rate: 0.001
  betas: [0.9, 0.999]
dagger_every: 20
epoch_trajectories: 84     # an epoch trains on 84 trajectories drawn from all data so far (DAgger replay)
filter_form: instantaneous
normalize_loss: false      # the paper's MSE in raw action units (docs/training.md)
selection: closed_loop     # export the epoch whose closed-loop rollouts score best (docs/training.md)
selection_every: 5
feature_scaling: none      # raw features: the evidence did not favour scaling (docs/training.md)
ggnn_init_gain: 1.0        # the default initialization, the same as every arm of this task (docs/training.md)
seed: 0
threads: 1
