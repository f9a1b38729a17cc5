"""Losses: :class:`VLearnLoss`, the Vlearn objective as a TorchRL LossModule, and its
truncated importance weights (:func:`importance_weights`), the off-policy GAE of its
actor (:func:`retrace_advantage`) and the off-policy :math:`\lambda`-return of its
critic (:func:`off_policy_lambda_return`); :class:`VLearnTargetUpdate`, its target critics
and old policy at their own rates; and :class:`AdaptivePessimism`, which moves its
ensemble's pessimism toward no bias against training episodes' returns."""

from __future__ import annotations

from torchrl_vlearn.objectives._targets import (
    importance_weights,
    off_policy_lambda_return,
    retrace_advantage,
)
from torchrl_vlearn.objectives.pessimism import (
    AdaptivePessimism,
    discounted_return_to_go,
    value_error,
)
from torchrl_vlearn.objectives.target_update import VLearnTargetUpdate
from torchrl_vlearn.objectives.vlearn import VLearnLoss

__all__ = [
    "AdaptivePessimism",
    "VLearnLoss",
    "VLearnTargetUpdate",
    "discounted_return_to_go",
    "importance_weights",
    "off_policy_lambda_return",
    "retrace_advantage",
    "value_error",
]
