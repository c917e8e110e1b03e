task: motion
task_config:
  obstacle_density: 0.15
dataset:
  trajectories: 40
  team_sizes:
  - 10
  split:
  - 0.7
  - 0.1
  - 0.2
  seed: 0
architecture:
  support: random_walk_laplacian
  taps: 2
  ggnn_features:
  - 30
  - 30
  certificate_max_degree: null
epochs: 200
batch_size: 4
optimizer:
  learning_rate: 0.001
  betas:
  - 0.9
  - 0.999
  ggnn_learning_rate: null
normalize_loss: false
feature_scaling: none
feature_clip: null
selection: closed_loop
selection_every: 5
selection_trajectories: 20
dagger_every: 20
dagger_trajectories: null
epoch_trajectories: 28
filter_form: delayed
stability: null
ggnn_init_gain: 1.0
seed: 1
threads: 1
