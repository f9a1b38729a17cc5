"""TensorDict modules of torchrl_vlearn: the TRPL trust-region projections (SPEC §5),
Vlearn's evaluation policy (the projected policy's mode), running observation
normalisation, and stacked-parameter ensembles (SimBa's residual block included)."""

from __future__ import annotations

from torchrl_vlearn.modules._projection_math import (
    gaussian_entropy,
    gaussian_kl,
    project as trpl_project,
    trust_region_distance,
)
from torchrl_vlearn.modules.ensemble import ResidualBlock, stacked_forward
from torchrl_vlearn.modules.observation_norm import (
    NormalizedObservation,
    RunningObservationNorm,
)
from torchrl_vlearn.modules.projected_mean import ProjectedMeanPolicy
from torchrl_vlearn.modules.trpl import (
    EntropyControl,
    GaussianProjection,
    TRPLProjection,
)

__all__ = [
    "EntropyControl",
    "GaussianProjection",
    "NormalizedObservation",
    "ProjectedMeanPolicy",
    "ResidualBlock",
    "RunningObservationNorm",
    "TRPLProjection",
    "gaussian_entropy",
    "gaussian_kl",
    "stacked_forward",
    "trpl_project",
    "trust_region_distance",
]
