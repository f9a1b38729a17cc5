"""Construction-time checks of :class:`~torchrl_vlearn.objectives.VLearnLoss`.

and of the batches it is given. Kept out of ``vlearn.py`` so that the loss module holds
the loss only (STYLE §1).
"""

from __future__ import annotations

import math

import torch
from tensordict import TensorDictBase
from tensordict.nn import (
    ProbabilisticTensorDictModule,
    ProbabilisticTensorDictSequential,
)
from tensordict.utils import NestedKey
from torch.distributions import MultivariateNormal
from torchrl.modules import IndependentNormal, TanhNormal

from torchrl_vlearn.objectives._targets import (
    _ENSEMBLE_REDUCTIONS,
    _POLICY_GRADIENTS,
    _TARGETS,
)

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


def _check_projection(projection, dist_class: type, full: bool) -> None:
    if projection is not None and (projection.cov_type == "full") != full:
        raise ValueError(
            f"The projection has cov_type={projection.cov_type!r} but the actor's "
            f"{dist_class.__name__} has a {'full' if full else 'diagonal'} "
            f"covariance; build it with cov_type={'full' if full else 'diag'!r}."
        )


def _check_estimators(
    policy_gradient: str,
    dual_clip: float,
    ratio_clip: float,
    critic_loss: str,
    *,
    advantage_lambda: float,
    critic_lambda: float,
) -> None:
    """The actor's estimator and the two λ options."""
    if policy_gradient not in _POLICY_GRADIENTS:
        raise ValueError(
            f"policy_gradient={policy_gradient!r}; choose one of "
            f"{list(_POLICY_GRADIENTS)} (SPEC §4 uses 'ratio')."
        )
    if policy_gradient == "dual_clip" and not dual_clip >= ratio_clip:
        raise ValueError(
            f"dual_clip={dual_clip!r}: the negative-advantage truncation must be at "
            f"least ratio_clip={ratio_clip!r} (equal gives the 'ratio' estimator)."
        )
    for name, lmbda in (
        ("advantage_lambda", advantage_lambda),
        ("critic_lambda", critic_lambda),
    ):
        if not 0.0 <= lmbda <= 1.0:
            raise ValueError(
                f"{name}={lmbda!r}: lambda must be in [0, 1] (0 is the paper's "
                "one-step estimate)."
            )
    if critic_lambda > 0 and critic_loss != "wis":
        # V-trace and the unweighted ablation have targets of their own; summing
        # V-trace-weighted TD errors into them would be neither variant.
        raise ValueError(
            f"critic_lambda={critic_lambda!r} is Vlearn's weighted target "
            f"(critic_loss='wis'); critic_loss={critic_loss!r} keeps its one-step "
            "target. Use critic_loss='wis' or critic_lambda=0."
        )


def _check_batch(
    tensordict: TensorDictBase,
    keys,
    value_in_keys: list[NestedKey],
    *,
    slice_option: tuple[str, float] | None,
    check_values: bool,
) -> None:
    """The entries VLearnLoss reads, and (``check_values``) their values.

    Args:
        tensordict: the minibatch.
        keys: the loss's ``tensor_keys``.
        value_in_keys: what the value network reads, at ``s`` and under ``"next"``.
        slice_option: ``(name, value)`` of the λ option that needs trajectory slices,
            or ``None``.
        check_values: also the checks that read values (they sync with the device).
    """
    behaviour = tensordict.get(keys.behaviour_log_prob, None)
    if behaviour is None:
        raise KeyError(
            f"VLearnLoss needs the behaviour log-prob at "
            f"{keys.behaviour_log_prob!r}; the batch has none. Collect with "
            "ProbabilisticActor(..., return_log_prob=True), and give random "
            "warm-up actions their real density (uniform: -sum(log(high - low)))."
        )
    if behaviour.requires_grad:
        raise ValueError(
            f"The behaviour log-prob at {keys.behaviour_log_prob!r} requires grad: "
            "it must be a constant stored at collection time. Collect under "
            "torch.no_grad() or store it with .detach()."
        )
    for key in (keys.action, *value_in_keys):
        if tensordict.get(key, None) is None:
            raise KeyError(f"VLearnLoss needs {key!r} in the batch; it is missing.")
    for key in (keys.reward, keys.done, keys.terminated, *value_in_keys):
        if tensordict.get(("next", *_as_tuple(key)), None) is None:
            raise KeyError(
                f"VLearnLoss needs ('next', {key!r}) in the batch; it is missing. "
                "Store whole transitions (the collector's output, with its 'next' "
                "entries)."
            )
    if slice_option is not None:
        _check_slices(tensordict, keys, value_in_keys, slice_option, check_values)
    if check_values:
        for key in (keys.behaviour_log_prob, ("next", keys.reward)):
            if not bool(torch.isfinite(tensordict.get(key)).all()):
                raise ValueError(
                    f"The batch has non-finite values at {key!r}. Check the "
                    "collector (a zero-density behaviour action gives -inf)."
                )


def _check_slices(
    tensordict: TensorDictBase,
    keys,
    value_in_keys: list[NestedKey],
    slice_option: tuple[str, float],
    check_values: bool,
) -> None:
    """A λ estimate: the batch's last dimension must be time."""
    name, value = slice_option
    option = f"{name}={value}"
    if tensordict.batch_dims < 2:
        raise ValueError(
            f"{option} sums TD errors along replayed trajectory slices, so the "
            "batch must be [num_slices, time]; it has "
            f"batch_size={list(tensordict.batch_size)}. Sample with "
            "SliceSampler(slice_len=..., output_layout='batch_time') (the recipes: "
            f"replay_buffer.slice_len), or set {name}=0."
        )
    if not check_values:
        return
    # Within a trajectory, step t's next state is step t+1's state: a flat batch
    # reshaped to [slices, time], or slices across episode ends, would break this.
    earlier, later = tensordict[..., :-1], tensordict[..., 1:]
    done = earlier.get(("next", keys.done)).reshape(earlier.shape)
    for key in value_in_keys:
        nxt, now = earlier.get(("next", *_as_tuple(key))), later.get(key)
        same = torch.isclose(nxt, now).flatten(earlier.batch_dims).all(-1)
        if not bool((same | done).all()):
            raise ValueError(
                f"{option}: the batch is not "
                f"trajectory slices along its last dimension: ('next', {key!r}) at "
                f"step t differs from {key!r} at step t+1 where the episode goes "
                "on. Sample with SliceSampler(slice_len=..., "
                "output_layout='batch_time', traj_key=('collector', 'traj_ids')), "
                "which keeps each slice inside one trajectory."
            )
