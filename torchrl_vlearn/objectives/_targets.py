"""Importance weights and critic targets of Vlearn, as pure tensor functions.

Nothing here knows about tensordicts or keys:
:class:`~torchrl_vlearn.objectives.VLearnLoss` reads the entries and calls these
functions, and tests and benchmarks call them directly. Shapes are the batch shape
throughout (no trailing singleton dimension).

See SPEC §3 for the critic and §4 for the actor.
"""

from __future__ import annotations

import math
from typing import Callable

import torch
from torch import Tensor

__all__ = [
    "clip_fraction",
    "effective_sample_size",
    "importance_weights",
    "off_policy_lambda_return",
    "retrace_advantage",
]


def _round_off(dtype: torch.dtype) -> float:
    # log π recomputed for a stored action (through atanh for a tanh-squashed policy)
    # differs from the log-prob stored at collection by round-off: ~1e-14 in float64,
    # ~1e-6 in float32, of either sign. On-policy, an exact test then truncates about a
    # sixth of the samples at random and biases the gradient (by 22% in the on-policy
    # test of the score-function SAC control). sqrt(eps) is far above that round-off
    # and far below any real policy change (a ratio of 1 + 3e-4 in float32).
    return torch.finfo(dtype).eps ** 0.5


def importance_weights(
    log_prob: Tensor, behaviour_log_prob: Tensor, clip: float
) -> Tensor:
    r"""Truncated weights :math:`\min(\exp(\log\pi - \log b), \epsilon_\rho)`.

    The log-ratio is capped at :math:`\log\epsilon_\rho` *before* the exponential, so a
    log-ratio of hundreds gives exactly ``clip`` instead of ``inf`` (and ``inf * 0``
    never reaches the backward pass). The value is ``min(exp(log_ratio), clip)``; the
    gradient is zero where the weight is truncated and flows where ``log_ratio <=
    log(clip)``, the tie included: on-policy data with ``clip = 1`` has every ratio at
    the cap, and ``torch.clamp`` would zero the whole policy gradient there. "At the cap"
    allows for the round-off of a recomputed log-prob (``sqrt(eps)`` of the dtype in
    the log-ratio): there the value is ``clip`` and the gradient ``clip · ∇ log π``.

    Args:
        log_prob (Tensor): :math:`\log\pi(a|s)` of the stored actions; may require grad.
        behaviour_log_prob (Tensor): :math:`\log b(a|s)` stored at collection time.
        clip (float): :math:`\epsilon_\rho > 0`.

    Returns:
        The weights, with the shape of ``log_prob``.
    """
    log_ratio = log_prob - behaviour_log_prob
    log_clip = math.log(clip)
    at_or_below = log_ratio <= log_clip + _round_off(log_ratio.dtype)
    # Within round-off above the cap: the value is the cap, the gradient still flows.
    capped = log_ratio - (log_ratio - log_clip).clamp_min(0.0).detach()
    return torch.exp(torch.where(at_or_below, capped, log_clip))


def clip_fraction(log_prob: Tensor, behaviour_log_prob: Tensor, clip: float) -> Tensor:
    """Fraction of the samples whose importance weight is truncated at ``clip``.

    Truncated as :func:`importance_weights` truncates: above the cap by more than
    round-off.
    """
    log_ratio = log_prob - behaviour_log_prob
    clipped = log_ratio > math.log(clip) + _round_off(log_ratio.dtype)
    return clipped.to(log_prob.dtype).mean()


def effective_sample_size(weights: Tensor) -> Tensor:
    r"""Kish's effective sample size over the batch, as a fraction of the batch size.

    .. math::
        \mathrm{ESS}/K = \frac{(\sum_k \rho_k)^2}{K \sum_k \rho_k^2} \in (0, 1]

    All-zero weights give ``0`` rather than ``nan``.
    """
    weights = weights.reshape(-1)
    squares = (weights * weights).sum()
    return weights.sum().square() / (weights.numel() * squares).clamp_min(
        torch.finfo(weights.dtype).tiny
    )


