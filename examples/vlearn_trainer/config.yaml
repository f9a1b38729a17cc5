# Vlearn on dm_control cartpole-swingup through TorchRL's config-driven trainer.
# Everything but `loss: vlearn` and `trainer: vlearn` is a TorchRL config group.
# Run: python examples/vlearn_trainer/train.py [key=value ...]
defaults:
  - transform@transform0: cat_tensors
  - transform@transform1: double_to_float
  - transform@transform2: step_counter
  - transform@transform3: reward_sum
  - env@env: transformed_env
  - env@env.base_env: dm_control
  - transform@env.transform: compose

  - network@networks.policy_network: mlp
  - network@networks.value_network: mlp
  - model@models.policy_model: tanh_normal
  - model@models.value_model: value

  - collector@collector: sync
  - replay_buffer@replay_buffer: tensordict
  - storage@replay_buffer.storage: lazy_tensor
  - sampler@replay_buffer.sampler: random  # or prioritized: see replay_buffer below
  - optimizer@optimizer: adam
  - target_net_updater@target_net_updater: soft
  - loss@loss: vlearn
  - trainer@trainer: vlearn
  - logger@logger: csv
  - _self_

# dm_control observations are a dict of float64 arrays: one float32 vector (SPEC §6).
transform0:
  in_keys: [position, velocity]  # cartpole's observation entries
  out_key: observation
transform2:
  max_steps: 1000                # policy steps per episode (dm_control's own limit)
transform3:
  in_keys: [reward]
  out_keys: [reward_sum]         # episode return, logged as r_total

env:
  base_env:
    env_name: cartpole
    task_name: swingup
  transform:
    transforms: ["${transform0}", "${transform1}", "${transform2}", "${transform3}"]

networks:
  policy_network:
    in_features: 5               # cartpole: position (3) + velocity (2)
    out_features: 2              # loc and scale of the 1-D action
    num_cells: [256, 256]
  value_network:
    in_features: 5
    out_features: 1              # V(s)
    num_cells: [256, 256]

models:
  policy_model:
    network: ${networks.policy_network}
    in_keys: [observation]
    param_keys: [loc, scale]     # the pre-squash Gaussian, what TRPL projects
    out_keys: [action]
    return_log_prob: true        # stores action_log_prob, the behaviour density
  value_model:
    network: ${networks.value_network}
    in_keys: [observation]
    out_keys: [state_value]

loss:
  actor_network: ${models.policy_model}
  value_network: ${models.value_model}
  gamma: 0.99                    # discount of the TD(0) targets
  ratio_clip: 1.0                # epsilon_rho, truncation of the importance weights
  projection:                    # TRPL W2 bounds of the TRPL code (SPEC §5)
    kind: w2
    mean_bound: 0.03
    cov_bound: 1.0e-3

optimizer:
  lr: 3.0e-4                     # Adam step size, actor and critic
  eps: 1.0e-8                    # torch's default (TorchRL's AdamConfig uses 1e-4)

target_net_updater:
  tau: 5.0e-3                    # Polyak rate of the V-targets and of pi_old (SPEC §2)

collector:
  create_env_fn: ${env}
  policy: ${models.policy_model} # a copy; the trainer pushes the loss's actor weights
  total_frames: 1_000_000        # simulator steps
  frames_per_batch: 1000         # frames per collected batch
  init_random_frames: 10_000     # uniform random actions before learning (SPEC §4)
  auto_register_policy_transforms: false  # a feed-forward actor needs no InitTracker

replay_buffer:
  storage:
    max_size: 1_000_000          # transitions
  batch_size: 256                # transitions per gradient step
# Prioritized replay on the loss's td_error: sampler@replay_buffer.sampler=prioritized
# and set all of TorchRL's PrioritizedSamplerConfig fields (their None defaults fail):
#   replay_buffer.sampler.{max_capacity=<storage.max_size>,alpha=0.6,beta=0.4,
#                          eps=1e-8,reduction=max}

logger:
  exp_name: vlearn_cartpole_swingup
  log_dir: vlearn_logs

trainer:
  collector: ${collector}
  loss_module: ${loss}
  optimizer: ${optimizer}
  replay_buffer: ${replay_buffer}
  target_net_updater: ${target_net_updater}
  logger: ${logger}
  total_frames: ${collector.total_frames}
  optim_steps_per_batch: 1000    # gradient steps per batch: one per frame
  clip_norm: 40.0                # gradient-norm clip, critic and actor each
  log_interval: 10_000           # frames between two logged values of a metric
  progress_bar: true
  seed: 0
