"""Losses: :class:`VLearnLoss`, the Vlearn objective as a TorchRL LossModule, and its
truncated importance weights (:func:`importance_weights`) and the off-policy GAE of
its actor (:func:`retrace_advantage`)."""

from __future__ import annotations

from torchrl_vlearn.objectives._targets import importance_weights, retrace_advantage
from torchrl_vlearn.objectives.vlearn import VLearnLoss

__all__ = ["VLearnLoss", "importance_weights", "retrace_advantage"]
