"""Vlearn: a state-value critic, importance weights and a TRPL trust region.

``torchrl_vlearn.objectives.VLearnLoss`` in the shared harness (``recipes/common/``).
``loss.critic_loss=vtrace`` (1-step V-trace) and ``loss.critic_loss=none`` (no importance
sampling) are the paper's baselines / ablations with everything else identical.

Usage (from the repository root)::

    python -m recipes.vlearn.train                       # Vlearn on the default task
    python -m recipes.vlearn.train loss.critic_loss=vtrace
"""

from __future__ import annotations

from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torch import optim
from torchrl_vlearn.modules import (
    EntropyControl,
    gaussian_entropy,
    ProjectedMeanPolicy,
    TRPLProjection,
)
from torchrl_vlearn.objectives import (
    AdaptivePessimism,
    VLearnLoss,
    VLearnTargetUpdate,
)

from recipes.common import (
    Agent,
    make_actor,
    make_critic,
    OptimizerGroup,
    require_bool,
    require_count,
    require_polyak_rate,
    require_unit_interval,
    train,
)


class TargetUpdater(VLearnTargetUpdate):
    """The loss's targets (critics at ``tau``, the old policy at ``tau_pi`` or copied every
    ``hard_copy_every`` updates), then one step of the projection's entropy schedule,
    which counts updates."""

    def step(self) -> None:
        super().step()
        if self.loss.projection is not None:
            self.loss.projection.step()


def make_entropy_control(cfg: DictConfig, action_dim: int) -> EntropyControl | None:
    """``projection.entropy.*``: TRPL's entropy bound after the projection (SPEC §5).

    Bounds are given in nats per action dimension and scaled by ``action_dim``; the
    schedule's start defaults to the initial policy's entropy (a Gaussian of std
    ``network.default_policy_scale`` in each dimension).
    """
    e = cfg.projection.get("entropy")
    if e is None or not e.enabled:
        return None
    if e.initial is None:
        scale = torch.full((action_dim,), float(cfg.network.default_policy_scale))
        initial = gaussian_entropy(scale).item()
    else:
        initial = e.initial * action_dim
    return EntropyControl(
        target=e.target * action_dim,
        initial=initial,
        schedule=e.schedule,
        total_steps=e.total_updates,
        decay=e.decay,
        equality=e.equality,
    )


def _bounds_per_action_dim(p: DictConfig) -> bool:
    """``projection.bounds_per_action_dim``: the bounds are per action dimension.

    The KL, W2 and Frobenius distances of a diagonal Gaussian are sums over the action
    dimensions, so a fixed bound leaves each dimension less of it the more dimensions
    there are: a 38-D dog gets about 6x less per dimension than a 6-D walker, a mean step
    (in standard deviations) about 2.5x smaller. Per-dimension bounds, multiplied by the
    action dimension, keep the budget per dimension the same.
    """
    return require_bool(
        "projection.bounds_per_action_dim",
        p.get("bounds_per_action_dim", False),
        "true (mean_bound and cov_bound are per action dimension, multiplied by it) or "
        "false (they bound the whole distance)",
    )


def _mean_bound_dim_scale(p: DictConfig, action_dim: int) -> float:
    """``projection.mean_bound_reference_dim`` d0 and ``mean_bound_dim_power`` q: the mean
    bound is ``mean_bound`` at d0 action dimensions and ``mean_bound * (d / d0) ** q`` at d.

    The mean part of the KL, 1/2 sum_i (dmu_i / sigma_i)^2, grows with the action dimension
    d, so a fixed bound (q = 0) shrinks each dimension's step as d^(-1/2) and a
    per-dimension bound (q = 1, ``bounds_per_action_dim``) not at all; q between them
    shrinks it as d^((q - 1) / 2). Measured (docs/RESULTS.md, rules 177-194): the 6-D tasks
    prefer 0.025, dog-stand (38-D) 0.05, where q = 1/2 (0.0629) and q = 1 (0.158) hurt;
    preset=fast's q = ln 2 / ln(38 / 6) is fitted to those two points, not derived.
    """
    reference = p.get("mean_bound_reference_dim")
    if reference is None:
        return 1.0
    reference = require_count(
        "projection.mean_bound_reference_dim",
        reference,
        1,
        "the action dimension at which projection.mean_bound holds (e.g. 6), or null "
        "for the same mean bound on every task",
    )
    power = require_unit_interval(
        "projection.mean_bound_dim_power",
        p.get("mean_bound_dim_power", 0.5),
        "the power of (action dim / projection.mean_bound_reference_dim) that scales the "
        "mean bound (0: the same bound on every task, 0.5: its square root, 1: linear)",
    )
    if _bounds_per_action_dim(p):
        raise ValueError(
            f"projection.mean_bound_reference_dim={reference} with "
            "projection.bounds_per_action_dim=true: both scale the mean bound with the "
            "action dimension; set one of them, the other to null / false."
        )
    return (action_dim / reference) ** power


