# Flocking with a leader, paper Sect. VI-A: sGGNN-tight, trained with Π_tight: the same hinge on
# the per-tap, per-feature 𝒜_δ (docs/stability.md), which lets tap 0 keep memory while certified;
# everything else as configs/flocking_sggnn.yaml, so the two arms differ in the bound alone.
# Train: swarm train flocking --config configs/flocking_sggnn_tight.yaml --out runs/flocking_sggnn_tight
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
ggnn_init_gain: 1.0        # equal arms: the GGNN's initialization; Π certifies from it (docs/training.md, "Equal arms")
seed: 0
threads: 1
stability:                 # Π with the paper's weights; ε < 0 puts the hinge at 0.95 to certify with margin
  rho_plus: 1.0
  rho_minus: 0.01
  epsilon: -0.05
  smooth_max_temperature: 0.02   # dense gradients for Π under Adam (stability/regularizer.py)
  bound: tight                   # Π_tight
