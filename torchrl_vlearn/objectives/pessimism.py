"""The critic ensemble's pessimism, adapted to the bias measured on training episodes.

The twins' min and their mean are two fixed points of one family, :math:`\\bar V -
\\beta\\sigma_V` (``VLearnLoss(ensemble_reduction="pessimistic")``). Which one learns
faster differs by task: on walker-walk the mean (β = 0), on cheetah-run the min (β = 1)
(docs/RESULTS.md). The value error against Monte-Carlo returns tells them apart — the
min's critic is below the returns on walker-walk, the mean's above them on cheetah-run —
so :class:`AdaptivePessimism` moves β after every finished training episode toward the
β at which the critic's estimate on that episode is unbiased, in the spirit of TOP
(Moskovitz et al. 2021), which adapts the same coefficient by a bandit on returns.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor


def discounted_return_to_go(reward: Tensor, gamma: float) -> Tensor:
    """:math:`G_t = \\sum_{k \\ge t} \\gamma^{k-t} r_k` of one episode's rewards ``[T]``."""
    to_go, running = torch.empty_like(reward), reward.new_zeros(())
    for t in range(reward.numel() - 1, -1, -1):
        running = reward[t] + gamma * running
        to_go[t] = running
    return to_go


def unbiased_return_steps(length: int, gamma: float, terminated: bool = False) -> int:
    """How many of an episode's first states have a usable return-to-go.

    A terminated episode's returns are exact everywhere. A truncated one's (a time limit,
    as in dm_control) miss the rewards after the cut: the states with at least
    ``3 / (1 - gamma)`` steps left are off by under :math:`e^{-3}` of the value scale,
    or, in an episode too short for that, its first half.
    """
    if terminated:
        return length
    return max(length - int(3 / (1 - gamma)), length // 2, 1)


def value_error(values: Tensor, reward: Tensor, gamma: float, terminated=False):
    """Mean of :math:`V(s_t) - G_t` over an episode's usable states (see
    :func:`unbiased_return_steps`); ``values`` ``[..., T]``, ``reward`` ``[T]``."""
    usable = unbiased_return_steps(reward.numel(), gamma, terminated)
    to_go = discounted_return_to_go(reward, gamma)
    return (values[..., :usable] - to_go[:usable]).mean(-1)


class AdaptivePessimism:
    """Moves ``loss.ensemble_pessimism`` toward the value that leaves the critic unbiased.

    After each finished training episode, with the critics' values :math:`V_i(s_t)` on its
    states and its discounted returns-to-go :math:`G_t` (over the states where those are
    unbiased, :func:`unbiased_return_steps`):

    .. math::

        \\beta^\\star = \\mathrm{clip}\\Big(\\frac{\\overline{\\bar V(s_t) - G_t}}
                         {\\overline{\\sigma_V(s_t)}}, 0, 1\\Big), \\qquad
        \\beta \\leftarrow \\beta + \\eta\\,(\\beta^\\star - \\beta),

    :math:`\\beta^\\star` being where :math:`\\bar V - \\beta\\sigma_V` has no mean error on
    the episode. For two critics β = 1 is their min, β = 0 their mean. The episode comes
    from a behaviour policy a little older than the policy the critics value, and
    :math:`\\beta^\\star` itself moves as the critics learn under the new β; the rate
    :math:`\\eta` averages over both.

    Args:
        loss (VLearnLoss): built with a ``"pessimistic"`` reduction; its
            ``ensemble_pessimism`` buffer is the starting β and is updated in place
            (so a checkpoint of the loss keeps it).
        rate (float): :math:`\\eta \\in (0, 1]`, the step toward :math:`\\beta^\\star` per
            episode.
        gamma (float): the loss's discount per step.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal
        >>> from tensordict.nn import NormalParamExtractor
        >>> from torchrl_vlearn.objectives import AdaptivePessimism, VLearnLoss
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(
        ...         torch.nn.Sequential(MLP(3, 4), NormalParamExtractor()),
        ...         ["observation"], ["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal,
        ...     return_log_prob=True)
        >>> value = TensorDictModule(MLP(3, 1), ["observation"], ["state_value"])
        >>> loss = VLearnLoss(actor, value, ensemble_reduction="pessimistic",
        ...                   ensemble_pessimism=1.0)
        >>> adapt = AdaptivePessimism(loss, rate=0.1, gamma=0.99)
        >>> episode = TensorDict({"observation": torch.randn(400, 3),
        ...                       ("next", "reward"): torch.rand(400, 1)}, [400])
        >>> metrics = adapt.update(episode)
        >>> sorted(metrics)
        ['train/ensemble_pessimism', 'train/episode_ensemble_spread', 'train/episode_value_error', 'train/episode_value_error_mean']
    """

    def __init__(self, loss, *, rate: float, gamma: float) -> None:
        if getattr(loss, "ensemble_pessimism", None) is None:
            raise ValueError(
                "AdaptivePessimism adapts VLearnLoss.ensemble_pessimism, which this loss "
                "does not use: build it with ensemble_reduction='pessimistic' (or "
                "advantage_ensemble_reduction='pessimistic') and a starting "
                "ensemble_pessimism, e.g. 1.0 (the twins' min)."
            )
        if not 0.0 < rate <= 1.0:
            raise ValueError(
                f"rate={rate!r}: the step toward the unbiased pessimism per episode must "
                "be in (0, 1] (1 jumps to each episode's estimate)."
            )
        self.loss, self.rate, self.gamma = loss, float(rate), float(gamma)

    @torch.no_grad()
    def update(self, episode: TensorDictBase) -> dict[str, Tensor]:
        """One finished episode (``[T]``: the critics' inputs and ``("next", "reward")``,
        optionally ``("next", "terminated")``), in order; returns what it measured:
        the error of the critic's combined estimate (with β as it was) and of the
        ensemble's mean, the mean ensemble spread :math:`\sigma_V`, and the new β."""
        reward = episode.get(("next", "reward")).reshape(-1)
        terminated = episode.get(("next", "terminated"), None)
        terminated = bool(terminated is not None and terminated.reshape(-1)[-1])
        values = self.loss.state_values(episode)  # [N, T]
        beta = self.loss.ensemble_pessimism
        mean, spread = values.mean(0), values.std(0, correction=0)
        usable = unbiased_return_steps(reward.numel(), self.gamma, terminated)
        error_mean = value_error(mean, reward, self.gamma, terminated)
        spread = spread[:usable].mean()
        error = error_mean - beta * spread  # of V-bar - beta sigma, with beta as it was
        if spread > 0:  # identical critics: every beta gives the same estimate
            target = (error_mean / spread).clamp(0.0, 1.0)
            beta.lerp_(target.to(beta.dtype), self.rate)
        return {
            "train/ensemble_pessimism": beta.detach().clone(),
            "train/episode_value_error": error,
            "train/episode_value_error_mean": error_mean,
            "train/episode_ensemble_spread": spread,
        }
