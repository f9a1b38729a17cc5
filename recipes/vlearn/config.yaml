# Vlearn (VLearnLoss + TRPL) in the shared harness: python -m recipes.vlearn.train
# Every data counter is in frames (simulator steps); a policy step is env.action_repeat
# frames and one replay transition is one policy step (SPEC §7).
defaults:
  - _self_
  - preset: paper   # paper (SPEC's configuration) | fast (best measured, docs/RESULTS.md)
  - override hydra/job_logging: stdout

algorithm: vlearn    # recipe name, checked against a checkpoint on resume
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
  slice_len: null    # null: independent transitions | T: batches of trajectory slices [batch_size / T, T] (SliceSampler)

optim:
  batch_size: 256     # transitions per gradient step
  utd_ratio: 1.0      # gradient steps per policy step (SPEC §4)
  critic_updates: 1   # critic steps per actor step: > 1 adds critic-only steps (own batches) before each joint one
  actor_lr: 3.0e-4    # Adam step size of the actor
  critic_lr: 3.0e-4   # Adam step size of the V networks
  adam_eps: 1.0e-8    # Adam epsilon
  fused_adam: true    # one fused kernel per parameter group (same maths, faster)
  max_grad_norm: 40.0 # gradient-norm clip, per optimiser (SPEC §4)
  tau: 5.0e-3         # Polyak rate of the target V networks (SPEC §3); not eps = 1 - tau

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
  gamma: 0.99                  # discount per policy step
  critic_loss: wis             # wis (Vlearn) | vtrace (1-step V-trace baseline) | none (no IS, ablation)
  num_value_nets: 2            # twin V, combined by ensemble_reduction in targets and advantages
  ensemble_reduction: min      # min (SPEC §3, pessimistic) | mean | pessimistic (mean - ensemble_pessimism * std)
  ensemble_pessimism: null     # beta of ensemble_reduction=pessimistic: 0 the twins' mean, 1 their min
  ensemble_pessimism_rate: 0.0 # > 0: after each training episode beta steps this share of the way to where the critic is unbiased on its returns
  advantage_ensemble_reduction: null  # the actor's advantage's reduction if not ensemble_reduction's (min | mean | pessimistic)
  policy_gradient: ratio       # ratio (SPEC §4: grad of the truncated ratio) | truncated_score (IMPALA: rho_bar grad log pi~) | dual_clip
  dual_clip: 3.0               # dual_clip only: the ratio's truncation where the advantage is negative (>= ratio_clip)
  ratio_clip: 1.0              # importance-weight truncation eps_rho (SPEC §3)
  trust_region_coef: 1.0       # alpha_TR, weight of d(pi, sg(projected pi)) in the actor loss
  advantage_normalization: false  # standardise the advantage over the batch
  advantage_centering: false   # subtract the advantage's batch mean only (a constant baseline; normalization implies it)
  advantage_lambda: 0.0        # actor's advantage: 0 one-step TD (SPEC §4) | (0, 1] off-policy GAE along replayed slices (needs replay_buffer.slice_len)
  critic_lambda: 0.0           # critic's target: 0 one-step y (SPEC §3) | (0, 1] off-policy lambda-return, V-trace-weighted, along replayed slices (needs replay_buffer.slice_len; critic_loss=wis only)
  entropy_coef: 0.0            # entropy bonus weight (off by default)
  old_policy_tau: 5.0e-3       # Polyak rate of the old policy pi_old (SPEC §2)
  old_policy_hard_copy_every: 0  # > 0: copy pi_old from the actor every this many updates instead

projection:
  kind: kl               # kl | w2 | frobenius | none (no trust region)
  mean_bound: 0.05       # eps_mu, bound on the mean part of the distance
  cov_bound: 5.0e-3      # eps_Sigma, bound on the covariance part
  bounds_per_action_dim: false  # true: both bounds are per action dimension (x action dim), like the entropy bounds
  mean_bound_reference_dim: null  # an action dim d0: mean_bound holds at d0 dims, x (d / d0)^mean_bound_dim_power at d; null: the same on every task
  mean_bound_dim_power: 0.5  # with mean_bound_reference_dim: 0 a fixed bound, 0.5 its square root, 1 linear in the action dim
  entropy:               # TRPL's entropy control after the projection (SPEC §5); bounds in nats per action dim
    enabled: false
    target: -0.5         # final bound beta (x action dim); -0.5 nats is a std of about 0.15
    initial: null        # beta_0 (x action dim); null: the initial policy's, 0.5 ln(2 pi e) + ln(default_policy_scale)
    schedule: linear     # constant | linear | exponential, over joint updates
    total_updates: 40000 # linear: updates from initial to target
    decay: 0.9999        # exponential: beta_t = target + (initial - target) decay^t
    equality: false      # false: H >= beta_t (a floor); true: H = beta_t (the schedule sets the entropy)

eval:
  every_frames: 10000    # evaluate every this many frames, and at the end
  episodes: 5            # deterministic episodes per evaluation
  max_episode_steps: 10000  # safety cap in policy steps; the env's time limit ends episodes first
  projected_mean: true   # act with the mode of the projected policy; false: the raw actor's mode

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
