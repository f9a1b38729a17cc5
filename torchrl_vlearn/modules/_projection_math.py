"""Pure tensor maths of the TRPL projections (SPEC §5).

Every function here takes and returns tensors; no tensordict keys, no host synchronisation,
no data-dependent Python branching, so everything runs under ``torch.compile(fullgraph=True)``
and inside CUDA graphs. The one exception is the KL solve's early stop, taken only on the CPU
in eager mode, where a host read is free (:func:`_can_stop_early`). Covariances are given by
their square-root parameters:

- ``"diag"``: ``scale`` is the standard-deviation vector, shape ``(*batch, k)``;
- ``"full"``: ``scale`` is the lower Cholesky factor :math:`L` with :math:`\\Sigma = LL^\\top`,
  shape ``(*batch, k, k)``.

Where a bound already holds, the projection returns its input through a ``torch.where`` whose
other branch is kept finite (safe denominators, safe square-root inputs): an ``inf`` in the
inactive branch would turn into ``NaN`` in the backward pass (``inf * 0``), even though the
forward value is right. This matters most at initialisation, where :math:`\\pi = \\pi_{old}`
and every distance is exactly zero.
"""

from __future__ import annotations

import math

import torch
from torch import Tensor

__all__ = [
    "COV_TYPES",
    "KINDS",
    "cov_distance",
    "gaussian_entropy",
    "gaussian_kl",
    "kl_cov_multiplier",
    "mahalanobis",
    "mean_distance",
    "project",
    "project_mean",
    "sqrtm_psd",
    "trust_region_distance",
]

KINDS = ("kl", "w2", "frobenius")
COV_TYPES = ("diag", "full")


# --------------------------------------------------------------------------------------
# Small linear-algebra helpers
# --------------------------------------------------------------------------------------
def _covariance(scale: Tensor, cov_type: str) -> Tensor:
    """Variance vector (diag) or covariance matrix (full) from the square-root parameter."""
    if cov_type == "diag":
        return scale.square()
    return scale @ scale.transpose(-1, -2)


def _logdet(scale: Tensor, cov_type: str) -> Tensor:
    """:math:`\\log|\\Sigma|` from the std vector or the Cholesky factor."""
    diag = scale if cov_type == "diag" else torch.diagonal(scale, dim1=-2, dim2=-1)
    return 2.0 * diag.abs().log().sum(-1)


def _whiten(x: Tensor, old_scale: Tensor, cov_type: str) -> Tensor:
    """:math:`L_o^{-1} x` for a vector ``x`` (diag: elementwise division)."""
    if cov_type == "diag":
        return x / old_scale
    return torch.linalg.solve_triangular(
        old_scale, x.unsqueeze(-1), upper=False
    ).squeeze(-1)


def _safe_ratio_sqrt(dist: Tensor, bound: Tensor | float, active: Tensor) -> Tensor:
    """:math:`\\sqrt{d/\\epsilon} - 1` where ``active``, 0 elsewhere, finite in both branches."""
    safe = torch.where(active, dist, torch.full_like(dist, 1.0) * bound)
    return torch.sqrt(safe / bound) - 1.0


def mahalanobis(
    loc: Tensor, old_loc: Tensor, old_scale: Tensor, cov_type: str
) -> Tensor:
    """:math:`(\\mu - \\mu_o)^\\top \\Sigma_o^{-1} (\\mu - \\mu_o)`, shape ``batch``."""
    return _whiten(loc - old_loc, old_scale, cov_type).square().sum(-1)


class _SqrtmPSD(torch.autograd.Function):
    """Symmetric square root of an SPD matrix with a degeneracy-free backward pass.

    The forward pass uses ``eigh``. Differentiating ``eigh`` directly divides by eigenvalue
    gaps, which are zero for isotropic covariances (the usual initialisation). Instead the
    backward solves the Sylvester equation :math:`S X + X S = G` in the eigenbasis, whose
    denominators :math:`\\sqrt{\\lambda_i} + \\sqrt{\\lambda_j}` are always positive.
    """

    @staticmethod
    def forward(ctx, matrix: Tensor) -> Tensor:
        evals, evecs = torch.linalg.eigh(matrix)
        root = evals.clamp_min(torch.finfo(matrix.dtype).tiny).sqrt()
        ctx.save_for_backward(root, evecs)
        return (evecs * root.unsqueeze(-2)) @ evecs.transpose(-1, -2)

    @staticmethod
    def backward(ctx, grad: Tensor) -> Tensor:
        root, evecs = ctx.saved_tensors
        grad = 0.5 * (grad + grad.transpose(-1, -2))
        rotated = evecs.transpose(-1, -2) @ grad @ evecs
        rotated = rotated / (root.unsqueeze(-1) + root.unsqueeze(-2))
        return evecs @ rotated @ evecs.transpose(-1, -2)


