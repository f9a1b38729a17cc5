"""Vlearn in TorchRL's trainer and config system.

:class:`VLearnTrainer` is a :class:`torchrl.trainers.Trainer` assembled from hooks, as
TorchRL's ``SACTrainer``. Importing this package stores the hydra configs ``loss: vlearn``,
``trainer: vlearn`` and ``projection: trpl`` in the ``ConfigStore``, next to TorchRL's own
(see :mod:`torchrl_vlearn.trainers.configs`).
"""

from __future__ import annotations

from torchrl_vlearn.trainers.configs import (
    _register_configs,
    EntropyControlConfig,
    TRPLProjectionConfig,
    VLearnLossConfig,
    VLearnTrainerConfig,
)
from torchrl_vlearn.trainers.hooks import (
    random_action_mask,
    RandomActionLogProb,
    TransitionReplayBuffer,
    uniform_log_prob,
    VLearnOptimizationStepper,
)
from torchrl_vlearn.trainers.vlearn import VLearnTrainer

__all__ = [
    "EntropyControlConfig",
    "RandomActionLogProb",
    "TRPLProjectionConfig",
    "TransitionReplayBuffer",
    "VLearnLossConfig",
    "VLearnOptimizationStepper",
    "VLearnTrainer",
    "VLearnTrainerConfig",
    "random_action_mask",
    "uniform_log_prob",
]

_register_configs()
