"""The detached diagnostics :class:`~torchrl_vlearn.objectives.VLearnLoss` reports beside
its ``loss_*`` terms: importance weights, the trust region's activity, entropy, values
(docs/recipes.md, "Logged metrics", defines each)."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor

from torchrl_vlearn.modules import gaussian_entropy, gaussian_kl, trust_region_distance
from torchrl_vlearn.objectives._targets import clip_fraction, effective_sample_size

DIAGNOSTICS = (
    "importance_weight_mean",
    "importance_weight_max",
    "clip_fraction",
    "ess",
    "kl_projected_old",
    "kl_current_projected",
    "entropy",
    "mean_bound_active",
    "cov_bound_active",
    "value_mean",
    "value_spread",
    "value_target_mean",
    "advantage_mean",
    "advantage_std",
)


@torch.no_grad()
def loss_diagnostics(
    policy: TensorDictBase,
    values: dict[str, Tensor],
    critic_meta: dict[str, Tensor],
    actor_meta: dict[str, Tensor],
    behaviour_log_prob: Tensor,
    *,
    keys,
    cov_type: str,
    ratio_clip: float,
    projection: torch.nn.Module | None,
) -> dict[str, Tensor]:
    """Scalars of one minibatch, from the loss's intermediate results.

    Args:
        policy, values: the outputs of ``VLearnLoss.policy_params`` and
            ``VLearnLoss.value_predictions``.
        critic_meta, actor_meta: the metadata of the critic and actor losses.
        behaviour_log_prob: :math:`\\log b(a|s)` of the batch.
        keys: the loss's ``tensor_keys``.
        cov_type: ``"diag"`` or ``"full"``.
        ratio_clip: :math:`\\epsilon_\\rho`.
        projection: the loss's projection (``None``: no bound binds).

    Returns:
        :data:`DIAGNOSTICS`, and ``entropy_bound_active`` with entropy control.
    """
    loc, scale = policy.get(keys.loc), policy.get(keys.scale)
    proj_loc, proj_scale = policy.get(keys.proj_loc), policy.get(keys.proj_scale)
    old = policy.get(keys.old_loc), policy.get(keys.old_scale)
    log_prob = policy.get(keys.proj_log_prob)
    weight, advantage = critic_meta["importance_weight"], actor_meta["advantage"]
    entropy = gaussian_entropy(proj_scale, cov_type)
    out = {
        "importance_weight_mean": weight.mean(),
        "importance_weight_max": weight.max(),
        "clip_fraction": clip_fraction(log_prob, behaviour_log_prob, ratio_clip),
        "ess": effective_sample_size(weight),
        "kl_projected_old": sum(gaussian_kl(proj_loc, proj_scale, *old, cov_type)).mean(),
        "kl_current_projected": sum(
            gaussian_kl(loc, scale, proj_loc, proj_scale, cov_type)
        ).mean(),
        "entropy": entropy.mean(),
    }
    # How often each bound binds: the share of states the projection moved.
    if projection is None:
        out["mean_bound_active"] = out["cov_bound_active"] = torch.zeros_like(weight[0])
    else:
        mean_d, cov_d = trust_region_distance(
            projection.kind, loc, scale, *old, cov_type
        )
        out["mean_bound_active"] = (mean_d > projection.mean_bound).float().mean()
        out["cov_bound_active"] = (cov_d > projection.cov_bound).float().mean()
        beta = projection.entropy_bound()
        if beta is not None:
            # Where the control binds it leaves H(π̃) at β_t (up to rounding), above
            # it elsewhere; with equality=True every state is at it.
            beta = beta.to(entropy)
            at_bound = entropy <= beta + 1e-4 * beta.abs().clamp_min(1.0)
            out["entropy_bound_active"] = at_bound.float().mean()
    value = values["value"]
    return out | {
        "value_mean": value.mean(),
        # ensemble disagreement: what a min over the ensemble subtracts, per step
        "value_spread": (value.max(0).values - value.min(0).values).detach().mean(),
        "value_target_mean": critic_meta["value_target"].mean(),
        "advantage_mean": advantage.mean(),
        "advantage_std": advantage.std(),
    }
