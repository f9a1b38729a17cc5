"""TensorDict modules of torchrl_vlearn: the TRPL trust-region projections (SPEC §5) and
running observation normalisation."""

from __future__ import annotations

from torchrl_vlearn.modules._projection_math import (
    gaussian_entropy,
    gaussian_kl,
    project as trpl_project,
    trust_region_distance,
)
from torchrl_vlearn.modules.observation_norm import (
    NormalizedObservation,
    RunningObservationNorm,
)
from torchrl_vlearn.modules.trpl import (
    EntropyControl,
    GaussianProjection,
    TRPLProjection,
)

__all__ = [
    "EntropyControl",
    "GaussianProjection",
    "NormalizedObservation",
    "RunningObservationNorm",
    "TRPLProjection",
    "gaussian_entropy",
    "gaussian_kl",
    "trpl_project",
    "trust_region_distance",
]