def sqrtm_psd(matrix: Tensor) -> Tensor:
    """Symmetric square root :math:`S` with :math:`S S = \\Sigma` of a batch of SPD matrices."""
    return _SqrtmPSD.apply(matrix)


# --------------------------------------------------------------------------------------
# Distances
# --------------------------------------------------------------------------------------
def mean_distance(
    kind: str, loc: Tensor, old_loc: Tensor, old_scale: Tensor, cov_type: str
) -> Tensor:
    """Mean part of the trust-region distance: Mahalanobis, halved for KL (SPEC §5)."""
    maha = mahalanobis(loc, old_loc, old_scale, cov_type)
    return 0.5 * maha if kind == "kl" else maha


def _kl_cov_diag(var: Tensor, old_var: Tensor) -> Tensor:
    ratio = var / old_var
    return 0.5 * (ratio - 1.0 - ratio.log()).sum(-1)


def cov_distance(kind: str, scale: Tensor, old_scale: Tensor, cov_type: str) -> Tensor:
    """Covariance part of the trust-region distance :math:`d_\\Sigma(\\Sigma, \\Sigma_o)`.

    - ``"kl"``: :math:`\\tfrac12[\\mathrm{tr}(\\Sigma_o^{-1}\\Sigma) - k + \\log|\\Sigma_o| -
      \\log|\\Sigma|]`;
    - ``"w2"``: :math:`\\|S_o^{-1} S - I\\|_F^2` with :math:`S = \\Sigma^{1/2}` (the
      precision-scaled commutative form);
    - ``"frobenius"``: :math:`\\|\\Sigma - \\Sigma_o\\|_F^2`.
    """
    if cov_type == "diag":
        if kind == "kl":
            return _kl_cov_diag(scale.square(), old_scale.square())
        if kind == "w2":
            return (scale / old_scale - 1.0).square().sum(-1)
        return (scale.square() - old_scale.square()).square().sum(-1)
    k = scale.shape[-1]
    if kind == "kl":
        whitened = torch.linalg.solve_triangular(old_scale, scale, upper=False)
        trace = whitened.square().sum((-2, -1))
        return 0.5 * (
            trace - k + _logdet(old_scale, cov_type) - _logdet(scale, cov_type)
        )
    if kind == "w2":
        root, old_root = _sqrt_pair(scale, old_scale)
        scaled = torch.linalg.solve(old_root, root)
        eye = torch.eye(k, dtype=scale.dtype, device=scale.device)
        return (scaled - eye).square().sum((-2, -1))
    diff = _covariance(scale, cov_type) - _covariance(old_scale, cov_type)
    return diff.square().sum((-2, -1))


def _sqrt_pair(scale: Tensor, old_scale: Tensor) -> tuple[Tensor, Tensor]:
    return sqrtm_psd(_covariance(scale, "full")), sqrtm_psd(
        _covariance(old_scale, "full")
    )


def gaussian_kl(
    loc: Tensor,
    scale: Tensor,
    ref_loc: Tensor,
    ref_scale: Tensor,
    cov_type: str = "diag",
) -> tuple[Tensor, Tensor]:
    """:math:`\\mathrm{KL}(p \\| \\mathrm{ref})` of two Gaussians, split into mean and covariance.

    The two parts sum to the full KL divergence. Each has shape ``batch``: it is the KL
    projection's own trust-region distance.
    """
    return trust_region_distance("kl", loc, scale, ref_loc, ref_scale, cov_type)


def trust_region_distance(
    kind: str,
    loc: Tensor,
    scale: Tensor,
    ref_loc: Tensor,
    ref_scale: Tensor,
    cov_type: str = "diag",
) -> tuple[Tensor, Tensor]:
    """The projection's own distance :math:`d(p, \\mathrm{ref})`, as ``(mean_part, cov_part)``.

    Used for the trust-region regression loss :math:`d(p, \\mathrm{sg}(\\tilde p))` (SPEC §4).
    """
    return (
        mean_distance(kind, loc, ref_loc, ref_scale, cov_type),
        cov_distance(kind, scale, ref_scale, cov_type),
    )


def gaussian_entropy(scale: Tensor, cov_type: str = "diag") -> Tensor:
    """Differential entropy :math:`\\tfrac k2(1 + \\log 2\\pi) + \\tfrac12\\log|\\Sigma|`."""
    k = scale.shape[-1]
    return 0.5 * k * (1.0 + math.log(2 * math.pi)) + 0.5 * _logdet(scale, cov_type)


