"""Losses: :class:`VLearnLoss`, the Vlearn objective as a TorchRL LossModule, and its
truncated importance weights (:func:`importance_weights`), the off-policy GAE of its
actor (:func:`retrace_advantage`) and the off-policy :math:`\lambda`-return of its
critic (:func:`off_policy_lambda_return`)."""

from __future__ import annotations

from torchrl_vlearn.objectives._targets import (
    importance_weights,
    off_policy_lambda_return,
    retrace_advantage,
)
from torchrl_vlearn.objectives.vlearn import VLearnLoss

__all__ = [
    "VLearnLoss",
    "importance_weights",
    "off_policy_lambda_return",
    "retrace_advantage",
]
