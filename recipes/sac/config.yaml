# SAC baseline (TorchRL's SACLoss) in the shared harness: python -m recipes.sac.train
# Every data counter is in frames (simulator steps); a policy step is env.action_repeat
# frames and one replay transition is one policy step (SPEC §7).
defaults:
  - _self_
  - override hydra/job_logging: stdout

algorithm: sac     # recipe name, checked against a checkpoint on resume
seed: 0            # seeds torch/numpy/python, the training envs (seed, seed+1, ...) and eval (seed+10000)
device: cpu        # training device; empty string: cuda if available, else cpu
resume: null       # path to a checkpoint (run_dir/checkpoints/last.pt) to continue that run
resume_allow_changes: []  # options a resume may change on purpose, e.g. [optim.actor_lr]; the others must match the run's
num_threads: 1     # torch CPU threads; 1 resists slowdowns on a shared machine; null: torch's default
flush_denormal: true  # flush subnormal floats to zero on CPU: late-training matmuls stay fast (docs/recipes.md)

env:
  library: dm_control      # dm_control | gymnasium | myosuite
  name: cartpole-swingup   # dm_control "domain-task"; a Gymnasium / MyoSuite id, e.g. Humanoid-v5
  action_repeat: 4         # frames per policy step (the action is repeated, rewards summed)
  max_episode_steps: null  # extra time limit in policy steps; null: the env's own (DMC: 1000 frames)

collector:
  total_frames: 150000       # frames to collect in the whole run (37.5k policy steps at action_repeat 4)
  frames_per_batch: 1000     # frames per collector batch (updates and logging happen per batch)
  init_random_frames: 40000  # uniform-random frames before learning: 10k transitions at action_repeat 4 (SPEC §4)
  num_envs: 1                # environments stepped as one batch per collector
  parallel_envs: false       # one process per environment (ParallelEnv) instead of SerialEnv
  num_workers: 1             # > 1: MultiSyncCollector with this many processes
  device: null               # collector (policy) device; null: the env device

replay_buffer:
  size: 1000000      # transitions kept
  prioritized: false # TensorDictPrioritizedReplayBuffer, priorities from the loss's td_error
  alpha: 0.7         # PER priority exponent
  beta: 0.5          # PER importance-weight exponent
  device: null       # storage device; null: the training device

optim:
  batch_size: 256     # transitions per gradient step
  utd_ratio: 1.0      # gradient steps per policy step (SPEC §4)
  actor_lr: 3.0e-4    # Adam step size of the actor
  critic_lr: 3.0e-4   # Adam step size of the Q networks
  alpha_lr: 3.0e-4    # Adam step size of log(temperature)
  adam_eps: 1.0e-8    # Adam epsilon
  fused_adam: true    # one fused kernel per parameter group (same maths, faster)
  max_grad_norm: 40.0 # gradient-norm clip, per optimiser (SPEC §4)
  tau: 5.0e-3         # Polyak rate of the target Q networks; not eps = 1 - tau

network:
  architecture: mlp          # mlp | residual (SimBa: embedding, pre-LN residual blocks, final LN)
  hidden_sizes: [256, 256]   # MLP widths of actor and critics; residual: one block per entry
  critic_hidden_sizes: null  # the critics' widths where they differ from the actor's; null: hidden_sizes
  residual_expansion: 4      # residual blocks widen to this many times their width inside
  observation_norm: false    # normalise network inputs with running statistics (SimBa's RSNorm)
  activation: relu           # relu | tanh | elu | silu
  layer_norm: false          # LayerNorm after each hidden linear layer
  distribution: tanh_normal  # tanh_normal (squashed into the action box) | normal
  default_policy_scale: 1.0  # policy std when the scale head outputs 0 (biased softplus)
  state_dependent_std: true  # false: one learned std per action dim for all states (PPO-style)
  scale_lb: 1.0e-4           # lower bound of the policy std

loss:
  gamma: 0.99              # discount per policy step
  num_qvalue_nets: 2       # twin Q, min over the ensemble in the target
  loss_function: l2        # Q regression loss: l2 | smooth_l1 | l1
  alpha_init: 1.0          # initial temperature
  fixed_alpha: false       # true: keep alpha = alpha_init
  target_entropy: auto     # "auto": -action_dim
  actor_gradient: reparameterized  # reparameterized (SAC) | score_function (likelihood ratio, a control for Vlearn's estimator)
  actor_samples: 4         # score_function only: fresh actions per state (>= 2; leave-one-out baseline)
  actor_actions: fresh     # score_function only: fresh (the K drawn actions) | replayed (Vlearn's importance-weighted replayed action, the K drawn ones its baseline)
  actor_advantage: q       # replayed only: q, Q(s,a) - V(s) | td, Vlearn's r + gamma V(s') - V(s); V from actor_samples fresh actions

eval:
  every_frames: 10000    # evaluate every this many frames, and at the end
  episodes: 5            # deterministic episodes per evaluation
  max_episode_steps: 10000  # safety cap in policy steps; the env's time limit ends episodes first

checkpoint:
  every_frames: 50000    # write run_dir/checkpoints/last.pt every this many frames, and at the end
  replay_buffer: false   # include the replay buffer's filled rows (exact resume; ~2.3 kB per dog-stand transition)

logger:
  backend: csv          # csv | wandb | tensorboard | none
  log_dir: runs         # parent of the run directories
  run_dir: null         # null: log_dir/<algorithm>_<env>_s<seed>_<time>
  pbar_interval: 1.0    # seconds between progress-bar refreshes
  wandb:
    project: torchrl_vlearn
    entity: null
    group: null
    tags: []
    name: null          # run name; null: the run directory's name
    mode: null          # online | offline; null: WANDB_MODE or wandb's default

compile:
  enabled: false        # torch.compile the update step (loss, backward, optimiser steps)
  mode: null            # torch.compile mode

hydra:
  run:
    dir: .              # the harness makes its own run directory (logger.run_dir)
  output_subdir: null
  job:
    chdir: false
