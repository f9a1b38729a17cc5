# @package _global_
# preset=fast: the best configuration measured on the public tasks (docs/RESULTS.md,
# "Beyond the paper"). It starts from preset=paper and changes only what is listed here;
# later command-line overrides still apply.
defaults:
  - paper
network:
  # SimBa-style inputs and body: running observation normalisation, a residual
  # LayerNorm block of width 128 (inner 512). It costs about what the paper's 256x256
  # MLP costs on dog-stand's 223-D observations, 1.4-1.5x on walker-walk's 24-D ones
  # (training minutes per 100k frames, docs/RESULTS.md).
  observation_norm: true
  architecture: residual
  hidden_sizes: [128]
  residual_expansion: 4
loss:
  # The old policy follows the actor 10x faster: the trust region moves with it.
  old_policy_tau: 0.05
