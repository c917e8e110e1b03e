task: flocking
task_config: {}
dataset:
  trajectories: 120
  team_sizes:
  - 4
  - 6
  - 10
  - 12
  - 15
  split:
  - 0.7
  - 0.1
  - 0.2
  seed: 0
architecture:
  support: random_walk_laplacian
  taps: 2
  ggnn_features:
  - 50
  certificate_max_degree: null
epochs: 120
batch_size: 16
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
selection_trajectories: null
dagger_every: 20
dagger_trajectories: null
epoch_trajectories: 84
filter_form: instantaneous
stability:
  rho_plus: 1.0
  rho_minus: 0.01
  epsilon: -0.05
  smooth_max_temperature: 0.02
  bound: standard
ggnn_init_gain: 1.0
seed: 0
threads: 1
