"""Data helpers of torchrl_vlearn: behaviour densities of random warm-up actions."""

from __future__ import annotations

from torchrl_vlearn.data.warmup import random_action_mask, uniform_log_prob

__all__ = ["random_action_mask", "uniform_log_prob"]
