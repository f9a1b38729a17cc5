"""Specification of the TRPL projections (SPEC §5; issue 2)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import optimize

from torchrl_vlearn.modules import EntropyControl, GaussianProjection, TRPLProjection
from torchrl_vlearn.modules import _projection_math as pm

KINDS = ["kl", "w2", "frobenius"]
COV_TYPES = ["diag", "full"]
MEAN_BOUND, COV_BOUND = 0.05, 0.005


def random_gaussian(
    batch, k, cov_type, *, scale_range=(0.3, 2.0), generator=None, dtype=torch.float64
):
    """Random (loc, scale) with a std vector (diag) or a Cholesky factor (full)."""
    g = generator
    loc = torch.randn(*batch, k, generator=g, dtype=dtype)
    lo, hi = (math.log(v) for v in scale_range)
    std = torch.exp(torch.empty(*batch, k, dtype=dtype).uniform_(lo, hi, generator=g))
    if cov_type == "diag":
        return loc, std
    # Random rotation times the std spectrum, then its Cholesky factor.
    q, _ = torch.linalg.qr(torch.randn(*batch, k, k, generator=g, dtype=dtype))
    cov = q @ torch.diag_embed(std.square()) @ q.transpose(-1, -2)
    return loc, torch.linalg.cholesky(0.5 * (cov + cov.transpose(-1, -2)))


def far_pair(batch, k, cov_type, seed=0, **kwargs):
    g = torch.Generator().manual_seed(seed)
    return random_gaussian(batch, k, cov_type, generator=g, **kwargs) + random_gaussian(
        batch, k, cov_type, generator=g, **kwargs
    )


def near_pair(batch, k, cov_type, seed=0):
    """Current parameters a tiny step from the old ones: every bound holds."""
    g = torch.Generator().manual_seed(seed)
    old_loc, old_scale = random_gaussian(batch, k, cov_type, generator=g)
    loc = old_loc + 1e-3 * torch.randn(old_loc.shape, generator=g, dtype=old_loc.dtype)
    factor = 1.0 + 1e-3 * torch.rand(
        old_scale.shape[:-1] + (1,), generator=g, dtype=old_scale.dtype
    )
    return loc, old_scale * factor, old_loc, old_scale


class TestGaussianProjectionInsideTrustRegion:
    @pytest.mark.parametrize("cov_type", COV_TYPES)
    @pytest.mark.parametrize("kind", KINDS)
    def test_projection_inside_bound_returns_input_exactly(self, kind, cov_type):
        loc, scale, old_loc, old_scale = near_pair((5,), 3, cov_type)
        proj = GaussianProjection(kind, MEAN_BOUND, COV_BOUND, cov_type=cov_type)
        new_loc, new_scale = proj(loc, scale, old_loc, old_scale)
        assert torch.equal(new_loc, loc)
        assert torch.equal(new_scale, scale)

    @pytest.mark.parametrize("cov_type", COV_TYPES)
    @pytest.mark.parametrize("kind", KINDS)
    def test_projection_inside_bound_has_identity_jacobian(self, kind, cov_type):
        loc, scale, old_loc, old_scale = near_pair((2,), 3, cov_type)
        proj = GaussianProjection(kind, MEAN_BOUND, COV_BOUND, cov_type=cov_type)
        jac = torch.autograd.functional.jacobian(
            lambda m, s: proj(m, s, old_loc, old_scale), (loc, scale)
        )
        (dloc_dloc, dloc_dscale), (dscale_dloc, dscale_dscale) = jac
        eye_loc = torch.eye(loc.numel(), dtype=loc.dtype).reshape(loc.shape * 2)
        eye_scale = torch.eye(scale.numel(), dtype=scale.dtype).reshape(scale.shape * 2)
        torch.testing.assert_close(dloc_dloc, eye_loc, rtol=0, atol=0)
        torch.testing.assert_close(dscale_dscale, eye_scale, rtol=0, atol=0)
        assert not dloc_dscale.any() and not dscale_dloc.any()

    @pytest.mark.parametrize("cov_type", COV_TYPES)
    @pytest.mark.parametrize("kind", KINDS)
    def test_projection_at_old_policy_has_finite_identity_gradient(
        self, kind, cov_type
    ):
        # pi = pi_old exactly: every distance is 0, the classic inf * 0 = NaN trap (SPEC §5).
        old_loc, old_scale = random_gaussian((4,), 3, cov_type, dtype=torch.float32)
        loc, scale = (
            old_loc.clone().requires_grad_(),
            old_scale.clone().requires_grad_(),
        )
        proj = GaussianProjection(kind, MEAN_BOUND, COV_BOUND, cov_type=cov_type)
        new_loc, new_scale = proj(loc, scale, old_loc, old_scale)
        (new_loc.sum() + new_scale.sum()).backward()
        assert torch.equal(loc.grad, torch.ones_like(loc))
        assert torch.equal(scale.grad, torch.ones_like(scale))

    @pytest.mark.parametrize("kind", KINDS)
    def test_projection_of_isotropic_full_covariance_has_finite_gradient(self, kind):
        # Equal eigenvalues break a naive eigh backward (1 / (l_i - l_j)); W2 must not.
        old_scale = torch.eye(3, dtype=torch.float64).expand(4, 3, 3)
        scale = (
            (3.0 * torch.eye(3, dtype=torch.float64))
            .expand(4, 3, 3)
            .clone()
            .requires_grad_()
        )
        loc = torch.zeros(4, 3, dtype=torch.float64, requires_grad=True)
        proj = GaussianProjection(kind, MEAN_BOUND, COV_BOUND, cov_type="full")
        _, new_scale = proj(
            loc, scale, torch.zeros(4, 3, dtype=torch.float64), old_scale
        )
        new_scale.sum().backward()
        assert torch.isfinite(scale.grad).all() and scale.grad.abs().sum() > 0


def _bound_holds_at_equality(
    kind, cov_type, loc, scale, old_loc, old_scale, mean_bound, cov_bound
):
    proj = GaussianProjection(kind, mean_bound, cov_bound, cov_type=cov_type)
    before_mean, before_cov = pm.trust_region_distance(
        kind, loc, scale, old_loc, old_scale, cov_type
    )
    new_loc, new_scale = proj(loc, scale, old_loc, old_scale)
    mean_d, cov_d = pm.trust_region_distance(
        kind, new_loc, new_scale, old_loc, old_scale, cov_type
    )
    for before, after, bound in (
        (before_mean, mean_d, mean_bound),
        (before_cov, cov_d, cov_bound),
    ):
        active = before > bound
        # Projected states sit on the boundary; the others are untouched and already inside.
        assert torch.all((after[active] - bound).abs() <= 1e-4 * bound), (
            after[active] / bound
        )
        assert torch.all(after[~active] <= bound)
        assert torch.allclose(after[~active], before[~active])


class TestGaussianProjectionBounds:
    @settings(max_examples=25, deadline=None)
    @given(
        kind=st.sampled_from(KINDS),
        k=st.integers(1, 64),
        log_lo=st.floats(math.log(1e-3), math.log(1e2)),
        log_width=st.floats(0.0, math.log(1e5)),
        mean_bound=st.floats(1e-3, 1.0),
        cov_bound=st.floats(1e-4, 1.0),
        seed=st.integers(0, 2**16),
    )
    def test_projection_diag_satisfies_bounds(
        self, kind, k, log_lo, log_width, mean_bound, cov_bound, seed
    ):
        hi = min(log_lo + log_width, math.log(1e2))
        rng = (math.exp(log_lo), math.exp(max(hi, log_lo + 1e-6)))
        loc, scale, old_loc, old_scale = far_pair(
            (16,), k, "diag", seed, scale_range=rng
        )
        _bound_holds_at_equality(
            kind, "diag", loc, scale, old_loc, old_scale, mean_bound, cov_bound
        )

    @settings(max_examples=15, deadline=None)
    @given(
        kind=st.sampled_from(KINDS),
        k=st.integers(1, 12),
        log_lo=st.floats(math.log(1e-3), math.log(1e2)),
        log_width=st.floats(0.0, math.log(1e3)),
        seed=st.integers(0, 2**16),
    )
    def test_projection_full_satisfies_bounds(self, kind, k, log_lo, log_width, seed):
        hi = min(log_lo + log_width, math.log(1e2))
        rng = (math.exp(log_lo), math.exp(max(hi, log_lo + 1e-6)))
        loc, scale, old_loc, old_scale = far_pair(
            (8,), k, "full", seed, scale_range=rng
        )
        _bound_holds_at_equality(
            kind, "full", loc, scale, old_loc, old_scale, MEAN_BOUND, COV_BOUND
        )

    @pytest.mark.parametrize("kind", KINDS)
    def test_projection_full_satisfies_bounds_at_action_dim_64(self, kind):
        loc, scale, old_loc, old_scale = far_pair((4,), 64, "full", seed=3)
        _bound_holds_at_equality(
            kind, "full", loc, scale, old_loc, old_scale, MEAN_BOUND, COV_BOUND
        )

    @pytest.mark.parametrize("kind", KINDS)
    def test_projection_keeps_arbitrary_leading_batch_dims(self, kind):
        loc, scale, old_loc, old_scale = far_pair((2, 3, 4), 5, "diag")
        new_loc, new_scale = GaussianProjection(kind, MEAN_BOUND, COV_BOUND)(
            loc, scale, old_loc, old_scale
        )
        assert new_loc.shape == loc.shape and new_scale.shape == scale.shape

    @pytest.mark.parametrize("cov_type", COV_TYPES)
    def test_projection_runs_in_float32(self, cov_type):
        loc, scale, old_loc, old_scale = (
            t.float() for t in far_pair((32,), 6, cov_type)
        )
        new_loc, new_scale = GaussianProjection(
            "kl", MEAN_BOUND, COV_BOUND, cov_type=cov_type
        )(loc, scale, old_loc, old_scale)
        assert new_scale.dtype == torch.float32
        _, cov_d = pm.trust_region_distance(
            "kl", new_loc, new_scale, old_loc, old_scale, cov_type
        )
        assert torch.allclose(cov_d, torch.full_like(cov_d, COV_BOUND), rtol=1e-3)


class TestGaussianProjectionOptimality:
    """The projection is the closest feasible point, checked by solvers independent of ours."""

    def test_kl_diag_multiplier_matches_scipy_root(self):
        loc, scale, old_loc, old_scale = far_pair((6,), 4, "diag", seed=1)
        new_loc, new_scale = GaussianProjection("kl", MEAN_BOUND, COV_BOUND)(
            loc, scale, old_loc, old_scale
        )
        for i in range(6):
            var, old_var = scale[i].numpy() ** 2, old_scale[i].numpy() ** 2

            def kl_minus_bound(eta):
                proj_var = (eta + 1) / (eta / old_var + 1 / var)
                r = proj_var / old_var
                return 0.5 * np.sum(r - 1 - np.log(r)) - COV_BOUND

            eta = optimize.brentq(kl_minus_bound, 0.0, 1e8, xtol=1e-14, rtol=1e-14)
            expected = np.sqrt((eta + 1) / (eta / old_var + 1 / var))
            np.testing.assert_allclose(new_scale[i].numpy(), expected, rtol=1e-7)

    def test_kl_full_multiplier_matches_scipy_root(self):
        loc, scale, old_loc, old_scale = far_pair((3,), 4, "full", seed=2)
        _, new_scale = GaussianProjection("kl", MEAN_BOUND, COV_BOUND, cov_type="full")(
            loc, scale, old_loc, old_scale
        )
        for i in range(3):
            cov = (scale[i] @ scale[i].T).numpy()
            old_cov = (old_scale[i] @ old_scale[i].T).numpy()
            old_prec, prec = np.linalg.inv(old_cov), np.linalg.inv(cov)

            def proj_cov(eta):
                return (eta + 1) * np.linalg.inv(eta * old_prec + prec)

            def kl_minus_bound(eta):
                c = proj_cov(eta)
                _, logdet = np.linalg.slogdet(c)
                _, old_logdet = np.linalg.slogdet(old_cov)
                return (
                    0.5 * (np.trace(old_prec @ c) - 4 + old_logdet - logdet) - COV_BOUND
                )

            eta = optimize.brentq(kl_minus_bound, 0.0, 1e8, xtol=1e-14, rtol=1e-14)
            got = (new_scale[i] @ new_scale[i].T).numpy()
            np.testing.assert_allclose(got, proj_cov(eta), rtol=1e-6, atol=1e-10)

    @pytest.mark.parametrize("kind", KINDS)
    def test_diag_projection_minimises_distance_to_input_over_feasible_set(self, kind):
        # min_p dist(p, input) s.t. d(p, old) <= eps, solved by SLSQP on a 2-D diagonal
        # Gaussian. The objective is the metric each closed form is the projection in: the
        # old Mahalanobis metric for the mean, KL(p || input) for KL (TRPL's I-projection),
        # the precision-scaled sqrt space for W2, Euclidean on the covariance for Frobenius.
        loc, scale, old_loc, old_scale = (
            t[0].numpy() for t in far_pair((1,), 2, "diag", seed=4)
        )
        new_loc, new_scale = GaussianProjection(kind, MEAN_BOUND, COV_BOUND)(
            *(torch.as_tensor(x)[None] for x in (loc, scale, old_loc, old_scale))
        )

        def d(part, m, s):
            t = torch.as_tensor
            return float(
                pm.trust_region_distance(kind, t(m), t(s), t(old_loc), t(old_scale))[
                    part
                ]
            )

        def argmin(objective, x0, part, point):
            res = optimize.minimize(
                objective,
                x0,
                method="SLSQP",
                constraints=[
                    {
                        "type": "ineq",
                        "fun": lambda x: (MEAN_BOUND, COV_BOUND)[part]
                        - d(part, *point(x)),
                    }
                ],
                options={"ftol": 1e-12, "maxiter": 1000},
            )
            assert res.success, res.message
            return res.x

        mean = argmin(
            lambda x: float(np.sum(((x - loc) / old_scale) ** 2)),
            old_loc,
            0,
            lambda x: (x, old_scale),
        )
        np.testing.assert_allclose(new_loc[0].numpy(), mean, rtol=1e-4, atol=1e-6)
        cov_objectives = {
            "kl": lambda x: float(
                pm.cov_distance(
                    "kl", torch.as_tensor(np.exp(x)), torch.as_tensor(scale), "diag"
                )
            ),
            "w2": lambda x: float(np.sum(((np.exp(x) - scale) / old_scale) ** 2)),
            "frobenius": lambda x: float(np.sum((np.exp(2 * x) - scale**2) ** 2)),
        }
        log_std = argmin(
            cov_objectives[kind], np.log(old_scale), 1, lambda x: (old_loc, np.exp(x))
        )
        np.testing.assert_allclose(new_scale[0].numpy(), np.exp(log_std), rtol=1e-4)

    def test_solver_converges_within_default_iterations_over_extreme_ratios(self):
        g = torch.Generator().manual_seed(0)
        log_range = (math.log(1e-3), math.log(1e2))
        scale = torch.exp(
            torch.empty(500, 38, dtype=torch.float64).uniform_(*log_range, generator=g)
        )
        old = torch.exp(
            torch.empty(500, 38, dtype=torch.float64).uniform_(*log_range, generator=g)
        )
        for bound in (1e-4, 1e-2, 1.0):
            _, new_scale = GaussianProjection("kl", 1.0, bound)(
                torch.zeros(500, 38), scale, torch.zeros(500, 38), old
            )
            cov_d = pm.cov_distance("kl", new_scale, old, "diag")
            assert torch.all((cov_d - bound).abs() <= 1e-4 * bound)

    @pytest.mark.parametrize("ratio", [1e-5, 1e5], ids=["shrink", "grow"])
    def test_solver_converges_with_one_extreme_dimension_among_near_ones(self, ratio):
        """The warm start is exact for ratios near 1; one far dimension is its worst case."""
        g = torch.Generator().manual_seed(1)
        old = torch.ones(500, 38, dtype=torch.float64)
        scale = torch.exp(0.01 * torch.randn(500, 38, dtype=torch.float64, generator=g))
        scale[:, 0] = ratio
        for bound in (1e-4, 5e-3, 1e-1, 1.0):
            _, new_scale = GaussianProjection("kl", 1.0, bound)(
                torch.zeros(500, 38), scale, torch.zeros(500, 38), old
            )
            cov_d = pm.cov_distance("kl", new_scale, old, "diag")
            assert torch.all((cov_d - bound).abs() <= 1e-4 * bound), bound


def _kl_solve_inputs(log_ratio_std, bound, seed=0, batch=256, k=38):
    g = torch.Generator().manual_seed(seed)
    log_ratio = log_ratio_std * torch.randn(batch, k, generator=g, dtype=torch.float64)
    eigs = log_ratio.exp()
    kl_at_zero = 0.5 * (eigs - 1.0 - log_ratio).sum(-1)  # KL_cov at eta = 0
    return eigs, torch.full((batch,), bound, dtype=torch.float64), kl_at_zero


class TestKLSolveEarlyStop:
    """On the CPU in eager mode the Newton loop stops once converged (a free host read)."""

    @settings(max_examples=40, deadline=None)
    @given(
        log_ratio_std=st.floats(1e-3, 5.0),
        log_bound=st.floats(math.log(1e-4), math.log(1.0)),
        seed=st.integers(0, 2**16),
    )
    def test_early_stop_finds_the_fixed_count_root(self, log_ratio_std, log_bound, seed):
        eigs, bound, kl0 = _kl_solve_inputs(log_ratio_std, math.exp(log_bound), seed, 64)
        early = pm._solve_kl_multiplier(eigs, bound, 10, kl0, stop_early=True)
        fixed = pm._solve_kl_multiplier(eigs, bound, 10, kl0, stop_early=False)
        active = kl0 > bound
        rel = (early - fixed).abs() / (fixed + 1.0)
        assert torch.all(rel[active] <= 1e-11)

    @pytest.fixture
    def steps(self, monkeypatch):
        """Records the solve's Newton steps (one ``_x_minus_log1p`` call each)."""
        calls = []
        monkeypatch.setattr(
            pm, "_x_minus_log1p", lambda x: calls.append(1) or x - torch.log1p(x)
        )
        return calls

    def test_early_stop_takes_few_steps_near_the_old_policy(self, steps):
        eigs, bound, kl0 = _kl_solve_inputs(0.1, COV_BOUND)
        pm._solve_kl_multiplier(eigs, bound, 10, kl0)
        assert 1 <= len(steps) <= 3

    def test_no_early_stop_under_vmap(self, steps):
        eigs, bound, kl0 = _kl_solve_inputs(0.1, COV_BOUND)
        vmapped = torch.vmap(lambda e, b, d: pm._solve_kl_multiplier(e, b, 10, d))
        batched = vmapped(eigs[None], bound[None], kl0[None])
        assert len(steps) == 10
        eager = pm._solve_kl_multiplier(eigs, bound, 10, kl0, stop_early=False)
        torch.testing.assert_close(batched[0], eager)