# --------------------------------------------------------------------------------------
# Projections
# --------------------------------------------------------------------------------------
def project_mean(
    kind: str,
    loc: Tensor,
    old_loc: Tensor,
    old_scale: Tensor,
    bound: Tensor | float,
    cov_type: str,
) -> Tensor:
    """Mean projection shared by every kind.

    If :math:`d_\\mu > \\epsilon_\\mu`: :math:`\\omega = \\sqrt{d_\\mu/\\epsilon_\\mu} - 1`,
    :math:`\\tilde\\mu = (\\mu + \\omega\\mu_o)/(1 + \\omega)`; otherwise :math:`\\tilde\\mu = \\mu`.
    """
    dist = mean_distance(kind, loc, old_loc, old_scale, cov_type)
    active = dist > bound
    omega = _safe_ratio_sqrt(dist, bound, active).unsqueeze(-1)
    projected = (loc + omega * old_loc) / (1.0 + omega)
    return torch.where(active.unsqueeze(-1), projected, loc)


def _interpolate(x: Tensor, old_x: Tensor, eta: Tensor, cov_type: str) -> Tensor:
    eta = eta.unsqueeze(-1) if cov_type == "diag" else eta[..., None, None]
    return (x + eta * old_x) / (1.0 + eta)


def _select(
    active: Tensor, projected: Tensor, original: Tensor, cov_type: str
) -> Tensor:
    mask = active.unsqueeze(-1) if cov_type == "diag" else active[..., None, None]
    return torch.where(mask, projected, original)


def _project_frobenius(scale, old_scale, bound, cov_type):
    dist = cov_distance("frobenius", scale, old_scale, cov_type)
    active = dist > bound
    eta = _safe_ratio_sqrt(dist, bound, active)
    cov = _interpolate(
        _covariance(scale, cov_type), _covariance(old_scale, cov_type), eta, cov_type
    )
    projected = cov.sqrt() if cov_type == "diag" else torch.linalg.cholesky(cov)
    return _select(active, projected, scale, cov_type)


def _project_w2(scale, old_scale, bound, cov_type):
    dist = cov_distance("w2", scale, old_scale, cov_type)
    active = dist > bound
    eta = _safe_ratio_sqrt(dist, bound, active)
    if cov_type == "diag":
        projected = _interpolate(scale, old_scale, eta, cov_type)
    else:
        root, old_root = _sqrt_pair(scale, old_scale)
        proj_root = _interpolate(root, old_root, eta, cov_type)
        projected = torch.linalg.cholesky(proj_root @ proj_root.transpose(-1, -2))
    return _select(active, projected, scale, cov_type)


# KL covariance projection --------------------------------------------------------------
def _x_minus_log1p(x: Tensor) -> Tensor:
    """``x - log(1 + x)`` for the float64 solve, through ``log`` rather than ``log1p``.

    On this project's CPU, float64 ``log1p`` of the solve's 256 x 38 values takes 31 us
    against 9 us for ``log`` at one thread (8x when the cores are shared), and the solve
    calls it 12 times per projection. In float64, ``1 + x`` rounds by at most 1.1e-16, so
    the sum over the action dimensions is off by ~1e-14 at most: far below the bounds
    (>= 1e-4) it is solved against, and the Newton root is unchanged to the tests' precision.
    """
    return x - torch.log(1.0 + x)


# In the basis whitened by Sigma_o, the covariance has eigenvalues m_i, and the projected
# covariance Sigma~^-1 = (eta Sigma_o^-1 + Sigma^-1) / (eta + 1) has eigenvalues
#     s_i(eta) = (eta + 1) m_i / (eta m_i + 1),   s_i - 1 = (m_i - 1) / (eta m_i + 1),
# so KL_cov(eta) = 1/2 sum_i (s_i - 1 - log s_i) is a 1-D monotone function per state.
def _kl_cov_of_eta(eigs: Tensor, eta: Tensor) -> tuple[Tensor, Tensor]:
    """``KL_cov(eta)`` and its derivative ``dKL/deta`` from whitened eigenvalues."""
    eta = eta.unsqueeze(-1)
    excess = (eigs - 1.0) / (eta * eigs + 1.0)  # s - 1, free of cancellation
    kl = 0.5 * _x_minus_log1p(excess).sum(-1)
    # d/deta (s - 1 - log s) = (1 - 1/s) ds/deta, with ds/deta = m (1 - m) / (eta m + 1)^2,
    # simplifies to -(s - 1)^2 / (eta + 1).
    dkl = -0.5 * excess.square().sum(-1) / (eta.squeeze(-1) + 1.0)
    return kl, dkl


