"""Losses: :class:`VLearnLoss`, the Vlearn objective as a TorchRL LossModule, and its
truncated importance weights (:func:`importance_weights`)."""

from __future__ import annotations

from torchrl_vlearn.objectives._targets import importance_weights
from torchrl_vlearn.objectives.vlearn import VLearnLoss

__all__ = ["VLearnLoss", "importance_weights"]
