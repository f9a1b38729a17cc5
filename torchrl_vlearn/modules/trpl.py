"""Differentiable trust-region projection layers (TRPL) for Gaussian policies.

Otto et al., "Differentiable Trust Region Layers for Deep Reinforcement Learning", ICLR 2021;
SPEC §5. The maths lives in :mod:`torchrl_vlearn.modules._projection_math`; this file holds the
modules: :class:`GaussianProjection` on tensors and :class:`TRPLProjection` on tensordicts.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase
from tensordict.utils import NestedKey
from torch import Tensor, nn

from torchrl_vlearn.modules import _projection_math as pm

__all__ = ["EntropyControl", "GaussianProjection", "TRPLProjection"]

_SCHEDULES = ("constant", "linear", "exponential")


@dataclass
class EntropyControl:
    r"""Entropy bound :math:`\beta_t` applied after the projection (SPEC §5, off by default).

    If :math:`H(\tilde p) < \beta_t` (or always, with ``equality=True``) the std (diag) or
    Cholesky factor (full) is scaled by :math:`\exp((\beta_t - H)/k)`, which sets the entropy to
    exactly :math:`\beta_t`.

    Schedules of :math:`\beta_t` over the projection's step counter :math:`t`:

    - ``"constant"``: :math:`\beta_t = \beta_{target}`;
    - ``"linear"``: from ``initial`` to ``target`` in ``total_steps``, then constant;
    - ``"exponential"``: :math:`\beta_t = \beta_{target} + (\beta_{init} - \beta_{target})
      \cdot \mathrm{decay}^t`.

    Args:
        target (float): the entropy bound :math:`\beta` reached at the end of the schedule.

    Keyword Args:
        initial (float, optional): :math:`\beta_0` for the linear and exponential schedules.
            Defaults to ``None`` (required for those schedules).
        schedule (str, optional): one of ``"constant"``, ``"linear"``, ``"exponential"``.
            Defaults to ``"constant"``.
        total_steps (int, optional): length of the linear schedule. Defaults to ``1``.
        decay (float, optional): per-step factor of the exponential schedule, in (0, 1).
            Defaults to ``0.999``.
        equality (bool, optional): enforce :math:`H = \beta_t` instead of
            :math:`H \ge \beta_t`. Defaults to ``False``.
    """

    target: float
    initial: float | None = None
    schedule: str = "constant"
    total_steps: int = 1
    decay: float = 0.999
    equality: bool = False

    def __post_init__(self):
        if self.schedule not in _SCHEDULES:
            raise ValueError(
                f"EntropyControl schedule={self.schedule!r}; choose one of {list(_SCHEDULES)}."
            )
        if not math.isfinite(self.target):
            raise ValueError(f"EntropyControl target={self.target!r} must be finite.")
        if self.schedule != "constant" and self.initial is None:
            raise ValueError(
                f"EntropyControl schedule={self.schedule!r} needs initial=<entropy at step 0>."
            )
        if self.total_steps < 1:
            raise ValueError(
                f"EntropyControl total_steps={self.total_steps} must be >= 1."
            )
        if not 0.0 < self.decay < 1.0:
            raise ValueError(f"EntropyControl decay={self.decay} must lie in (0, 1).")

    def bound(self, step: Tensor) -> Tensor:
        """:math:`\\beta_t` at the (tensor) step counter, without a host sync."""
        step = step.to(torch.get_default_dtype())
        if self.schedule == "constant":
            return torch.full_like(step, self.target)
        if self.schedule == "linear":
            frac = (step / self.total_steps).clamp(max=1.0)
            return self.initial + (self.target - self.initial) * frac
        return self.target + (self.initial - self.target) * self.decay**step


def _check_bound(name: str, value) -> float:
    if isinstance(value, Tensor):
        if value.numel() != 1:
            raise ValueError(
                f"{name} must be a scalar; got a tensor of shape {tuple(value.shape)}."
            )
        value = float(value)
    if not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise ValueError(
            f"{name}={value!r}; expected a finite positive number (e.g. 0.05)."
        )
    return float(value)


class GaussianProjection(nn.Module):
    r"""TRPL projection of Gaussian parameters onto a trust region, on plain tensors.

    Given the network's :math:`(\mu, \Sigma)` and the old policy's :math:`(\mu_o, \Sigma_o)`,
    returns the closest :math:`(\tilde\mu, \tilde\Sigma)` with
    :math:`d_\mu(\tilde\mu, \mu_o) \le \epsilon_\mu` and
    :math:`d_\Sigma(\tilde\Sigma, \Sigma_o) \le \epsilon_\Sigma` (SPEC §5):

    .. math::
        \tilde\mu = \frac{\mu + \omega\mu_o}{1 + \omega}, \quad
        \omega = \max\Big(0, \sqrt{d_\mu/\epsilon_\mu} - 1\Big)

    and, for the covariance, a closed-form interpolation (``"frobenius"`` on
    :math:`\Sigma`, ``"w2"`` on :math:`\Sigma^{1/2}`) or, for ``"kl"``,
    :math:`\tilde\Sigma^{-1} = (\eta\Sigma_o^{-1} + \Sigma^{-1})/(\eta + 1)` with the
    multiplier :math:`\eta` found by a batched Newton solve of ``kl_iters`` steps and
    differentiated implicitly. Where a bound holds, the output is the input.

    Args:
        kind (str): ``"kl"``, ``"w2"`` or ``"frobenius"``.
        mean_bound (float): :math:`\epsilon_\mu`.
        cov_bound (float): :math:`\epsilon_\Sigma`.

    Keyword Args:
        cov_type (str, optional): ``"diag"`` (``scale`` is the std vector) or ``"full"``
            (``scale`` is the lower Cholesky factor). Defaults to ``"diag"``.
        entropy_control (EntropyControl, optional): entropy bound applied after the
            projection. Defaults to ``None`` (off).
        kl_iters (int, optional): Newton steps of the KL multiplier solve: exactly
            this many under ``torch.compile``, on a GPU and under ``torch.func``
            transforms; at most this many on the CPU in eager mode, where the solve stops
            once converged. Defaults to ``10``.

    Examples:
        >>> import torch
        >>> proj = GaussianProjection("kl", mean_bound=0.05, cov_bound=0.005)
        >>> loc, scale = torch.zeros(8, 3), torch.ones(8, 3)
        >>> new_loc, new_scale = proj(loc + 1.0, 2.0 * scale, loc, scale)
        >>> new_loc.shape, new_scale.shape
        (torch.Size([8, 3]), torch.Size([8, 3]))
        >>> mean_part, cov_part = proj.distance(new_loc, new_scale, loc, scale)
        >>> bool(torch.allclose(cov_part, torch.full((8,), 0.005), rtol=1e-4))
        True
    """

    def __init__(
        self,
        kind: str,
        mean_bound: float,
        cov_bound: float,
        *,
        cov_type: str = "diag",
        entropy_control: EntropyControl | None = None,
        kl_iters: int = 10,
    ):
        super().__init__()
        if kind not in pm.KINDS:
            raise ValueError(f"kind={kind!r}; choose one of {list(pm.KINDS)}.")
        if cov_type not in pm.COV_TYPES:
            raise ValueError(
                f"cov_type={cov_type!r}; choose 'diag' (std vector) or 'full' (Cholesky factor)."
            )
        if entropy_control is not None and not isinstance(
            entropy_control, EntropyControl
        ):
            raise TypeError(
                f"entropy_control must be an EntropyControl or None; got {type(entropy_control).__name__}."
            )
        if not isinstance(kl_iters, int) or kl_iters < 1:
            raise ValueError(
                f"kl_iters={kl_iters!r}; expected a positive int (e.g. 10)."
            )
        self.kind = kind
        self.cov_type = cov_type
        self.mean_bound = _check_bound("mean_bound", mean_bound)
        self.cov_bound = _check_bound("cov_bound", cov_bound)
        self.entropy_control = entropy_control
        self.kl_iters = kl_iters
        # Step counter of the entropy schedule: a buffer, so it is checkpointed with the module.
        self.register_buffer("entropy_step", torch.zeros((), dtype=torch.long))
        self._inputs_checked = False

    def extra_repr(self) -> str:
        return (
            f"kind={self.kind!r}, mean_bound={self.mean_bound}, cov_bound={self.cov_bound}, "
            f"cov_type={self.cov_type!r}"
        )

    def forward(
        self, loc: Tensor, scale: Tensor, old_loc: Tensor, old_scale: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Return ``(proj_loc, proj_scale)``; the old parameters get no gradient."""
        self._check_inputs(loc, scale, old_loc, old_scale)
        proj_loc, proj_scale = pm.project(
            self.kind,
            loc,
            scale,
            old_loc,
            old_scale,
            self.mean_bound,
            self.cov_bound,
            self.cov_type,
            self.kl_iters,
        )
        if self.entropy_control is not None:
            proj_scale = self._control_entropy(proj_scale)
        return proj_loc, proj_scale

    def distance(
        self, loc: Tensor, scale: Tensor, ref_loc: Tensor, ref_scale: Tensor
    ) -> tuple[Tensor, Tensor]:
        """This kind's distance :math:`d(p, \\mathrm{ref})` as ``(mean_part, cov_part)``."""
        return pm.trust_region_distance(
            self.kind, loc, scale, ref_loc, ref_scale, self.cov_type
        )

    def step(self) -> None:
        """Advance the entropy schedule by one step (call once per update)."""
        self.entropy_step.add_(1)

    def entropy_bound(self) -> Tensor | None:
        r"""The entropy bound :math:`\beta_t` in force now (nats, the whole Gaussian), or
        ``None`` without entropy control."""
        if self.entropy_control is None:
            return None
        return self.entropy_control.bound(self.entropy_step)

    def _control_entropy(self, scale: Tensor) -> Tensor:
        k = scale.shape[-1]
        entropy = pm.gaussian_entropy(scale, self.cov_type)
        beta = self.entropy_bound().to(entropy)
        gap = beta - entropy
        if not self.entropy_control.equality:
            gap = gap.clamp_min(0.0)
        factor = torch.exp(gap / k)
        factor = (
            factor.unsqueeze(-1) if self.cov_type == "diag" else factor[..., None, None]
        )
        return scale * factor

    def _check_inputs(self, loc, scale, old_loc, old_scale) -> None:
        event = (loc.shape[-1],) if self.cov_type == "diag" else (loc.shape[-1],) * 2
        name = "scale" if self.cov_type == "diag" else "scale_tril"
        if tuple(scale.shape[-len(event) :]) != event:
            raise ValueError(
                f"{name} has shape {tuple(scale.shape)} but loc {tuple(loc.shape)}: with "
                f"cov_type={self.cov_type!r} expected {name} to end in {event}."
            )
        if old_loc.shape != loc.shape or old_scale.shape != scale.shape:
            raise ValueError(
                f"old parameters {tuple(old_loc.shape)}/{tuple(old_scale.shape)} do not match "
                f"the current {tuple(loc.shape)}/{tuple(scale.shape)}; pass the old policy's "
                "loc/scale for the same states."
            )
        # Value checks sync with the host: once, on the first eager call only.
        if self._inputs_checked or torch.compiler.is_compiling():
            return
        for key, value in ((name, scale), ("old_" + name, old_scale)):
            diag = (
                value
                if self.cov_type == "diag"
                else torch.diagonal(value, dim1=-2, dim2=-1)
            )
            if not bool(torch.isfinite(value).all()) or not bool((diag > 0).all()):
                raise ValueError(
                    f"{key} must be finite with a positive {'entries' if self.cov_type == 'diag' else 'diagonal'}; "
                    "map the network output through softplus/exp (e.g. NormalParamExtractor)."
                )
        for key, value in (("loc", loc), ("old_loc", old_loc)):
            if not bool(torch.isfinite(value).all()):
                raise ValueError(f"{key} has non-finite entries.")
        self._inputs_checked = True