# Relative size of a Newton step below which the iterate has converged: Newton converges
# quadratically, so the step after one of 1e-10 (eta + 1) is at float64 round-off.
_KL_STEP_TOL = 1e-10


def _can_stop_early(eigs: Tensor) -> bool:
    """Whether the KL solve may read its convergence back to Python each step.

    On the CPU in eager mode that read costs microseconds (there is no device to wait for).
    Under ``torch.compile`` it would break the graph, on a GPU it is a device sync (and
    illegal in CUDA-graph capture), and under ``torch.func`` transforms it is data-dependent
    control flow; there the loop keeps its fixed count.
    """
    return (
        eigs.device.type == "cpu"
        and not torch.compiler.is_compiling()
        and not torch._C._are_functorch_transforms_active()
    )


def _solve_kl_multiplier(
    eigs: Tensor,
    bound: Tensor,
    iters: int,
    kl_at_zero: Tensor,
    stop_early: bool | None = None,
) -> Tensor:
    """Root :math:`\eta^* \ge 0` of ``KL_cov(eta) = bound`` by at most ``iters`` Newton steps.

    Newton runs on :math:`\phi(\eta) = \mathrm{KL}(\eta)^{-1/2}`, which becomes linear for
    large :math:`\eta` (KL ~ C / eta^2). It starts at
    :math:`\eta_0 = \max(0, \sqrt{\mathrm{KL}(0) / \epsilon} - 1)`, the exact root when the
    whitened eigenvalues are near 1 (then every :math:`s_i - 1` shrinks as
    :math:`1 / (\eta + 1)`, so KL as :math:`1 / (\eta + 1)^2`): the typical small update is
    solved in one or two steps, and 10 steps reach float64 precision over variance ratios
    of 1e-10..1e10 and bounds up to 1 (measured; cold starts at 0 needed 15). A fixed count
    keeps shapes and control flow static: no host sync, compilable, CUDA-graph safe.

    Where a host read is free (``stop_early``; by default on the CPU in eager mode, see
    :func:`_can_stop_early`), the loop stops once no row's step exceeds ``_KL_STEP_TOL``
    relative to ``eta + 1``: the remaining steps would recompute the same root, and the
    log of every step is most of the projection's cost on a CPU. The root is the fixed
    count's to float64 round-off.
    """
    if stop_early is None:
        stop_early = _can_stop_early(eigs)
    # With S = sum(x - log(1 + x)) = 2 KL and Q = sum(x^2), the Newton step on phi is
    #     eta += (t - phi) / phi' = 2 (eta + 1) S (t sqrt(S / 2) - 1) / Q,   t = bound^-1/2,
    # written out to keep the op count per iteration small (this loop dominates the cost).
    eta = ((kl_at_zero / bound).sqrt() - 1.0).clamp_min(0.0)
    eigs_m1 = eigs - 1.0
    half_target = (0.5 / bound).sqrt()
    tiny = torch.finfo(eigs.dtype).tiny
    ones = torch.ones_like(eigs)
    for _ in range(iters):
        excess = eigs_m1 / torch.addcmul(ones, eta.unsqueeze(-1), eigs)
        two_kl = _x_minus_log1p(excess).sum(-1)
        sq = excess.square().sum(-1).clamp_min(tiny)  # 0 only in inactive rows (m = 1)
        step = 2.0 * (eta + 1.0) * two_kl * (half_target * two_kl.sqrt() - 1.0) / sq
        new_eta = (eta + step).clamp_min(0.0)
        # A NaN row never compares converged, so it keeps the fixed count.
        converged = stop_early and bool(
            ((new_eta - eta).abs() <= _KL_STEP_TOL * (new_eta + 1.0)).all()
        )
        eta = new_eta
        if converged:
            break
    return eta


def _whitened_eigenvalues(scale: Tensor, old_scale: Tensor, cov_type: str) -> Tensor:
    if cov_type == "diag":
        return (scale / old_scale).square()
    whitened = torch.linalg.solve_triangular(old_scale, scale, upper=False)
    return torch.linalg.eigvalsh(whitened @ whitened.transpose(-1, -2))


