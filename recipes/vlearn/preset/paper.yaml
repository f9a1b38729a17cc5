# @package _global_
# preset=paper: the paper's configuration as SPEC states it, for reproduction and ablations.
# Every value is written out, so that this preset stays the paper's even if config.yaml's
# defaults move. Select with `preset=paper` (the default); later overrides still apply.
network:
  architecture: mlp
  hidden_sizes: [256, 256]
  activation: relu
  layer_norm: false
  observation_norm: false
  distribution: tanh_normal
optim:
  batch_size: 256
  utd_ratio: 1.0
  critic_updates: 1
  actor_lr: 3.0e-4
  critic_lr: 3.0e-4
  max_grad_norm: 40.0
  tau: 5.0e-3
loss:
  critic_loss: wis
  num_value_nets: 2
  ensemble_reduction: min
  advantage_ensemble_reduction: null
  policy_gradient: ratio
  ratio_clip: 1.0
  trust_region_coef: 1.0
  advantage_normalization: false
  advantage_centering: false
  entropy_coef: 0.0
  old_policy_tau: 5.0e-3
  old_policy_hard_copy_every: 0
projection:
  kind: kl
  mean_bound: 0.05
  cov_bound: 5.0e-3
  bounds_per_action_dim: false
  mean_bound_reference_dim: null
  mean_bound_dim_power: 0.5
  entropy:
    enabled: false
