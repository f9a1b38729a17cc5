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
  # One learned std per action dimension for all states, not an output of the actor.
  # Added 2026-12-23: ahead of the preset without it on cheetah-run (200k frames), walker-walk
  # and dog-stand (100k), where it keeps the entropy up and the covariance bound idle
  # (docs/RESULTS.md, "A state-independent std on ..."). A policy choice, not part of the
  # network that SAC with fast's network shares (benchmarks/learning.py).
  state_dependent_std: false
optim:
  # The actor's Adam step 3x smaller than SPEC's 3e-4. Added 2026-12-24: ahead on dog-stand
  # (6 seeds) and cheetah-run, level on walker-walk at 100k frames; the slower actor binds
  # the mean bound on half as many dog-stand states and keeps a larger effective batch
  # (docs/RESULTS.md, "The actor's step size 3x smaller ...").
  actor_lr: 1.0e-4
projection:
  # The trust region's mean bound by action dimension d: 0.025 * (d / 6)^0.3755, which is
  # 0.025 on the 6-D tasks and 0.05 (SPEC's) on dog-stand's 38 dimensions, bit for bit, the
  # best measured on each (0.040 on humanoid-stand's 21, where no bound was compared). Added
  # 2026-12-25 by a rule that could not fail, kept by one that could (docs/RESULTS.md, rules
  # 194-195): 0.025 is level on walker-walk over six seeds with the higher IQM, ahead on
  # cheetah-run at 200k frames over six seeds, narrowly; on dog-stand 0.025, 0.0629 and 0.158
  # all lose to 0.05. A power fitted to those two points, not derived.
  mean_bound: 0.025
  mean_bound_reference_dim: 6
  mean_bound_dim_power: 0.3755212686694933  # ln 2 / ln(38 / 6)
replay_buffer:
  # Batches of 8-step trajectory slices (32 x 8 = 256 transitions), for critic_lambda.
  slice_len: 8
loss:
  # The old policy follows the actor 10x faster: the trust region moves with it.
  old_policy_tau: 0.05
  # The critic's target is the off-policy lambda-return along the replayed slices
  # (V-trace-weighted); the actor keeps the one-step advantage. Added 2026-12-19: ahead
  # of the preset without it on cheetah-run and dog-stand, level on walker-walk at 100k
  # frames; level on cheetah-run and dog-stand at 200k (sooner, not further; docs/RESULTS.md,
  # "The critic's off-policy lambda-return ...").
  critic_lambda: 0.95