class TestGaussianProjectionGradients:
    @pytest.mark.parametrize("active", [True, False], ids=["active", "inactive"])
    @pytest.mark.parametrize("cov_type", COV_TYPES)
    @pytest.mark.parametrize("kind", KINDS)
    def test_projection_passes_gradcheck_in_float64(self, kind, cov_type, active):
        if active:
            loc, scale, old_loc, old_scale = far_pair((3,), 3, cov_type, seed=5)
        else:
            loc, scale, old_loc, old_scale = near_pair((3,), 3, cov_type, seed=5)
        proj = GaussianProjection(kind, MEAN_BOUND, COV_BOUND, cov_type=cov_type)
        if cov_type == "full":
            # Differentiate w.r.t. the free lower-triangular entries of the factor only.
            tril = torch.tril_indices(3, 3)

            def fn(m, entries):
                s = torch.zeros_like(scale)
                s[..., tril[0], tril[1]] = entries
                return proj(m, s, old_loc, old_scale)

            inputs = (
                loc.clone().requires_grad_(),
                scale[..., tril[0], tril[1]].clone().requires_grad_(),
            )
        else:

            def fn(m, s):
                return proj(m, s, old_loc, old_scale)

            inputs = (loc.clone().requires_grad_(), scale.clone().requires_grad_())
        assert torch.autograd.gradcheck(fn, inputs, eps=1e-7, atol=1e-6)

    def test_sqrtm_psd_passes_gradcheck_on_isotropic_matrix(self):
        a = (2.0 * torch.eye(3, dtype=torch.float64)).requires_grad_()
        assert torch.autograd.gradcheck(lambda m: pm.sqrtm_psd(0.5 * (m + m.T)), (a,))


