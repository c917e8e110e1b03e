# Multi-robot motion control among obstacles, paper Sect. VI-B: sGGNN-tight, Π_tight on both layers:
# the same hinge on the per-tap, per-feature 𝒜_δ (docs/stability.md); everything else as
# configs/motion_sggnn.yaml, so the two arms differ in the bound alone.
# Train: swarm train motion --config configs/motion_sggnn_tight.yaml --out runs/motion_sggnn_tight
task: motion
task_config:
  obstacle_density: 0.15   # the paper trains at 15 % (evaluates at 20 % unless stated)
dataset:                   # 40 expert trajectories, N = 10, 70/10/20
  trajectories: 40
  team_sizes: [10]
  split: [0.7, 0.1, 0.2]
  seed: 0
architecture:
  support: random_walk_laplacian   # the normalized Laplacian with ‖S‖∞ = 2 on every graph (docs/stability.md)
  taps: 2
  ggnn_features: [30, 30]
epochs: 200
batch_size: 4
optimizer:
  learning_rate: 0.001
  betas: [0.9, 0.999]
dagger_every: 20
dagger_trajectories: null  # DAgger rolls out every training start each round (docs/training.md)
epoch_trajectories: 28     # an epoch trains on 28 trajectories drawn from all data so far (DAgger replay)
filter_form: delayed       # the paper's motion experiments are all non-instantaneous
normalize_loss: false      # the paper's MSE in raw action units (docs/training.md)
selection: closed_loop     # export the epoch whose closed-loop rollouts score best (docs/training.md)
selection_every: 5
feature_scaling: none      # raw features until the campaign's motion scaling arms decide (docs/training.md)
selection_trajectories: 20  # fresh selection starts: the validation split holds only 4
ggnn_init_gain: 1.0        # equal arms: the GGNN's initialization; Π certifies from it (docs/training.md, "Equal arms")
seed: 0
threads: 1
stability:                 # Π with the paper's weights; ε < 0 puts the hinge at 0.95 to certify with margin
  rho_plus: 1.0
  rho_minus: 0.01
  epsilon: -0.05
  smooth_max_temperature: 0.02
  bound: tight             # Π_tight
