algorithm: vlearn-fast
seed: 0
device: cpu
resume: null
resume_allow_changes: []
num_threads: 1
flush_denormal: true
env:
  library: dm_control
  name: humanoid-stand
  action_repeat: 2
  max_episode_steps: null
collector:
  total_frames: 1000000
  frames_per_batch: 1000
  init_random_frames: 20000
  num_envs: 1
  parallel_envs: false
  num_workers: 1
  device: null
replay_buffer:
  size: 1000000
  prioritized: false
  alpha: 0.7
  beta: 0.5
  device: null
  slice_len: 8
optim:
  batch_size: 256
  utd_ratio: 1.0
  critic_updates: 1
  actor_lr: 0.0001
  critic_lr: 0.0003
  adam_eps: 1.0e-08
  fused_adam: true
  max_grad_norm: 40.0
  tau: 0.005
network:
  architecture: residual
  hidden_sizes:
  - 128
  critic_hidden_sizes: null
  residual_expansion: 4
  observation_norm: true
  activation: relu
  layer_norm: false
  distribution: tanh_normal
  default_policy_scale: 1.0
  state_dependent_std: false
  scale_lb: 0.0001
loss:
  gamma: 0.99
  critic_loss: wis
  num_value_nets: 2
  ensemble_reduction: min
  ensemble_pessimism: null
  ensemble_pessimism_rate: 0.0
  advantage_ensemble_reduction: null
  policy_gradient: ratio
  dual_clip: 3.0
  ratio_clip: 1.0
  trust_region_coef: 1.0
  advantage_normalization: false
  advantage_centering: false
  advantage_lambda: 0.0
  critic_lambda: 0.95
  entropy_coef: 0.0
  old_policy_tau: 0.05
  old_policy_hard_copy_every: 0
projection:
  kind: kl
  mean_bound: 0.025
  cov_bound: 0.005
  bounds_per_action_dim: false
  mean_bound_reference_dim: 6
  mean_bound_dim_power: 0.3755212686694933
  entropy:
    enabled: false
    target: -0.5
    initial: null
    schedule: linear
    total_updates: 40000
    decay: 0.9999
    equality: false
eval:
  every_frames: 10000
  episodes: 5
  max_episode_steps: 10000
  projected_mean: true
checkpoint:
  every_frames: 20000
  replay_buffer: true
logger:
  backend: csv
  log_dir: runs
  run_dir: results/learning1M/vlearn-fast_humanoid-stand_s0
  pbar_interval: 1.0
  wandb:
    project: torchrl_vlearn
    entity: null
    group: null
    tags: []
    name: null
    mode: null
compile:
  enabled: false
  mode: null