def retrace_advantage(
    delta: Tensor, trace: Tensor, done: Tensor, gamma: float, lmbda: float
) -> Tensor:
    r"""Off-policy GAE: TD errors summed along replayed slices through truncated traces.

    .. math::
        \hat A_t = \delta_t + \gamma\lambda\,c_{t+1}(1 - d_t)\,\hat A_{t+1},
        \qquad c_t = \min(1, \tilde\pi(a_t|s_t)/b(a_t|s_t)),

    with :math:`\hat A` of the slice's last step its own :math:`\delta`. This is
    GAE(:math:`\lambda`) with Retrace's traces (Munos et al., 2016): on-policy
    (:math:`c \equiv 1`) it is GAE; at :math:`\lambda = 1` it is V-trace's
    policy-gradient advantage :math:`r_t + \gamma v_{t+1} - V(s_t)` (Espeholt et al.,
    2018, with :math:`\bar\rho = \bar c = 1`); at :math:`\lambda = 0` the one-step
    :math:`\delta_t` that Vlearn uses. The trace of step :math:`t+1` discounts what
    the later, off-policy actions contributed; the action at :math:`t` is the one the
    actor's own weight corrects. (TorchRL's GAE takes a scalar :math:`\lambda`, and
    its V-trace has no :math:`\lambda` and multiplies in the actor's weight, hence a
    recursion of our own.)

    Args:
        delta (Tensor): :math:`\delta_t = r_t + \gamma(1 - \text{terminated}_t)
            V(s_{t+1}) - V(s_t)`, shape ``[*batch, time]``.
        trace (Tensor): :math:`c_t`, same shape, no gradient needed.
        done (Tensor): :math:`d_t`, the trajectory ends after step :math:`t` (bool or
            0/1), same shape.
        gamma (float): the discount.
        lmbda (float): :math:`\lambda \in [0, 1]`.

    Returns:
        :math:`\hat A`, with the shape of ``delta``.
    """
    continues = gamma * lmbda * (1.0 - done.to(delta.dtype))
    # c_{t+1} (1 - d_t) gamma lambda: the weight of step t+1's advantage in step t's
    return _backward_sum(delta, continues[..., :-1] * trace[..., 1:])


def off_policy_lambda_return(
    y: Tensor,
    next_value: Tensor,
    weight: Tensor,
    trace: Tensor,
    done: Tensor,
    gamma: float,
    lmbda: float,
) -> Tensor:
    r"""The critic's :math:`\lambda`-return along replayed slices, corrected as V-trace.

    .. math::
        y^\lambda_t = y_t + \gamma\lambda(1 - d_t)\,G_{t+1}, \qquad
        G_k = \bar\rho_k\,\delta_k + \gamma\lambda\,c_k(1 - d_k)\,G_{k+1},
        \qquad \delta_k = y_k - \bar V(s_k),

    with :math:`G` past the slice's last step zero, so that step keeps its one-step
    :math:`y`. :math:`y_t = r_t + \gamma(1 - \text{terminated}_t)\bar V(s_{t+1})` is
    the paper's target (SPEC §3); the later steps' TD errors correct its bootstrap
    :math:`\bar V(s_{t+1})` towards the current policy's value, each weighted by its
    own action's :math:`\bar\rho_k` and by the traces :math:`c` of the actions
    between. Step :math:`t`'s own action is corrected by the loss's weight on its
    squared error, as at :math:`\lambda = 0`, where this is :math:`y` unchanged.
    On-policy (:math:`\bar\rho = c \equiv 1`) it is the TD(:math:`\lambda`)
    return :math:`\bar V(s_t) + \mathrm{GAE}_t`; at :math:`\lambda = 1` it is
    :math:`r_t + \gamma v_{t+1}` with V-trace's target :math:`v` (Espeholt et al.,
    2018). :math:`\bar V(s_k)` is read from step :math:`k-1`'s next state, which is
    the same state within a trajectory; where an episode ended at :math:`k-1` they
    differ, and there :math:`(1 - d_{k-1})` drops :math:`G_k`.

    Args:
        y (Tensor): the one-step targets, shape ``[*batch, time]``.
        next_value (Tensor): :math:`\bar V(s_{t+1})` of the target critics (combined
            over the ensemble as in ``y``), same shape.
        weight (Tensor): :math:`\bar\rho_t`, the critic's truncated weights.
        trace (Tensor): :math:`c_t = \min(1, \tilde\pi/b)`.
        done (Tensor): :math:`d_t`, the trajectory ends after step :math:`t`.
        gamma (float): the discount.
        lmbda (float): :math:`\lambda \in [0, 1]`.

    Returns:
        :math:`y^\lambda`, with the shape of ``y``.
    """
    if y.shape[-1] < 2:
        return y
    continues = gamma * lmbda * (1.0 - done.to(y.dtype))
    delta = y[..., 1:] - next_value[..., :-1]
    later = _backward_sum(
        weight[..., 1:] * delta, continues[..., 1:-1] * trace[..., 1:-1]
    )
    return torch.cat([y[..., :-1] + continues[..., :-1] * later, y[..., -1:]], dim=-1)