class TestGaussianProjectionCompile:
    @pytest.mark.parametrize("cov_type", COV_TYPES)
    def test_kl_projection_compiled_fullgraph_matches_eager(self, cov_type):
        # float64 for the full case: its Cholesky round trips leave float32 gradients ~1e-3 apart
        # between any two op orderings, compiled or not.
        dtype = torch.float32 if cov_type == "diag" else torch.float64
        loc, scale, old_loc, old_scale = (
            t.to(dtype) for t in far_pair((16,), 4, cov_type, seed=6)
        )
        proj = GaussianProjection("kl", MEAN_BOUND, COV_BOUND, cov_type=cov_type)
        proj(loc, scale, old_loc, old_scale)  # first eager call runs the value checks

        def step(m, s):
            return proj(m, s, old_loc, old_scale)

        compiled = torch.compile(step, fullgraph=True)
        results = []
        for fn in (step, compiled):
            m, s = loc.clone().requires_grad_(), scale.clone().requires_grad_()
            new_loc, new_scale = fn(m, s)
            (new_loc.square().sum() + new_scale.square().sum()).backward()
            results.append((new_loc, new_scale, m.grad, s.grad))
        for got, expected in zip(results[1], results[0]):
            torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-5)


class TestEntropyControl:
    def test_entropy_control_raises_entropy_to_bound(self):
        loc, scale, old_loc, old_scale = near_pair((5,), 3, "diag")
        entropy = pm.gaussian_entropy(scale)
        target = float(entropy.max()) + 1.0
        proj = GaussianProjection(
            "kl", MEAN_BOUND, COV_BOUND, entropy_control=EntropyControl(target)
        )
        _, new_scale = proj(loc, scale, old_loc, old_scale)
        torch.testing.assert_close(
            pm.gaussian_entropy(new_scale), torch.full((5,), target, dtype=scale.dtype)
        )

    def test_entropy_control_inequality_leaves_high_entropy_alone(self):
        loc, scale, old_loc, old_scale = near_pair((5,), 3, "full")
        target = float(pm.gaussian_entropy(scale, "full").min()) - 1.0
        proj = GaussianProjection(
            "kl",
            MEAN_BOUND,
            COV_BOUND,
            cov_type="full",
            entropy_control=EntropyControl(target),
        )
        assert torch.equal(proj(loc, scale, old_loc, old_scale)[1], scale)

    @pytest.mark.parametrize("cov_type", COV_TYPES)
    def test_entropy_floor_that_does_not_bind_changes_no_value_or_gradient(
        self, cov_type
    ):
        # A floor below every state's entropy must leave training bit-for-bit as it was
        # without one (its factor is exp(0) = 1), not merely close: ablations rely on it.
        loc, scale, old_loc, old_scale = far_pair((7,), 3, cov_type)

        def project(control):
            proj = GaussianProjection(
                "kl", MEAN_BOUND, COV_BOUND, cov_type=cov_type, entropy_control=control
            )
            m, s = loc.clone().requires_grad_(), scale.clone().requires_grad_()
            new_loc, new_scale = proj(m, s, old_loc, old_scale)
            (new_loc.sin().sum() + new_scale.cos().sum()).backward()
            return new_loc, new_scale, m.grad, s.grad

        without = project(None)
        # below every projected state's entropy: the floor acts on the projection's output
        target = float(pm.gaussian_entropy(without[1].detach(), cov_type).min()) - 1.0
        for got, expected in zip(project(EntropyControl(target)), without):
            assert torch.equal(got, expected)

    def test_entropy_control_equality_lowers_entropy_to_bound(self):
        loc, scale, old_loc, old_scale = near_pair((5,), 3, "diag")
        target = float(pm.gaussian_entropy(scale).min()) - 1.0
        control = EntropyControl(target, equality=True)
        _, new_scale = GaussianProjection(
            "kl", MEAN_BOUND, COV_BOUND, entropy_control=control
        )(loc, scale, old_loc, old_scale)
        torch.testing.assert_close(
            pm.gaussian_entropy(new_scale), torch.full((5,), target, dtype=scale.dtype)
        )

    @pytest.mark.parametrize(
        "schedule, expected",
        [
            ("constant", [0.0, 0.0, 0.0]),
            ("linear", [2.0, 1.0, 0.0]),
            ("exponential", [2.0, 1.0, 0.5]),
        ],
    )
    def test_entropy_schedule_values(self, schedule, expected):
        control = EntropyControl(
            0.0, initial=2.0, schedule=schedule, total_steps=2, decay=0.5
        )
        got = [float(control.bound(torch.tensor(t))) for t in range(3)]
        assert got == pytest.approx(expected)

    def test_projection_step_advances_entropy_schedule(self):
        proj = TRPLProjection(
            "kl",
            MEAN_BOUND,
            COV_BOUND,
            entropy_control=EntropyControl(
                0.0, initial=1.0, schedule="linear", total_steps=4
            ),
        )
        proj.step()
        proj.step()
        assert int(proj.projection.entropy_step) == 2


