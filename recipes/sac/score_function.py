"""SAC with a likelihood-ratio (score-function) actor gradient: a control for Vlearn.

SAC's actor gradient is reparameterised, ``∇_θ Q(s, ã_θ(s, ε))``: it passes ``∂Q/∂a``, an
action-sized vector per sample. Vlearn's is a likelihood-ratio estimate, a scalar advantage
times ``∇_θ log π(a|s)``. With the same network SAC is ahead of Vlearn on every public task
(docs/RESULTS.md), and which of the two differences is the cause — the critic's kind (Q
against V, with the importance weights a V-critic needs) or the gradient estimator — is what
this loss separates: it keeps everything of TorchRL's ``SACLoss`` (twin Q, targets,
temperature) and replaces only the actor's gradient by the score-function estimate of the
same objective,

    ∇_θ E_{a~π_θ}[Q(s, a) − α log π_θ(a|s)]
        = E_{a~π_θ}[(Q(s, a) − α log π_θ(a|s) − b(s)) ∇_θ log π_θ(a|s)],

with ``K`` fresh actions per state and, as the baseline ``b(s)``, the mean over the other
``K − 1`` (leave-one-out: it does not depend on the action it multiplies, so the estimate
stays unbiased). The actions are the current policy's own, so no importance weights are
needed: the Q-critic can score any action, a V-critic only the replayed one.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss

__all__ = ["ScoreFunctionSACLoss"]


class ScoreFunctionSACLoss(SACLoss):
    """TorchRL's ``SACLoss`` with the actor's gradient estimated by likelihood ratios.

    Args:
        *args, **kwargs: as for :class:`torchrl.objectives.SACLoss`.
        actor_samples: ``K``, actions drawn per state (≥ 2: the baseline of each is the
            mean of the others).

    ``loss_actor`` is the surrogate whose gradient is the estimate; its value is not SAC's
    actor loss. ``log_prob`` (for the temperature) is the mean over the ``K`` actions.

    Examples:
        >>> from recipes.common import make_actor, make_critic
        >>> from omegaconf import OmegaConf
        >>> from torchrl.data import Bounded
        >>> from tensordict import TensorDict
        >>> net = OmegaConf.load("recipes/sac/config.yaml").network
        >>> spec = Bounded(-1.0, 1.0, shape=(2,))
        >>> loss = ScoreFunctionSACLoss(make_actor(net, 3, spec),
        ...     make_critic(net, 3, action_dim=2), actor_samples=4, delay_qvalue=True)
        >>> loss.make_value_estimator(gamma=0.99)
        >>> batch = TensorDict({"observation": torch.randn(8, 3),
        ...     "action": torch.rand(8, 2) * 2 - 1,
        ...     "next": {"observation": torch.randn(8, 3), "reward": torch.randn(8, 1),
        ...              "done": torch.zeros(8, 1, dtype=torch.bool),
        ...              "terminated": torch.zeros(8, 1, dtype=torch.bool)}}, [8])
        >>> sorted(k for k in loss(batch).keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_alpha', 'loss_qvalue']
    """

    def __init__(self, *args, actor_samples: int = 4, **kwargs):
        if not isinstance(actor_samples, int) or actor_samples < 2:
            raise ValueError(
                f"actor_samples={actor_samples!r}: the score-function actor needs at least "
                "2 actions per state (each one's baseline is the mean of the others); "
                "set loss.actor_samples to an integer >= 2."
            )
        super().__init__(*args, **kwargs)
        self.actor_samples = actor_samples

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        weights = self._maybe_get_priority_weight(tensordict)
        k = self.actor_samples
        with (
            set_exploration_type(ExplorationType.RANDOM),
            self.actor_network_params.to_module(
                self.actor_network, preserve_module_state=False
            ),
        ):
            dist = self.actor_network.get_dist(tensordict)
            with torch.no_grad():
                actions = dist.sample((k,))  # [K, *batch, act]
            log_prob = dist.log_prob(actions)  # [K, *batch], carries the gradient
        if not torch.isfinite(log_prob).all():
            raise FloatingPointError(
                "ScoreFunctionSACLoss: log π(a|s) of a drawn action is not finite, so the "
                "actor's loc or scale is: the actor has diverged (see "
                "train/grad_norm_actor; lower optim.actor_lr or optim.max_grad_norm)."
            )
        obs = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        obs = obs.exclude(self.tensor_keys.action).expand(k, *tensordict.batch_size)
        td_q = obs.reshape(-1).clone(False)
        td_q.set(self.tensor_keys.action, actions.reshape(-1, actions.shape[-1]))
        with torch.no_grad():
            q = self._vmap_qnetworkN0(td_q, self._cached_detached_qvalue_params)
            q = q.get(self.tensor_keys.state_action_value).min(0)[0]
            soft_q = q.reshape(log_prob.shape) - self._alpha * log_prob
            # Leave-one-out baseline: the mean of the other K − 1 samples' values.
            baseline = (soft_q.sum(0, keepdim=True) - soft_q) / (k - 1)
            advantage = soft_q - baseline
        surrogate = -(advantage * log_prob).mean(0)
        loss_actor = self._reduce_loss(surrogate, tensordict=tensordict, weights=weights)
        return loss_actor, {"log_prob": log_prob.detach().mean(0)}
