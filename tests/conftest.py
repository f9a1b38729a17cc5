"""Shared builders of the tests: tiny actors, critics and replay batches."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from tensordict.nn import NormalParamExtractor, TensorDictModule
from torch import nn
from torchrl.modules import IndependentNormal, ProbabilisticActor, TanhNormal

OBS_DIM, ACT_DIM, BATCH = 3, 2, 16


class _CholeskyHead(nn.Module):
    """Linear map to a mean and a Cholesky factor with a positive diagonal."""

    def __init__(self, obs_dim: int, act_dim: int) -> None:
        super().__init__()
        self.act_dim = act_dim
        self.linear = nn.Linear(obs_dim, act_dim + act_dim * act_dim)

    def forward(self, obs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        out = self.linear(obs)
        loc, raw = out[..., : self.act_dim], out[..., self.act_dim :]
        raw = raw.unflatten(-1, (self.act_dim, self.act_dim))
        diag = nn.functional.softplus(raw.diagonal(dim1=-2, dim2=-1)) + 0.1
        return loc, raw.tril(-1) + torch.diag_embed(diag)


def make_actor(family: str = "normal", obs_dim: int = OBS_DIM, act_dim: int = ACT_DIM):
    """A linear ProbabilisticActor over ``family``: ``normal``, ``tanh`` or ``full``."""
    if family == "full":
        module = TensorDictModule(
            _CholeskyHead(obs_dim, act_dim),
            in_keys=["observation"],
            out_keys=["loc", "scale_tril"],
        )
        return ProbabilisticActor(
            module,
            in_keys=["loc", "scale_tril"],
            distribution_class=torch.distributions.MultivariateNormal,
            return_log_prob=True,
        )
    module = TensorDictModule(
        nn.Sequential(
            nn.Linear(obs_dim, 2 * act_dim), NormalParamExtractor(scale_mapping="exp")
        ),
        in_keys=["observation"],
        out_keys=["loc", "scale"],
    )
    dist_class = {"normal": IndependentNormal, "tanh": TanhNormal}[family]
    return ProbabilisticActor(
        module,
        in_keys=["loc", "scale"],
        distribution_class=dist_class,
        return_log_prob=True,
    )


def make_critic(obs_dim: int = OBS_DIM) -> TensorDictModule:
    """A linear state-value network writing ``state_value``."""
    return TensorDictModule(
        nn.Linear(obs_dim, 1), in_keys=["observation"], out_keys=["state_value"]
    )


def make_batch(actor, batch_size: int = BATCH, seed: int = 0) -> TensorDict:
    """Transitions whose actions the actor sampled, as a collector stores them."""
    generator = torch.Generator().manual_seed(seed)
    obs = torch.randn(batch_size, OBS_DIM, generator=generator)
    with torch.no_grad():
        batch = actor(TensorDict(observation=obs, batch_size=[batch_size]))
    terminated = torch.zeros(batch_size, 1, dtype=torch.bool)
    truncated = torch.zeros(batch_size, 1, dtype=torch.bool)
    terminated[0] = True
    truncated[1] = True
    batch["next"] = TensorDict(
        observation=torch.randn(batch_size, OBS_DIM, generator=generator),
        reward=torch.randn(batch_size, 1, generator=generator),
        terminated=terminated,
        truncated=truncated,
        done=terminated | truncated,
        batch_size=[batch_size],
    )
    return batch


@pytest.fixture
def tiny_actor():
    torch.manual_seed(0)
    return make_actor("normal")


@pytest.fixture
def tiny_critic():
    torch.manual_seed(1)
    return make_critic()


@pytest.fixture
def batch(tiny_actor):
    torch.manual_seed(2)
    return make_batch(tiny_actor)
