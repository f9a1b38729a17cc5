# W&B sweep over the Vlearn hyperparameters that matter. From the repository root:
#   wandb sweep recipes/vlearn/sweep.yaml        # prints the sweep id
#   wandb agent <entity>/<project>/<sweep id>    # run one or more agents
# Each trial runs `python -m recipes.vlearn.train logger.backend=wandb <key>=<value> ...`
# (hydra overrides); add fixed overrides (task, frames) to `command` below.
program: recipes/vlearn/train.py
project: torchrl_vlearn
method: bayes
metric:
  name: eval/return
  goal: maximize
parameters:
  optim.actor_lr:
    # preset=fast's 1e-4 helped on dog-stand and cheetah-run (docs/RESULTS.md): keep it inside
    distribution: log_uniform_values
    min: 3.0e-5
    max: 1.0e-3
  optim.critic_lr:
    distribution: log_uniform_values
    min: 1.0e-4
    max: 1.0e-3
  projection.kind:
    values: [kl, w2, frobenius]
  projection.mean_bound:
    distribution: log_uniform_values
    min: 5.0e-3
    max: 0.5
  projection.cov_bound:
    distribution: log_uniform_values
    min: 5.0e-4
    max: 0.05
  loss.ratio_clip:
    values: [1.0, 2.0, 5.0]
  loss.trust_region_coef:
    distribution: log_uniform_values
    min: 0.1
    max: 10.0
command:
  - ${env}
  - python
  - -m
  - recipes.vlearn.train
  - logger.backend=wandb
  - ${args_no_hyphens}
