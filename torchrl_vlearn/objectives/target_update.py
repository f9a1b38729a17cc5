"""The target critics and the old policy of :class:`~torchrl_vlearn.objectives.VLearnLoss`,
each at its own rate."""

from __future__ import annotations

import torch
from torchrl.objectives import SoftUpdate

__all__ = ["VLearnTargetUpdate"]


def _check_rate(name: str, value: float, meaning: str) -> float:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise TypeError(f"{name}={value!r}: expected a number in (0, 1], {meaning}.")
    if not 0.0 < value <= 1.0:
        raise ValueError(
            f"{name}={value!r}: expected a number in (0, 1], {meaning} (0 would freeze "
            "it at its first copy, above 1 overshoot)."
        )
    return float(value)


class VLearnTargetUpdate(SoftUpdate):
    r"""Polyak updates of the target critics at ``tau`` and of :math:`\pi_{old}` at
    ``tau_pi``, or a hard copy of the actor into :math:`\pi_{old}` every
    ``hard_copy_every`` updates (SPEC §2).

    :class:`~torchrl.objectives.SoftUpdate` moves every ``target_*_params`` of the loss at
    one rate; in :class:`~torchrl_vlearn.objectives.VLearnLoss` the target actor is the
    trust region's old policy, whose rate is a lever of its own (the recipes'
    ``preset=fast`` moves it 10× faster than the critics' targets). After each
    :meth:`step`

    .. math::
        \bar\phi \leftarrow \bar\phi + \tau (\phi - \bar\phi), \qquad
        \theta_{old} \leftarrow \theta_{old} + \tau_\pi (\theta - \theta_{old})

    or, with ``hard_copy_every = K > 0``, :math:`\theta_{old} \leftarrow \theta` on every
    K-th step and no change between. A subclass of ``SoftUpdate``, so TorchRL's trainers
    and checks see the targets updated. The update count is in :meth:`state_dict`: a
    resumed run keeps the copies' rhythm.

    Args:
        loss_module (VLearnLoss): the loss whose targets move.

    Keyword Args:
        tau (float, optional): :math:`\tau`, the target critics' rate, in (0, 1].
            Defaults to ``5e-3``.
        tau_pi (float, optional): :math:`\tau_\pi`, the old policy's rate, in (0, 1];
            unused with ``hard_copy_every > 0``. Defaults to ``None``: ``tau``, as
            ``SoftUpdate`` would move it.
        hard_copy_every (int, optional): copy the actor into the old policy every this
            many steps instead of averaging; ``0`` averages. Defaults to ``0``.

    Raises:
        ValueError: a rate outside (0, 1], or a negative ``hard_copy_every``.
        TypeError: a rate that is not a number, or a ``hard_copy_every`` that is not an
            integer.

    Examples:
        >>> import torch
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import IndependentNormal, MLP, ProbabilisticActor
        >>> from torchrl.modules import ValueOperator
        >>> from torchrl_vlearn.objectives import VLearnLoss, VLearnTargetUpdate
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(
        ...         torch.nn.Sequential(MLP(in_features=3, out_features=4),
        ...                             NormalParamExtractor()),
        ...         in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=IndependentNormal,
        ...     return_log_prob=True)
        >>> critic = ValueOperator(MLP(in_features=3, out_features=1),
        ...                        in_keys=["observation"])
        >>> loss = VLearnLoss(actor, critic)
        >>> updater = VLearnTargetUpdate(loss, tau=5e-3, tau_pi=5e-2)
        >>> with torch.no_grad():  # the actor one step ahead of pi_old
        ...     _ = loss.actor_network_params.data.apply_(lambda p: p.add_(1.0))
        >>> updater.step()  # pi_old moves 5% of the way
        >>> gap = loss.actor_network_params.data - loss.target_actor_network_params.data
        >>> sorted({round(v.max().item(), 4) for v in gap.values(True, True)})
        [0.95]
    """

    def __init__(
        self,
        loss_module,
        *,
        tau: float = 5e-3,
        tau_pi: float | None = None,
        hard_copy_every: int = 0,
    ) -> None:
        tau = _check_rate("tau", tau, "the target critics' step toward the critics")
        if isinstance(hard_copy_every, bool) or not isinstance(hard_copy_every, int):
            raise TypeError(
                f"hard_copy_every={hard_copy_every!r}: expected an integer, the updates "
                "between copies of the actor into the old policy (0: Polyak averaging)."
            )
        if hard_copy_every < 0:
            raise ValueError(
                f"hard_copy_every={hard_copy_every!r}: expected 0 (Polyak averaging at "
                "tau_pi) or a positive number of updates between copies."
            )
        if hard_copy_every == 0:  # a hard copy does not read the rate
            tau_pi = _check_rate(
                "tau_pi",
                tau if tau_pi is None else tau_pi,
                "the old policy's step toward the actor",
            )
        super().__init__(loss_module, tau=tau)
        self.loss, self.tau, self.tau_pi = loss_module, tau, tau_pi
        self.hard_copy_every, self.updates = hard_copy_every, 0

    @torch.no_grad()
    def step_critic(self) -> None:
        """The critics' targets alone (e.g. after a step that trained only the critic)."""
        loss = self.loss
        loss.target_value_network_params.data.lerp_(
            loss.value_network_params.data, self.tau
        )

    @torch.no_grad()
    def step(self) -> None:
        """The critics' targets, then the old policy (averaged, or copied on schedule)."""
        loss = self.loss
        self.step_critic()
        self.updates += 1
        old, current = (
            loss.target_actor_network_params.data,
            loss.actor_network_params.data,
        )
        if self.hard_copy_every == 0:
            old.lerp_(current, self.tau_pi)
        elif self.updates % self.hard_copy_every == 0:
            old.copy_(current)

    def state_dict(self) -> dict:
        return {**super().state_dict(), "updates": self.updates}

    def load_state_dict(self, state_dict) -> None:
        super().load_state_dict(state_dict)
        self.updates = state_dict.get("updates", self.updates)