class TestProjectionErrors:
    @pytest.mark.parametrize("bound", [0.0, -1.0, float("nan"), float("inf")])
    def test_bad_bound_raises_naming_argument(self, bound):
        with pytest.raises(ValueError, match="mean_bound"):
            GaussianProjection("kl", bound, COV_BOUND)
        with pytest.raises(ValueError, match="cov_bound"):
            GaussianProjection("kl", MEAN_BOUND, bound)

    def test_unknown_kind_raises_with_choices(self):
        with pytest.raises(ValueError, match=r"kind='kld'.*frobenius"):
            GaussianProjection("kld", MEAN_BOUND, COV_BOUND)

    def test_unknown_cov_type_raises_with_choices(self):
        with pytest.raises(ValueError, match=r"cov_type='dense'.*full"):
            GaussianProjection("kl", MEAN_BOUND, COV_BOUND, cov_type="dense")

    @pytest.mark.parametrize("bad", [0.0, -1.0, float("nan")])
    def test_non_positive_scale_raises_at_first_call(self, bad):
        loc, scale, old_loc, old_scale = near_pair((3,), 2, "diag")
        scale = scale.clone()
        scale[1, 0] = bad
        with pytest.raises(ValueError, match="scale must be finite"):
            GaussianProjection("kl", MEAN_BOUND, COV_BOUND)(
                loc, scale, old_loc, old_scale
            )

    def test_full_cov_with_vector_scale_raises_shape_error(self):
        loc, scale, old_loc, old_scale = near_pair((3,), 2, "diag")
        with pytest.raises(ValueError, match=r"scale_tril has shape \(3, 2\)"):
            GaussianProjection("kl", MEAN_BOUND, COV_BOUND, cov_type="full")(
                loc, scale, old_loc, old_scale
            )

    def test_mismatched_old_shapes_raise(self):
        loc, scale, old_loc, old_scale = near_pair((3,), 2, "diag")
        with pytest.raises(ValueError, match="old parameters"):
            GaussianProjection("kl", MEAN_BOUND, COV_BOUND)(
                loc, scale, old_loc[:2], old_scale[:2]
            )

    def test_missing_tensordict_key_raises_naming_it(self):
        from tensordict import TensorDict

        td = TensorDict(loc=torch.zeros(2, 1), scale=torch.ones(2, 1), batch_size=[2])
        with pytest.raises(KeyError, match="old_loc"):
            TRPLProjection("kl", MEAN_BOUND, COV_BOUND)(td)


