algorithm: sac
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
optim:
  batch_size: 256
  utd_ratio: 1.0
  actor_lr: 0.0003
  critic_lr: 0.0003
  alpha_lr: 0.0003
  adam_eps: 1.0e-08
  fused_adam: true
  max_grad_norm: 40.0
  tau: 0.005
network:
  architecture: mlp
  hidden_sizes:
  - 256
  - 256
  critic_hidden_sizes: null
  residual_expansion: 4
  observation_norm: false
  activation: relu
  layer_norm: false
  distribution: tanh_normal
  default_policy_scale: 1.0
  state_dependent_std: true
  scale_lb: 0.0001
loss:
  gamma: 0.99
  num_qvalue_nets: 2
  loss_function: l2
  alpha_init: 1.0
  fixed_alpha: false
  target_entropy: auto
  actor_gradient: reparameterized
  actor_samples: 4
  actor_actions: fresh
  actor_advantage: q
eval:
  every_frames: 10000
  episodes: 5
  max_episode_steps: 10000
checkpoint:
  every_frames: 20000
  replay_buffer: true
logger:
  backend: csv
  log_dir: runs
  run_dir: results/learning1M/sac_humanoid-stand_s0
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
