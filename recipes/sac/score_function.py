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

``actor_actions="replayed"`` takes the other half of Vlearn's restriction as well: the actor
then sees only the *replayed* action ``a_b`` of each state, drawn by an older policy ``b``,
weighted as Vlearn weights it (SPEC §4: ``ρ = min(π(a_b|s) / b(a_b|s), 1)``, no gradient
where truncated), with the soft value of the ``K`` fresh actions as its baseline,

    −ρ (Q(s, a_b) − α log π_θ(a_b|s) − mean_k [Q(s, a_k) − α log π_θ(a_k|s)]).

This is Vlearn's actor with a Q-critic in place of the V-critic (and SAC's critic, target
and temperature): if it learns as SAC does, what holds Vlearn back is how its V-critic is
learned; if it falls to Vlearn's level, it is the one importance-weighted replayed action.

``actor_advantage="td"`` (with ``"replayed"``) goes one step closer to Vlearn: the advantage
is Vlearn's one-step temporal difference, ``r + γ(1 − terminated) V̂(s') − V̂(s)`` (less
``α log π_θ(a_b|s)``), with ``V̂`` the soft value of ``K`` fresh actions scored by the
Q-critic, instead of ``Q(s, a_b) − V̂(s)``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from torch import Tensor
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.objectives import SACLoss

from torchrl_vlearn.objectives import importance_weights

ACTOR_ACTIONS = ("fresh", "replayed")
ACTOR_ADVANTAGES = ("q", "td")

__all__ = ["ScoreFunctionSACLoss"]