def _backward_sum(x: Tensor, carry: Tensor) -> Tensor:
    """``out_t = x_t + carry_t · out_{t+1}`` along the last dimension, from its end."""
    steps = [x[..., -1]]
    for t in range(x.shape[-1] - 2, -1, -1):
        steps.append(x[..., t] + carry[..., t] * steps[-1])
    return torch.stack(steps[::-1], dim=-1)


# A critic target maps (y, min_i V̄_i(s), ρ̄) to the regression target of every ensemble
# member and the weight of its squared error, so the loss is
# Σ_i weight · ℓ(V_i(s), target), whatever the variant (SPEC §3).
CriticTarget = Callable[[Tensor, Tensor, Tensor], "tuple[Tensor, Tensor]"]


def _wis_target(
    y: Tensor, target_value: Tensor | None, weight: Tensor
) -> tuple[Tensor, Tensor]:
    """Vlearn: the weight multiplies the whole squared error, ``ρ̄ (V - y)²``."""
    return y, weight


def _vtrace_target(
    y: Tensor, target_value: Tensor, weight: Tensor
) -> tuple[Tensor, Tensor]:
    """1-step V-trace: regress on ``V̄(s) + ρ̄ (y - V̄(s))`` with unit weight."""
    return target_value + weight * (y - target_value), torch.ones_like(weight)


def _plain_target(
    y: Tensor, target_value: Tensor | None, weight: Tensor
) -> tuple[Tensor, Tensor]:
    """No importance sampling (ρ ≡ 1): the plain TD(0) regression on ``y``."""
    return y, torch.ones_like(weight)


# Variants that read the target critics at s (the others skip that forward pass).
_NEEDS_TARGET_VALUE = frozenset({"vtrace"})

_TARGETS: dict[str, CriticTarget] = {
    "wis": _wis_target,
    "vtrace": _vtrace_target,
    "none": _plain_target,
}


def _ensemble_min(values: Tensor) -> Tensor:
    return values.min(0).values


def _ensemble_mean(values: Tensor) -> Tensor:
    return values.mean(0)


def _ensemble_pessimistic(values: Tensor, pessimism: Tensor | float) -> Tensor:
    # mean - beta * std (population std): for two members std = |V1 - V2| / 2, so beta = 1
    # is their min and beta = 0 their mean (TOP's form, Moskovitz et al. 2021).
    return values.mean(0) - pessimism * values.std(0, correction=0)


# How the critic ensemble ([N, *batch]) combines into one value for targets and advantage.
_ENSEMBLE_REDUCTIONS = {
    "min": _ensemble_min,
    "mean": _ensemble_mean,
    "pessimistic": _ensemble_pessimistic,
}


def _reduce_ensemble(
    name: str, values: Tensor, pessimism: Tensor | float | None
) -> Tensor:
    if name == "pessimistic":
        return _ensemble_pessimistic(values, pessimism)
    return _ENSEMBLE_REDUCTIONS[name](values)


# The actor's estimators (VLearnLoss(policy_gradient=...)): differentiate the truncated
# ratio (SPEC §4), or weight the score by the detached truncated ratio (IMPALA).
_POLICY_GRADIENTS = ("ratio", "truncated_score", "dual_clip")