def make_loss_module(
    cfg: DictConfig, actor, value, action_dim: int
) -> tuple[VLearnLoss, TargetUpdater]:
    """``VLearnLoss`` with its TRPL projection, and the target / old-policy updater."""
    p, lc = cfg.projection, cfg.loss
    for name in ("advantage_lambda", "critic_lambda"):
        if lc[name] > 0 and cfg.replay_buffer.get("slice_len") is None:
            raise ValueError(
                f"loss.{name}={lc[name]} sums TD errors along replayed trajectory "
                "slices: set replay_buffer.slice_len (e.g. 8, a divisor of "
                f"optim.batch_size), or loss.{name}=0."
            )
    projection = None
    if p.kind != "none":
        scale = action_dim if _bounds_per_action_dim(p) else 1
        projection = TRPLProjection(
            p.kind,
            p.mean_bound * scale * _mean_bound_dim_scale(p, action_dim),
            p.cov_bound * scale,
            cov_type="diag",
            entropy_control=make_entropy_control(cfg, action_dim),
        )
    loss = VLearnLoss(
        actor,
        value,
        projection=projection,
        num_value_nets=lc.num_value_nets,
        critic_loss=lc.critic_loss,
        ratio_clip=lc.ratio_clip,
        trust_region_coef=lc.trust_region_coef,
        advantage_normalization=lc.advantage_normalization,
        advantage_centering=lc.advantage_centering,
        advantage_lambda=lc.advantage_lambda,
        critic_lambda=lc.critic_lambda,
        ensemble_reduction=lc.ensemble_reduction,
        ensemble_pessimism=lc.ensemble_pessimism,
        advantage_ensemble_reduction=lc.advantage_ensemble_reduction,
        policy_gradient=lc.policy_gradient,
        dual_clip=lc.dual_clip,
        entropy_coef=lc.entropy_coef,
    )
    loss.make_value_estimator(gamma=lc.gamma)
    hard_copy_every = require_count(
        "loss.old_policy_hard_copy_every",
        lc.old_policy_hard_copy_every,
        0,
        "the updates between copies of the actor into pi_old (0: Polyak averaging at "
        "loss.old_policy_tau instead)",
    )
    tau_pi = lc.old_policy_tau
    if hard_copy_every == 0:  # a hard copy does not read the rate
        tau_pi = require_polyak_rate(
            "loss.old_policy_tau", tau_pi, "the old policy moves toward the actor"
        )
    updater = TargetUpdater(
        loss,
        # the loop checks it too, before anything is built; this covers make_agent alone
        tau=require_polyak_rate(
            "optim.tau", cfg.optim.tau, "each target critic moves toward its critic"
        ),
        tau_pi=tau_pi,
        hard_copy_every=hard_copy_every,
    )
    return loss, updater


def make_optimizers(cfg: DictConfig, loss: VLearnLoss) -> list[OptimizerGroup]:
    """Adam for the critics on ``loss_critic`` (first), then the actor on the rest."""
    o = cfg.optim
    critic = list(loss.value_network_params.values(True, True))
    actor = list(loss.actor_network_params.values(True, True))
    actor_terms = ("loss_actor", "loss_trust_region")
    if cfg.loss.entropy_coef > 0:
        actor_terms += ("loss_entropy",)
    return [
        OptimizerGroup(
            "critic",
            ("loss_critic",),
            critic,
            optim.Adam(critic, lr=o.critic_lr, eps=o.adam_eps, fused=o.fused_adam),
        ),
        OptimizerGroup(
            "actor",
            actor_terms,
            actor,
            optim.Adam(actor, lr=o.actor_lr, eps=o.adam_eps, fused=o.fused_adam),
        ),
    ]


def make_pessimism_adaptation(cfg: DictConfig, loss: VLearnLoss):
    """``loss.ensemble_pessimism_rate > 0``: after each training episode the critics'
    pessimism steps toward the value unbiased on its returns (``AdaptivePessimism``);
    ``None`` at 0 (``loss.ensemble_pessimism`` stays as set)."""
    lc = cfg.loss
    rate = lc.get("ensemble_pessimism_rate", 0.0)
    meaning = (
        "the step of loss.ensemble_pessimism toward the critics' unbiased value after "
        "each training episode (0: it stays as set)"
    )
    rate = require_unit_interval("loss.ensemble_pessimism_rate", rate, meaning)
    if rate == 0:
        return None
    if lc.ensemble_pessimism is None:
        raise ValueError(
            f"loss.ensemble_pessimism_rate={rate!r} adapts loss.ensemble_pessimism, which "
            f"loss.ensemble_reduction={lc.ensemble_reduction!r} does not use: add "
            "loss.ensemble_reduction=pessimistic loss.ensemble_pessimism=1.0 (starting "
            "from the twins' min), or set loss.ensemble_pessimism_rate=0."
        )
    adaptation = AdaptivePessimism(loss, rate=float(rate), gamma=lc.gamma)
    return adaptation.update


def make_agent(cfg: DictConfig, obs_dim: int, action_spec) -> Agent:
    actor = make_actor(cfg.network, obs_dim, action_spec)
    value = make_critic(cfg.network, obs_dim)
    loss, updater = make_loss_module(cfg, actor, value, action_spec.shape[-1])
    eval_policy = ProjectedMeanPolicy(loss) if cfg.eval.projected_mean else None

    def critic_loss_fn(batch: TensorDictBase) -> torch.Tensor:
        # the importance weights need the projected policy, but no actor gradient
        with torch.no_grad():
            policy = loss.policy_params(batch)
        value, meta = loss.critic_loss(batch, policy)
        batch.set(loss.tensor_keys.priority, meta["td_error"])
        return value

    return Agent(
        actor,
        loss,
        updater,
        make_optimizers(cfg, loss),
        eval_policy=eval_policy,
        # the ensemble combined as the advantage combines it (SPEC §4: the min)
        value_fn=lambda rollout: loss.state_values(rollout, combined=True),
        critic_loss_fn=critic_loss_fn,
        episode_hook=make_pessimism_adaptation(cfg, loss),
    )


# the defaults a resume compares the options its checkpoint predates with
CONFIG_FILE = Path(__file__).with_name("config.yaml")


@hydra.main(version_base="1.3", config_path=".", config_name="config")
def main(cfg: DictConfig) -> dict:
    return train(cfg, make_agent, CONFIG_FILE)


if __name__ == "__main__":
    main()
