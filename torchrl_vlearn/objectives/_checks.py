"""Construction-time checks of :class:`~torchrl_vlearn.objectives.VLearnLoss`.

Kept out of ``vlearn.py`` so that the loss module holds the loss only (STYLE §1).
"""

from __future__ import annotations

import math

from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
)
from tensordict.utils import NestedKey
from torch.distributions import MultivariateNormal
from torchrl.modules import IndependentNormal, TanhNormal

from torchrl_vlearn.objectives._targets import _ENSEMBLE_REDUCTIONS, _TARGETS

# Distribution class -> (keyword of its scale argument, is it a Cholesky factor).
_GAUSSIANS = {
    IndependentNormal: ("scale", False),
    TanhNormal: ("scale", False),
    MultivariateNormal: ("scale_tril", True),
}
_LOSS_FUNCTIONS = ("l1", "l2", "smooth_l1")


def _last_probabilistic_module(actor) -> ProbabilisticTensorDictModule:
    if isinstance(actor, ProbabilisticTensorDictSequential):
        for module in reversed(list(actor.modules())):
            if isinstance(module, ProbabilisticTensorDictModule):
                return module
    raise TypeError(
        "VLearnLoss needs a ProbabilisticActor (a ProbabilisticTensorDictSequential) "
        f"as actor_network, got {type(actor).__name__}. Wrap the network as "
        "ProbabilisticActor(module, in_keys=['loc', 'scale'], "
        "distribution_class=IndependentNormal, return_log_prob=True)."
    )


def _gaussian_of(actor) -> tuple[type, dict, str, bool, dict[str, NestedKey]]:
    """Reads the actor's Gaussian family; raises if VLearnLoss cannot project it."""
    module = _last_probabilistic_module(actor)
    dist_class = module.distribution_class
    match = [
        cls
        for cls in _GAUSSIANS
        if isinstance(dist_class, type) and issubclass(dist_class, cls)
    ]
    if not match:
        raise TypeError(
            f"VLearnLoss projects Gaussian policies; the actor's distribution_class is "
            f"{getattr(dist_class, '__name__', dist_class)}. Use IndependentNormal, "
            "TanhNormal or torch.distributions.MultivariateNormal (with scale_tril)."
        )
    scale_kwarg, full = _GAUSSIANS[match[0]]
    kwargs = dict(module.distribution_kwargs or {})
    if kwargs.get("tanh_loc", False):
        raise ValueError(
            "VLearnLoss projects the Gaussian the actor writes at 'loc', so the "
            "distribution must not transform it: set distribution_kwargs['tanh_loc'] "
            "to False."
        )
    in_keys = dict(zip(module.dist_keys, module.in_keys))
    if "loc" not in in_keys or scale_kwarg not in in_keys:
        raise TypeError(
            f"The actor's {match[0].__name__} must read 'loc' and {scale_kwarg!r} from "
            f"the tensordict; its distribution keys are {list(in_keys)}."
        )
    return dist_class, kwargs, scale_kwarg, full, in_keys


def _as_tuple(key: NestedKey) -> tuple[str, ...]:
    return key if isinstance(key, tuple) else (key,)


def _check_options(critic_loss, ratio_clip, loss_function, reduction, num_value_nets):
    if critic_loss not in _TARGETS:
        raise ValueError(
            f"critic_loss={critic_loss!r}; choose one of {sorted(_TARGETS)}."
        )
    if not ratio_clip > 0:
        raise ValueError(
            f"ratio_clip={ratio_clip!r}; the truncation level must be > 0."
        )
    if loss_function not in _LOSS_FUNCTIONS:
        raise ValueError(
            f"loss_function={loss_function!r}; choose one of {list(_LOSS_FUNCTIONS)}."
        )
    if reduction not in ("mean", "sum", "none"):
        raise ValueError(f"reduction={reduction!r}; choose 'mean', 'sum' or 'none'.")
    if num_value_nets < 1:
        raise ValueError(f"num_value_nets={num_value_nets!r}; use at least 1 critic.")


def _check_ensemble_reductions(
    critic: str, advantage: str, pessimism: float | None
) -> None:
    for name, reduction in (
        ("ensemble_reduction", critic),
        ("advantage_ensemble_reduction", advantage),
    ):
        if reduction not in _ENSEMBLE_REDUCTIONS:
            raise ValueError(
                f"{name}={reduction!r}; choose one of {list(_ENSEMBLE_REDUCTIONS)} "
                "(SPEC §3 uses 'min')."
            )
    if ("pessimistic" in (critic, advantage)) != (pessimism is not None):
        raise ValueError(
            f"ensemble_pessimism={pessimism!r} with ensemble_reduction={critic!r} and "
            f"advantage_ensemble_reduction={advantage!r}: the pessimism coefficient is "
            "used by the 'pessimistic' reduction only, and that reduction needs one "
            "(e.g. ensemble_pessimism=0.5, halfway between the twins' mean and min)."
        )
    if pessimism is not None and not math.isfinite(pessimism):
        raise ValueError(
            f"ensemble_pessimism={pessimism!r}; it must be a finite number."
        )