class ScoreFunctionSACLoss(SACLoss):
    """TorchRL's ``SACLoss`` with the actor's gradient estimated by likelihood ratios.

    Args:
        *args, **kwargs: as for :class:`torchrl.objectives.SACLoss`.
        actor_samples: ``K``, actions drawn per state (≥ 2: the baseline of each is the
            mean of the others).
        actor_actions: ``"fresh"`` (the ``K`` drawn actions carry the gradient) or
            ``"replayed"`` (the replayed action does, importance-weighted, and the ``K``
            drawn actions are its baseline); ``"replayed"`` needs the behaviour policy's
            ``action_log_prob`` in the batch.
        actor_advantage: ``"replayed"`` only: ``"q"``, ``Q(s, a_b) − V̂(s)``, or ``"td"``,
            Vlearn's ``r + γ(1 − terminated) V̂(s') − V̂(s)``; the soft value
            ``V̂`` is the mean over ``K`` fresh actions, and both subtract
            ``α log π(a_b|s)``. ``"td"`` needs :meth:`make_value_estimator` (for ``γ``).
        ratio_clip: ``ε_ρ`` of the truncated importance weight, ``"replayed"`` only.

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

    def __init__(
        self,
        *args,
        actor_samples: int = 4,
        actor_actions: str = "fresh",
        actor_advantage: str = "q",
        ratio_clip: float = 1.0,
        **kwargs,
    ):
        if not isinstance(actor_samples, int) or actor_samples < 2:
            raise ValueError(
                f"actor_samples={actor_samples!r}: the score-function actor needs at least "
                "2 actions per state (each one's baseline is the mean of the others); "
                "set loss.actor_samples to an integer >= 2."
            )
        if actor_actions not in ACTOR_ACTIONS:
            raise ValueError(
                f"actor_actions={actor_actions!r}: expected one of {ACTOR_ACTIONS} "
                "(loss.actor_actions)."
            )
        if actor_advantage not in ACTOR_ADVANTAGES:
            raise ValueError(
                f"actor_advantage={actor_advantage!r}: expected one of "
                f"{ACTOR_ADVANTAGES} (loss.actor_advantage)."
            )
        if actor_advantage == "td" and actor_actions != "replayed":
            raise ValueError(
                "actor_advantage='td' scores the replayed transition: it needs "
                "actor_actions='replayed' (loss.actor_actions=replayed)."
            )
        if not ratio_clip > 0:
            raise ValueError(f"ratio_clip={ratio_clip!r}: expected a positive float.")
        super().__init__(*args, **kwargs)
        self.actor_samples = actor_samples
        self.actor_actions = actor_actions
        self.actor_advantage = actor_advantage
        self.ratio_clip = float(ratio_clip)

    def actor_loss(self, tensordict: TensorDictBase) -> tuple[Tensor, dict[str, Tensor]]:
        weights = self._maybe_get_priority_weight(tensordict)
        k, replayed = self.actor_samples, self.actor_actions == "replayed"
        if replayed:
            behaviour = self._behaviour_log_prob(tensordict)
        with (
            set_exploration_type(ExplorationType.RANDOM),
            self.actor_network_params.to_module(
                self.actor_network, preserve_module_state=False
            ),
        ):
            dist = self.actor_network.get_dist(tensordict)
            with torch.no_grad():
                actions = dist.sample((k,))  # [K, *batch, act]
            with torch.set_grad_enabled(not replayed):
                log_prob = dist.log_prob(actions)  # [K, *batch]
            if replayed:
                replayed_log_prob = dist.log_prob(tensordict.get(self.tensor_keys.action))
                self._check_finite(replayed_log_prob, "the replayed action")
        self._check_finite(log_prob, "a drawn action")
        with torch.no_grad():
            soft_q = self._soft_q(tensordict, actions, log_prob)
        if replayed:
            with torch.no_grad():
                if self.actor_advantage == "td":
                    # Q(s, a_b) as Vlearn sees it: the reward and the next state's value.
                    soft_q_replayed = self._one_step_return(tensordict) - (
                        self._alpha * replayed_log_prob
                    )
                else:
                    action = tensordict.get(self.tensor_keys.action).unsqueeze(0)
                    soft_q_replayed = self._soft_q(
                        tensordict, action, replayed_log_prob.unsqueeze(0)
                    )[0]
                advantage = soft_q_replayed - soft_q.mean(0)
            ratio = importance_weights(replayed_log_prob, behaviour, self.ratio_clip)
            surrogate = -ratio * advantage
        else:
            with torch.no_grad():
                # Leave-one-out baseline: the mean of the other K − 1 samples' values.
                baseline = (soft_q.sum(0, keepdim=True) - soft_q) / (k - 1)
                advantage = soft_q - baseline
            surrogate = -(advantage * log_prob).mean(0)
        loss_actor = self._reduce_loss(surrogate, tensordict=tensordict, weights=weights)
        return loss_actor, {"log_prob": log_prob.detach().mean(0)}

    def _one_step_return(self, tensordict: TensorDictBase) -> Tensor:
        """``r + γ(1 − terminated) V̂(s')``, ``V̂`` the soft value of ``K`` fresh actions."""
        keys, next_td = self.tensor_keys, tensordict.get("next")
        with (
            set_exploration_type(ExplorationType.RANDOM),
            self.actor_network_params.to_module(
                self.actor_network, preserve_module_state=False
            ),
        ):
            dist = self.actor_network.get_dist(next_td)
            actions = dist.sample((self.actor_samples,))
            log_prob = dist.log_prob(actions)
        self._check_finite(log_prob, "a drawn next action")
        next_value = self._soft_q(next_td, actions, log_prob).mean(0)
        reward = next_td.get(keys.reward).squeeze(-1)
        not_terminated = ~next_td.get(keys.terminated).squeeze(-1)
        return reward + self.value_estimator.gamma * not_terminated * next_value

    def _soft_q(self, tensordict: TensorDictBase, actions: Tensor, log_prob: Tensor) -> Tensor:
        """``min_i Q_i(s, a) − α log π(a|s)`` for ``[N, *batch]`` actions of each state."""
        n = actions.shape[0]
        obs = tensordict.select(*self.qvalue_network.in_keys, strict=False)
        obs = obs.exclude(self.tensor_keys.action).expand(n, *tensordict.batch_size)
        td_q = obs.reshape(-1).clone(False)
        td_q.set(self.tensor_keys.action, actions.reshape(-1, actions.shape[-1]))
        q = self._vmap_qnetworkN0(td_q, self._cached_detached_qvalue_params)
        q = q.get(self.tensor_keys.state_action_value).min(0)[0]
        return q.reshape(log_prob.shape) - self._alpha * log_prob.detach()

    def _behaviour_log_prob(self, tensordict: TensorDictBase) -> Tensor:
        key = self.tensor_keys.log_prob
        behaviour = tensordict.get(key, None)
        if behaviour is None:
            raise KeyError(
                f"ScoreFunctionSACLoss(actor_actions='replayed') needs the behaviour "
                f"policy's log-probability of the replayed action at {key!r}: collect "
                "with an actor built with return_log_prob=True (and fill the warm-up "
                "frames' density, as recipes.common does)."
            )
        return behaviour

    @staticmethod
    def _check_finite(log_prob: Tensor, what: str) -> None:
        if not torch.isfinite(log_prob).all():
            raise FloatingPointError(
                f"ScoreFunctionSACLoss: log π(a|s) of {what} is not finite, so the "
                "actor's loc or scale is: the actor has diverged (see "
                "train/grad_norm_actor; lower optim.actor_lr or optim.max_grad_norm)."
            )
