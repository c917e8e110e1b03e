# Flocking with a leader, paper Sect. VI-A: plain GGNN, no stability regularizer.
# Train: swarm train flocking --config configs/flocking_laplacian_ggnn.yaml --out runs/flocking_laplacian_ggnn
task: flocking
task_config: {}            # the paper's task: T = 0.01 s, 2.5 s, 5 m/s², R = 4 m, R_CA = 1 m
dataset:
  trajectories: 120
  team_sizes: [4, 6, 10, 12, 15]
  split: [0.7, 0.1, 0.2]
  seed: 0
architecture:
  support: laplacian             # the combinatorial Laplacian L = D − A (paper Fig. 4)
  certificate_max_degree: 14       # training teams have at most 15 agents
  taps: 2
  ggnn_features: [50]
epochs: 120
batch_size: 16
optimizer:
  learning_rate: 0.001
  betas: [0.9, 0.999]
  ggnn_learning_rate: 0.00001   # GGNN weights must stay near 1e-4 under the Laplacian bound: Adam steps 1e-3 would swamp them
dagger_every: 20
dagger_trajectories: 28    # a third of the 84 training starts per round keeps the pipeline near 10 min
filter_form: instantaneous
ggnn_init_gain: 0.0005     # 𝒜_δ ≈ 1.5 at start under ‖S̄_K‖∞ = 1 + 28 + 784; same for GGNN and sGGNN
seed: 0
threads: 1
