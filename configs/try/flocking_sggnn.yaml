# A quick try of training (about a minute on two cores): the shipped sGGNN config
# (configs/flocking_sggnn.yaml) with a small dataset and a short schedule. The model it exports
# is for trying the pipeline, not for a study: train the shipped configs for that.
# Train: swarm train flocking --config configs/try/flocking_sggnn.yaml --out runs/try
task: flocking
task_config: {}
dataset:
  trajectories: 16           # the shipped config: 120
  team_sizes: [4, 6]         # the shipped config: [4, 6, 10, 12, 15]
  split: [0.7, 0.1, 0.2]
  seed: 0
architecture:
  support: random_walk_laplacian
  taps: 2
  ggnn_features: [50]
epochs: 10                   # the shipped config: 120
batch_size: 16
optimizer:
  learning_rate: 0.001
  betas: [0.9, 0.999]
dagger_every: 5              # the shipped config: 20
epoch_trajectories: 16       # the shipped config: 84
filter_form: instantaneous
normalize_loss: false
selection: closed_loop
selection_every: 5
feature_scaling: none
ggnn_init_gain: 0.05         # the shipped config: 1.0; small, so that Π certifies within 10 epochs
seed: 0
threads: 1
stability:
  rho_plus: 1.0
  rho_minus: 0.01
  epsilon: -0.05
  smooth_max_temperature: 0.02