class TRPLProjection(TensorDictModuleBase):
    r"""A :class:`GaussianProjection` reading and writing tensordict entries.

    Reads the current and old Gaussian parameters and writes the projected ones, so it
    composes with :class:`~tensordict.nn.TensorDictSequential` and feeds a
    :class:`~tensordict.nn.ProbabilisticTensorDictModule` (or TorchRL's ``ProbabilisticActor``)
    through dict in_keys, e.g. ``in_keys={"loc": "proj_loc", "scale": "proj_scale"}``. For a
    ``TanhNormal`` policy, project the pre-squash ``loc``/``scale``.

    Args:
        kind (str): ``"kl"``, ``"w2"`` or ``"frobenius"``.
        mean_bound (float): :math:`\epsilon_\mu`.
        cov_bound (float): :math:`\epsilon_\Sigma`.

    Keyword Args:
        cov_type (str, optional): ``"diag"`` or ``"full"``. Defaults to ``"diag"``.
        in_keys (list of NestedKey, optional): current loc, current scale, old loc, old scale.
            Defaults to ``["loc", "scale", "old_loc", "old_scale"]`` (diag) or
            ``["loc", "scale_tril", "old_loc", "old_scale_tril"]`` (full).
        out_keys (list of NestedKey, optional): projected loc and scale. Defaults to
            ``["proj_loc", "proj_scale"]`` (diag) or ``["proj_loc", "proj_scale_tril"]`` (full).
        entropy_control (EntropyControl, optional): Defaults to ``None`` (off).
        kl_iters (int, optional): Newton steps of the KL solve (at most, on the CPU in
            eager mode; see :class:`GaussianProjection`). Defaults to ``10``.

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> proj = TRPLProjection("w2", mean_bound=0.03, cov_bound=1e-3)
        >>> td = TensorDict(
        ...     loc=torch.randn(4, 2), scale=torch.ones(4, 2),
        ...     old_loc=torch.zeros(4, 2), old_scale=torch.ones(4, 2), batch_size=[4])
        >>> proj(td)["proj_scale"].shape
        torch.Size([4, 2])
        >>> proj.out_keys
        ['proj_loc', 'proj_scale']
    """

    def __init__(
        self,
        kind: str,
        mean_bound: float,
        cov_bound: float,
        *,
        cov_type: str = "diag",
        in_keys: Sequence[NestedKey] | None = None,
        out_keys: Sequence[NestedKey] | None = None,
        entropy_control: EntropyControl | None = None,
        kl_iters: int = 10,
    ):
        super().__init__()
        self.projection = GaussianProjection(
            kind,
            mean_bound,
            cov_bound,
            cov_type=cov_type,
            entropy_control=entropy_control,
            kl_iters=kl_iters,
        )
        scale = "scale" if cov_type == "diag" else "scale_tril"
        in_keys = (
            list(in_keys)
            if in_keys is not None
            else ["loc", scale, "old_loc", f"old_{scale}"]
        )
        out_keys = (
            list(out_keys) if out_keys is not None else ["proj_loc", f"proj_{scale}"]
        )
        if len(in_keys) != 4:
            raise ValueError(
                f"in_keys={in_keys!r}; expected 4 keys: current loc, current {scale}, old loc, old {scale}."
            )
        if len(out_keys) != 2:
            raise ValueError(
                f"out_keys={out_keys!r}; expected 2 keys: projected loc and {scale}."
            )
        self.in_keys = in_keys
        self.out_keys = out_keys

    @property
    def kind(self) -> str:
        return self.projection.kind

    @property
    def cov_type(self) -> str:
        return self.projection.cov_type

    @property
    def mean_bound(self) -> float:
        return self.projection.mean_bound

    @property
    def cov_bound(self) -> float:
        return self.projection.cov_bound

    def project(
        self, loc: Tensor, scale: Tensor, old_loc: Tensor, old_scale: Tensor
    ) -> tuple[Tensor, Tensor]:
        """Tensor interface: ``(proj_loc, proj_scale)`` (see :class:`GaussianProjection`)."""
        return self.projection(loc, scale, old_loc, old_scale)

    def trust_region_distance(
        self, loc: Tensor, scale: Tensor, ref_loc: Tensor, ref_scale: Tensor
    ) -> tuple[Tensor, Tensor]:
        """The kind's distance :math:`d(p, \\mathrm{ref})`, ``(mean_part, cov_part)`` per state."""
        return self.projection.distance(loc, scale, ref_loc, ref_scale)

    def step(self) -> None:
        """Advance the entropy schedule (no-op without entropy control)."""
        self.projection.step()

    def entropy_bound(self) -> Tensor | None:
        r""":math:`\beta_t` now, or ``None`` (see :meth:`GaussianProjection.entropy_bound`)."""
        return self.projection.entropy_bound()

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        missing = [key for key in self.in_keys if key not in tensordict.keys(True)]
        if missing:
            raise KeyError(
                f"TRPLProjection needs {missing} in the tensordict (in_keys={self.in_keys}); "
                "write the old policy's parameters under the old_* keys first, or pass in_keys=."
            )
        values = [tensordict.get(key) for key in self.in_keys]
        proj_loc, proj_scale = self.projection(*values)
        tensordict.set(self.out_keys[0], proj_loc)
        tensordict.set(self.out_keys[1], proj_scale)
        return tensordict