def _kl_rebuild(scale: Tensor, old_scale: Tensor, eta: Tensor, cov_type: str) -> Tensor:
    """Square-root parameter of :math:`\\tilde\\Sigma = (\\eta+1)(\\eta\\Sigma_o^{-1} + \\Sigma^{-1})^{-1}`."""
    if cov_type == "diag":
        e = eta.unsqueeze(-1)
        precision = e / old_scale.square() + scale.square().reciprocal()
        return ((e + 1.0) / precision).sqrt()
    e = eta[..., None, None]
    precision = e * torch.cholesky_inverse(old_scale) + torch.cholesky_inverse(scale)
    cov = (e + 1.0) * torch.cholesky_inverse(torch.linalg.cholesky(precision))
    return torch.linalg.cholesky(0.5 * (cov + cov.transpose(-1, -2)))


def kl_cov_multiplier(
    scale: Tensor, old_scale: Tensor, bound: Tensor, cov_type: str, iters: int = 10
) -> tuple[Tensor, Tensor]:
    """Differentiable Lagrange multiplier :math:`\\eta` of the KL covariance projection.

    :math:`\\eta^*` is found without gradient; one implicit-function correction
    :math:`\\eta = \\eta^* - (\\mathrm{KL}(\\eta^*, \\Sigma) - \\mathrm{sg}[\\cdot]) /
    \\mathrm{sg}(\\partial\\mathrm{KL}/\\partial\\eta)` leaves the value at :math:`\\eta^*` and
    gives exactly :math:`d\\eta/d\\Sigma` at the root (SPEC §5).

    Returns:
        ``(eta, active)``: ``eta`` is 0 where the bound already holds (``active`` False).
    """
    with torch.no_grad():
        # The 1-D solve runs in float64: in float32, s - 1 - log s loses the digits the
        # 1e-4 relative tolerance on the bound needs.
        eigs = _whitened_eigenvalues(
            scale.detach(), old_scale.detach(), cov_type
        ).double()
        bound64 = torch.as_tensor(bound, dtype=torch.float64, device=eigs.device)
        dist, _ = _kl_cov_of_eta(
            eigs, torch.zeros(eigs.shape[:-1], dtype=eigs.dtype, device=eigs.device)
        )
        active = dist > bound64
        eta_star = _solve_kl_multiplier(eigs, bound64.expand_as(dist), iters, dist)
        eta_star = torch.where(active, eta_star, torch.zeros_like(eta_star))
        _, slope = _kl_cov_of_eta(eigs, eta_star)
        slope = torch.where(active & (slope < 0), slope, -torch.ones_like(slope))
        eta_star = eta_star.to(scale.dtype)
        slope = slope.to(scale.dtype)
    proj = _kl_rebuild(scale, old_scale.detach(), eta_star, cov_type)
    kl = cov_distance("kl", proj, old_scale.detach(), cov_type)
    eta = eta_star - (kl - kl.detach()) / slope
    return torch.where(active, eta, torch.zeros_like(eta)), active


def _project_kl(scale, old_scale, bound, cov_type, iters):
    eta, active = kl_cov_multiplier(scale, old_scale, bound, cov_type, iters)
    # The implicit correction above differentiates eta w.r.t. Sigma only: the solve treats
    # Sigma_o as a constant, as the reference policy is a target copy (SPEC §2).
    projected = _kl_rebuild(scale, old_scale, eta, cov_type)
    return _select(active, projected, scale, cov_type)


def project(
    kind: str,
    loc: Tensor,
    scale: Tensor,
    old_loc: Tensor,
    old_scale: Tensor,
    mean_bound: Tensor | float,
    cov_bound: Tensor | float,
    cov_type: str = "diag",
    kl_iters: int = 10,
) -> tuple[Tensor, Tensor]:
    """Project :math:`(\\mu, \\Sigma)` onto the trust region around :math:`(\\mu_o, \\Sigma_o)`.

    Mean and covariance decouple (SPEC §5): the returned ``(proj_loc, proj_scale)`` satisfies
    :math:`d_\\mu(\\tilde\\mu, \\mu_o) \\le \\epsilon_\\mu` and
    :math:`d_\\Sigma(\\tilde\\Sigma, \\Sigma_o) \\le \\epsilon_\\Sigma`, with equality where the
    input violated the bound, and is the input itself (identity Jacobian) where it did not.
    The old parameters are treated as constants.
    """
    old_loc, old_scale = old_loc.detach(), old_scale.detach()
    proj_loc = project_mean(kind, loc, old_loc, old_scale, mean_bound, cov_type)
    if kind == "kl":
        bound = torch.as_tensor(cov_bound, dtype=scale.dtype, device=scale.device)
        proj_scale = _project_kl(scale, old_scale, bound, cov_type, kl_iters)
    elif kind == "w2":
        proj_scale = _project_w2(scale, old_scale, cov_bound, cov_type)
    else:
        proj_scale = _project_frobenius(scale, old_scale, cov_bound, cov_type)
    return proj_loc, proj_scale
