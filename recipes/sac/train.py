"""SAC baseline: TorchRL's own ``SACLoss`` in the shared harness.

Same environments, networks, collector, replay buffer, logging, evaluation and checkpoints
as ``recipes/vlearn``; only the loss differs. The loss is set up as TorchRL's
``sota-implementations/sac`` recipe sets it up: twin Q networks with Polyak targets, a
learned temperature with ``target_entropy="auto"``, no target actor.

Usage (from the repository root)::

    python -m recipes.sac.train env.name=cartpole-swingup
"""

from __future__ import annotations

from functools import partial
from pathlib import Path

import hydra
from omegaconf import DictConfig
from torch import optim
from torchrl.objectives import SACLoss, SoftUpdate

from recipes.common import Agent, make_actor, make_critic, OptimizerGroup, train
from recipes.sac.score_function import ScoreFunctionSACLoss

ACTOR_GRADIENTS = ("reparameterized", "score_function")


def make_loss_module(cfg: DictConfig, actor, qvalue) -> tuple[SACLoss, SoftUpdate]:
    """``SACLoss`` with twin Q targets, and its Polyak updater.

    ``loss.actor_gradient=score_function`` swaps SAC's reparameterised actor gradient for a
    likelihood-ratio estimate of the same objective (:class:`ScoreFunctionSACLoss`), a
    control that separates Vlearn's gradient estimator from its V-critic;
    ``loss.actor_actions=replayed`` gives it Vlearn's importance-weighted replayed action.
    """
    kind = cfg.loss.actor_gradient
    if kind not in ACTOR_GRADIENTS:
        raise ValueError(
            f"loss.actor_gradient={kind!r}: expected one of {ACTOR_GRADIENTS}."
        )
    loss_class = SACLoss
    if kind == "score_function":
        loss_class = partial(
            ScoreFunctionSACLoss,
            actor_samples=cfg.loss.actor_samples,
            actor_actions=cfg.loss.actor_actions,
            actor_advantage=cfg.loss.actor_advantage,
        )
    loss = loss_class(
        actor,
        qvalue,
        num_qvalue_nets=cfg.loss.num_qvalue_nets,
        loss_function=cfg.loss.loss_function,
        alpha_init=cfg.loss.alpha_init,
        fixed_alpha=cfg.loss.fixed_alpha,
        target_entropy=cfg.loss.target_entropy,
        delay_actor=False,
        delay_qvalue=True,
    )
    loss.make_value_estimator(gamma=cfg.loss.gamma)
    return loss, SoftUpdate(loss, tau=cfg.optim.tau)


def make_optimizers(cfg: DictConfig, loss: SACLoss) -> list[OptimizerGroup]:
    """Adam per part, critic first: Q on ``loss_qvalue``, actor, then temperature."""
    o = cfg.optim

    def group(name, keys, params, lr):
        params = list(params)
        return OptimizerGroup(
            name,
            keys,
            params,
            optim.Adam(params, lr=lr, eps=o.adam_eps, fused=o.fused_adam),
        )

    groups = [
        group(
            "critic",
            ("loss_qvalue",),
            loss.qvalue_network_params.values(True, True),
            o.critic_lr,
        ),
        group(
            "actor",
            ("loss_actor",),
            loss.actor_network_params.values(True, True),
            o.actor_lr,
        ),
    ]
    if not cfg.loss.fixed_alpha:
        groups.append(group("alpha", ("loss_alpha",), [loss.log_alpha], o.alpha_lr))
    return groups


def make_agent(cfg: DictConfig, obs_dim: int, action_spec) -> Agent:
    actor = make_actor(cfg.network, obs_dim, action_spec)
    qvalue = make_critic(cfg.network, obs_dim, action_dim=action_spec.shape[-1])
    loss, target_updater = make_loss_module(cfg, actor, qvalue)
    return Agent(actor, loss, target_updater, make_optimizers(cfg, loss))


# the defaults a resume compares the options its checkpoint predates with
CONFIG_FILE = Path(__file__).with_name("config.yaml")


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig) -> dict:
    return train(cfg, make_agent, CONFIG_FILE)


if __name__ == "__main__":
    main()
