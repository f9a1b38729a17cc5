algorithm: sac-fastnet-sf
seed: 2
device: cpu
resume: null
num_threads: 1
flush_denormal: true
env:
  library: dm_control
  name: walker-walk
  action_repeat: 2
  max_episode_steps: null
collector:
  total_frames: 100000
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
  state_dependent_std: true
  scale_lb: 0.0001
loss:
  gamma: 0.99
  num_qvalue_nets: 2
  loss_function: l2
  alpha_init: 1.0
  fixed_alpha: false
  target_entropy: auto
  actor_gradient: score_function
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
  run_dir: results/learning/sac-fastnet-sf_walker-walk_s2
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
