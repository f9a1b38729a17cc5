"""Losses: :class:`VLearnLoss`, the Vlearn objective as a TorchRL LossModule."""

from __future__ import annotations

from torchrl_vlearn.objectives.vlearn import VLearnLoss

__all__ = ["VLearnLoss"]
