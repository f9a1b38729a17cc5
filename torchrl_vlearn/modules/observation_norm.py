"""Running observation normalisation, applied when the networks read, never to stored data.

SimBa (Lee et al., 2024) normalises every network input with running statistics of the
observations seen so far (its "RSNorm"). The replay buffer keeps raw observations, so a
transition collected early is normalised with today's statistics, as the networks of
today expect, rather than with the statistics it happened to be stored under (which is
what an environment transform such as TorchRL's ``VecNorm`` would do).

Two pieces:

- :class:`RunningObservationNorm`: the statistics (buffers, so they follow ``.to()`` and
  ``state_dict``) with ``update`` (exact parallel-Welford merge of a batch) and
  ``forward`` (normalise a tensor);
- :class:`NormalizedObservation`: a ``TensorDictModuleBase`` that runs a module on
  normalised observations, leaving the caller's observation entries untouched.
"""

from __future__ import annotations

import torch
from tensordict import NestedKey, TensorDictBase
from tensordict.nn import TensorDictModuleBase
from torch import nn

__all__ = ["NormalizedObservation", "RunningObservationNorm"]


class RunningObservationNorm(nn.Module):
    """Running mean and variance of observations; ``forward`` standardises with them.

    Args:
        shape (int or tuple): the observation's feature shape, e.g. ``223`` for dog.

    Keyword Args:
        eps (float): added to the variance before the square root. Defaults to ``1e-6``.
        clip (float): normalised values are clipped to ``[-clip, clip]``. Defaults to
            ``10.0``.

    Until the first :meth:`update` the statistics are ``mean=0, var=1`` (the identity).

    Examples:
        >>> norm = RunningObservationNorm(3)
        >>> norm.update(torch.tensor([[0.0, 10.0, 1.0], [2.0, 30.0, 1.0]]))
        >>> norm.loc  # float64 statistics
        tensor([ 1., 20.,  1.], dtype=torch.float64)
        >>> norm(torch.tensor([[2.0, 30.0, 1.0]])).round(decimals=4)  # eps in the scale
        tensor([[1., 1., 0.]])
    """

    loc: torch.Tensor
    var: torch.Tensor
    count: torch.Tensor

    def __init__(
        self, shape: int | tuple[int, ...], *, eps: float = 1e-6, clip: float = 10.0
    ) -> None:
        super().__init__()
        shape = (shape,) if isinstance(shape, int) else tuple(shape)
        self.eps, self.clip = eps, clip
        # float64 statistics: millions of merged samples lose no precision.
        self.register_buffer("loc", torch.zeros(shape, dtype=torch.float64))
        self.register_buffer("var", torch.ones(shape, dtype=torch.float64))
        self.register_buffer("count", torch.zeros((), dtype=torch.float64))

    @torch.no_grad()
    def update(self, observation: torch.Tensor) -> None:
        """Merge a batch (any leading dims) into the statistics, exactly (Chan et al.)."""
        feature_shape = self.loc.shape
        if observation.shape[observation.ndim - len(feature_shape) :] != feature_shape:
            raise ValueError(
                f"RunningObservationNorm.update: observation of shape "
                f"{tuple(observation.shape)} does not end in the normaliser's feature "
                f"shape {tuple(feature_shape)}; build it with the observation spec's "
                "last dims."
            )
        x = observation.detach().reshape(-1, *feature_shape).to(torch.float64)
        if not torch.isfinite(x).all():
            raise ValueError(
                "RunningObservationNorm.update: the observation batch holds NaN or inf; "
                "the environment produced a non-finite observation."
            )
        n = x.shape[0]
        if n == 0:
            return
        batch_loc = x.mean(0)
        batch_var = x.var(0, unbiased=False)
        total = self.count + n
        delta = batch_loc - self.loc
        first = self.count == 0
        merged_m2 = (
            self.var * self.count
            + batch_var * n
            + delta.square() * self.count * n / total
        )
        self.loc.copy_(torch.where(first, batch_loc, self.loc + delta * n / total))
        self.var.copy_(torch.where(first, batch_var, merged_m2 / total))
        self.count.copy_(total)

    def forward(self, observation: torch.Tensor) -> torch.Tensor:
        scale = (self.var + self.eps).sqrt()
        normalized = (observation - self.loc.to(observation.dtype)) / scale.to(
            observation.dtype
        )
        return normalized.clamp(-self.clip, self.clip)


class NormalizedObservation(TensorDictModuleBase):
    """Run ``module`` on a tensordict whose observations are normalised by ``norm``.

    The caller's tensordict keeps its raw observations (a collector stores them); the
    module's outputs are written back into it.

    Args:
        module (TensorDictModuleBase): reads ``observation_keys`` (e.g. an actor).
        norm (RunningObservationNorm): the statistics; shared, never updated here.

    Keyword Args:
        observation_keys (list of nested keys): the entries to normalise. Defaults to
            ``["observation"]``.

    Examples:
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import TensorDictModule
        >>> norm = RunningObservationNorm(2)
        >>> norm.update(torch.tensor([[0.0, 0.0], [2.0, 4.0]]))
        >>> double = TensorDictModule(lambda x: 2 * x, ["observation"], ["out"])
        >>> td = NormalizedObservation(double, norm)(
        ...     TensorDict(observation=torch.tensor([[2.0, 4.0]]), batch_size=[1])
        ... )
        >>> td["out"].round(decimals=4), td["observation"]
        (tensor([[2., 2.]]), tensor([[2., 4.]]))
    """

    def __init__(
        self,
        module: TensorDictModuleBase,
        norm: RunningObservationNorm,
        *,
        observation_keys: list[NestedKey] | None = None,
    ) -> None:
        super().__init__()
        self.module, self.norm = module, norm
        self.observation_keys = list(observation_keys or ["observation"])
        self.in_keys = list(module.in_keys)
        self.out_keys = list(module.out_keys)

    def normalize(self, tensordict: TensorDictBase) -> TensorDictBase:
        """A shallow copy of ``tensordict`` with its observation entries normalised."""
        normalized = tensordict.copy()
        for key in self.observation_keys:
            if key in normalized.keys(include_nested=True):
                normalized.set(key, self.norm(normalized.get(key)))
        return normalized

    def forward(self, tensordict: TensorDictBase, **kwargs) -> TensorDictBase:
        out = self.module(self.normalize(tensordict), **kwargs)
        return tensordict.update(out.select(*self.out_keys, strict=False))
