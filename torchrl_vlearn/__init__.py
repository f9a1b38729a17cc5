"""Vlearn for TorchRL: a state-value critic, weighted importance sampling and TRPL.

Subpackages:

- :mod:`torchrl_vlearn.modules`: differentiable trust-region projection layers (TRPL).
- :mod:`torchrl_vlearn.objectives`: the :class:`~torchrl_vlearn.objectives.VLearnLoss`.
"""

from __future__ import annotations

__version__ = "0.1.0"
