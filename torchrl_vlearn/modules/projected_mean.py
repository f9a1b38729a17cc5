"""The deterministic evaluation policy of Vlearn: the mode of the projected policy."""

from __future__ import annotations

from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

__all__ = ["ProjectedMeanPolicy"]


class ProjectedMeanPolicy(TensorDictModuleBase):
    r"""Acts with the mode of :math:`\tilde\pi(\cdot|s)`, the current policy projected
    onto the trust region around the old one (SPEC §4: evaluate with the mean of the
    projected policy), through the loss's own projection.

    The actor's raw mean can lie outside the trust region that every ratio of the loss
    was computed in; this policy acts as the loss scores. For a
    :class:`~torchrl.modules.TanhNormal` actor the mode is :math:`\tanh` of the
    projected mean.

    Args:
        loss (VLearnLoss): its actor, old policy and projection; reads the actor's
            ``in_keys`` and writes the loss's ``tensor_keys.action``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import IndependentNormal, MLP, ProbabilisticActor
        >>> from torchrl.modules import ValueOperator
        >>> from torchrl_vlearn.modules import ProjectedMeanPolicy, TRPLProjection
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
        >>> loss = VLearnLoss(actor, critic, projection=TRPLProjection("kl", 0.05, 0.005))
        >>> updater = VLearnTargetUpdate(loss, tau_pi=0.05)  # moves pi_old
        >>> policy = ProjectedMeanPolicy(loss)
        >>> policy(TensorDict(observation=torch.randn(5, 3), batch_size=[5]))["action"].shape
        torch.Size([5, 2])
    """

    def __init__(self, loss) -> None:
        super().__init__()
        self.loss = loss
        self.in_keys = list(loss.actor_network.in_keys)
        self.out_keys = [loss.tensor_keys.action]

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        dist = self.loss.projected_dist(tensordict)
        # TorchRL's distributions give their mode as deterministic_sample; torch's
        # MultivariateNormal has its mean
        action = getattr(dist, "deterministic_sample", None)
        tensordict.set(self.out_keys[0], dist.mean if action is None else action)
        return tensordict