class TestTRPLProjectionComposition:
    """The projection composes with tensordict / TorchRL modules (issue 2, §2)."""

    @staticmethod
    def _actor(cov_type, distribution_class, k=3, obs=4):
        from tensordict.nn import TensorDictModule, TensorDictSequential
        from torchrl.modules import ProbabilisticActor

        n_scale = k if cov_type == "diag" else k * k
        net = torch.nn.Linear(obs, k + n_scale)
        scale_key = "scale" if cov_type == "diag" else "scale_tril"

        def split(out):
            loc, raw = out[..., :k], out[..., k:]
            if cov_type == "diag":
                return loc, torch.nn.functional.softplus(raw) + 1e-3
            raw = raw.reshape(*raw.shape[:-1], k, k)
            diag = (
                torch.nn.functional.softplus(torch.diagonal(raw, dim1=-2, dim2=-1))
                + 1e-3
            )
            return loc, torch.tril(raw, -1) + torch.diag_embed(diag)

        params = TensorDictModule(
            lambda obs_: split(net(obs_)),
            in_keys=["observation"],
            out_keys=["loc", scale_key],
        )
        proj = TRPLProjection("kl", MEAN_BOUND, COV_BOUND, cov_type=cov_type)
        actor = ProbabilisticActor(
            TensorDictSequential(params, proj),
            in_keys={"loc": "proj_loc", scale_key: f"proj_{scale_key}"},
            distribution_class=distribution_class,
            return_log_prob=True,
        )
        return actor, net, scale_key

    @pytest.mark.parametrize(
        "cov_type, dist_name",
        [
            ("diag", "IndependentNormal"),
            ("diag", "TanhNormal"),
            ("full", "MultivariateNormal"),
        ],
    )
    def test_projected_actor_log_prob_is_differentiable(self, cov_type, dist_name):
        from tensordict import TensorDict
        from torchrl.modules import IndependentNormal, TanhNormal

        dist_class = {
            "IndependentNormal": IndependentNormal,
            "TanhNormal": TanhNormal,
            "MultivariateNormal": torch.distributions.MultivariateNormal,
        }[dist_name]
        torch.manual_seed(0)
        actor, net, scale_key = self._actor(cov_type, dist_class)
        obs = torch.randn(8, 4)
        # Old policy far from the current one, so the projection is active.
        old = TensorDict(observation=obs, batch_size=[8])
        with torch.no_grad():
            loc, scale = actor.module[0].module[0](old)["loc"], old[scale_key]
        td = TensorDict(
            observation=obs,
            old_loc=loc + 1.0,
            **{f"old_{scale_key}": 2.0 * scale},
            batch_size=[8],
        )
        td = actor(td)
        assert td["action_log_prob"].shape == (8,)
        td["action_log_prob"].sum().backward()
        assert net.weight.grad is not None and torch.isfinite(net.weight.grad).all()
        assert net.weight.grad.abs().sum() > 0
        # The distribution was built from the projected parameters, not the raw ones.
        assert not torch.allclose(td["proj_loc"], td["loc"])


class TestStateIndependentScale:
    @pytest.mark.parametrize("kind", KINDS)
    def test_projection_of_expanded_state_independent_std_reaches_its_parameter(
        self, kind
    ):
        # As AddStateIndependentNormalScale does: one std vector expanded to the batch.
        log_std = torch.zeros(3, dtype=torch.float64, requires_grad=True)
        loc, _, old_loc, old_scale = far_pair((6,), 3, "diag", seed=7)
        scale = log_std.exp().expand(6, 3)
        new_loc, new_scale = GaussianProjection(kind, MEAN_BOUND, COV_BOUND)(
            loc, scale, old_loc, old_scale
        )
        _, cov_d = pm.trust_region_distance(
            kind, new_loc, new_scale, old_loc, old_scale, "diag"
        )
        assert torch.all(cov_d <= COV_BOUND * (1 + 1e-4))
        new_scale.sum().backward()
        assert torch.isfinite(log_std.grad).all() and log_std.grad.abs().sum() > 0
