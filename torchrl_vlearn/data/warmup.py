"""Behaviour densities of random warm-up actions (SPEC §6).

A collector's ``init_random_frames`` takes uniformly random actions and leaves the policy
outputs of those steps (``action_log_prob``, ``loc``, ``scale``) zero-filled. Vlearn's
importance weights need the real behaviour density of every stored action, so these
transitions must be given the uniform log-density before they reach the replay buffer.
"""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor

__all__ = ["random_action_mask", "uniform_log_prob"]


def uniform_log_prob(action_spec) -> float:
    r"""Log density of an action drawn uniformly on the spec's box, :math:`-\sum\log(h - l)`.

    This is the behaviour log-density of the random actions a collector takes during
    ``init_random_frames`` (``env.rand_action`` samples the box uniformly). It is measured
    in the action space itself, the space in which the actor's ``log_prob`` scores stored
    actions (the squashed space for ``TanhNormal``).

    Args:
        action_spec (TensorSpec): a bounded continuous spec; its batch dimensions, if any,
            must be removed (``env.full_action_spec_unbatched["action"]``).

    Raises:
        ValueError: if the spec has no finite box.

    Examples:
        >>> from torchrl.data import Bounded
        >>> round(uniform_log_prob(Bounded(-1.0, 1.0, shape=(3,))), 4)  # -3 log 2
        -2.0794
    """
    space = getattr(action_spec, "space", None)
    low, high = getattr(space, "low", None), getattr(space, "high", None)
    if low is None or high is None or not bool(torch.isfinite(high - low).all()):
        raise ValueError(
            f"Random warm-up actions need a bounded action spec to have a density; got "
            f"{type(action_spec).__name__}. Use a Bounded action spec or set "
            "init_random_frames=0."
        )
    return float(-torch.log(high - low).sum())


def random_action_mask(batch: TensorDictBase, scale_key: NestedKey = "scale") -> Tensor:
    """Which transitions of a collected batch were random actions, from their scale.

    A collector leaves the policy outputs of ``init_random_frames`` steps zero-filled, and a
    zero scale (std or Cholesky factor) is impossible for a Gaussian policy, so a
    transition whose scale entries are all zero was not sampled by the policy.

    Args:
        batch (TensorDictBase): collected transitions, of any batch shape.
        scale_key (NestedKey, optional): where the actor writes its scale. Defaults to
            ``"scale"``.

    Returns:
        A boolean tensor of the batch shape.

    Raises:
        KeyError: if the batch has no entry at ``scale_key``.

    Examples:
        >>> batch = TensorDict(scale=torch.tensor([[0.0, 0.0], [0.5, 1.0]]), batch_size=[2])
        >>> random_action_mask(batch).tolist()
        [True, False]
    """
    scale = batch.get(scale_key, None)
    if scale is None:
        raise KeyError(
            f"Cannot tell random warm-up transitions apart: the batch has no {scale_key!r}. "
            "Collect with an actor that writes its scale (ProbabilisticActor with "
            "in_keys=['loc', 'scale']), or pass the actor's scale key as scale_key."
        )
    return scale.flatten(batch.batch_dims).eq(0).all(-1)
