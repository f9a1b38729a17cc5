"""Tests of :class:`torchrl_vlearn.objectives.VLearnLoss` (SPEC §2–4, issue 3)."""

from __future__ import annotations

import math

import pytest
import torch
from conftest import ACT_DIM, make_actor, make_batch, make_critic, OBS_DIM
from tensordict import TensorDict
from tensordict.nn import TensorDictModule
from torchrl.data import LazyTensorStorage, TensorDictPrioritizedReplayBuffer
from torchrl.modules import ProbabilisticActor, TanhNormal
from torchrl.modules.distributions import Delta
from torchrl.objectives import SoftUpdate
from torchrl_vlearn.objectives import VLearnLoss
from torchrl_vlearn.objectives._targets import (
    clip_fraction,
    effective_sample_size,
    importance_weights,
)

from torchrl_vlearn.modules import EntropyControl, TRPLProjection, gaussian_entropy

GAMMA = 0.9
LOSSES = ("loss_critic", "loss_actor", "loss_trust_region")
pytestmark = pytest.mark.filterwarnings(
    # TorchRL warns whenever a loss with target params runs without an updater.
    "ignore:No target network updater:UserWarning"
)


def make_loss(actor, critic, **kwargs) -> VLearnLoss:
    loss = VLearnLoss(actor, critic, **kwargs)
    loss.make_value_estimator(gamma=GAMMA)
    return loss


def make_projection(family: str = "normal"):
    cov_type = "full" if family == "full" else "diag"
    return TRPLProjection("kl", mean_bound=0.05, cov_bound=0.005, cov_type=cov_type)


def perturb_(params, scale: float, seed: int) -> None:
    """Moves every leaf of ``params`` by seeded noise (targets then differ)."""
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for leaf in params.values(True, True):
            leaf.add_(scale * torch.randn(leaf.shape, generator=generator))


def assert_grad_only(loss_fn, term, owners: tuple[str, ...]) -> None:
    """``term`` moves exactly the parameters whose names start with ``owners``."""
    loss_fn.zero_grad()
    term.backward(retain_graph=True)
    for name, p in loss_fn.named_parameters():
        moved = p.grad is not None and bool(p.grad.abs().sum() > 0)
        assert moved == name.startswith(owners), f"{name}: moved={moved}"
    for name, buffer in loss_fn.named_buffers():
        assert buffer.grad is None, f"{name} got a gradient"


def linear_values(params, obs):
    """Plain-torch V_i(obs) of the linear critic ensemble, shape [N, B]."""
    weight, bias = params["module", "weight"], params["module", "bias"]
    return torch.einsum("noi,bi->nb", weight, obs) + bias


def linear_gaussian(params, obs):
    """Plain-torch (loc, scale) of the linear ``normal`` actor."""
    layer = params["module", "0", "module", "0"]
    out = obs @ layer["weight"].T + layer["bias"]
    loc, log_scale = out.chunk(2, -1)
    return loc, log_scale.exp()


def normal_log_prob(loc, scale, action):
    z = (action - loc) / scale
    return (-0.5 * z**2 - scale.log() - 0.5 * math.log(2 * math.pi)).sum(-1)


def hand_batch(actor) -> TensorDict:
    """Four transitions: one terminated, one truncated; ratios 2.7, 0.61, 0.14, 1.22."""
    obs = torch.tensor(
        [[0.5, -1.0, 0.2], [1.0, 0.3, -0.4], [-0.7, 0.1, 0.9], [0.0, 0.6, 0.3]]
    )
    action = torch.tensor([[0.3, -0.2], [1.1, 0.4], [-0.5, 0.8], [0.2, 0.1]])
    batch = TensorDict(observation=obs, action=action, batch_size=[4])
    with torch.no_grad():
        log_prob = actor.get_dist(batch.copy()).log_prob(action)
    batch["action_log_prob"] = log_prob - torch.tensor([1.0, -0.5, -2.0, 0.2])
    batch["next"] = TensorDict(
        observation=obs.flip(0) + 0.1,
        reward=torch.tensor([[1.0], [-0.5], [0.3], [2.0]]),
        terminated=torch.tensor([[False], [True], [False], [False]]),
        truncated=torch.tensor([[False], [False], [True], [False]]),
        batch_size=[4],
    )
    batch["next", "done"] = batch["next", "terminated"] | batch["next", "truncated"]
    return batch


def hand_log_prob_and_advantage(loss, batch) -> tuple[torch.Tensor, torch.Tensor]:
    """log pi~(a|s) (with gradient) and A = r + gamma (1 - term) min V(s') - min V(s)
    of ``hand_batch``, written out from SPEC §4."""
    log_prob = loss.policy_params(batch.clone())["proj_log_prob"]
    values = loss.state_values(batch).min(0).values
    next_values = loss.state_values(batch["next"]).min(0).values
    alive = torch.tensor([1.0, 0.0, 1.0, 1.0])
    advantage = (
        batch["next", "reward"].squeeze(-1) + GAMMA * alive * next_values
    ).detach() - values.detach()
    return log_prob, advantage


class TestVLearnLoss:
    @pytest.mark.parametrize("family", ["normal", "tanh", "full"])
    @pytest.mark.parametrize("with_projection", [False, True])
    def test_vlearn_loss_on_policy_consistency(self, family, with_projection):
        torch.manual_seed(0)
        actor, critic = make_actor(family), make_critic()
        projection = make_projection(family) if with_projection else None
        loss = make_loss(actor, critic, projection=projection)
        batch = make_batch(actor)
        out = loss(batch)
        assert out["importance_weight_mean"].item() == pytest.approx(1.0, abs=1e-5)
        assert out["importance_weight_max"].item() == pytest.approx(1.0, abs=1e-5)
        assert out["ess"].item() == pytest.approx(1.0, abs=1e-5)
        assert out["kl_projected_old"].item() == pytest.approx(0.0, abs=1e-6)
        # ρ = 1: the WIS critic loss is the plain TD(0) loss.
        values = linear_values(loss.value_network_params, batch["observation"])
        next_values = linear_values(
            loss.target_value_network_params, batch["next", "observation"]
        )
        not_terminated = (~batch["next", "terminated"]).float().squeeze(-1)
        y = (
            batch["next", "reward"].squeeze(-1)
            + GAMMA * not_terminated * next_values.min(0).values
        )
        td0 = ((values - y) ** 2).mean(-1).sum()
        torch.testing.assert_close(out["loss_critic"], td0, rtol=1e-5, atol=1e-6)

    @pytest.mark.parametrize("critic_loss", ["wis", "vtrace", "none"])
    def test_vlearn_loss_critic_variants_match_hand_computation(
        self, tiny_actor, tiny_critic, critic_loss
    ):
        loss = make_loss(
            tiny_actor, tiny_critic, critic_loss=critic_loss, ratio_clip=1.5
        )
        perturb_(loss.target_value_network_params, 0.3, seed=3)
        batch = hand_batch(tiny_actor)
        out = loss(batch)

        loc, scale = linear_gaussian(loss.actor_network_params, batch["observation"])
        log_ratio = (
            normal_log_prob(loc, scale, batch["action"]) - batch["action_log_prob"]
        )
        rho = torch.minimum(log_ratio.exp(), torch.tensor(1.5))
        values = linear_values(loss.value_network_params, batch["observation"])
        target = linear_values(loss.target_value_network_params, batch["observation"])
        next_target = linear_values(
            loss.target_value_network_params, batch["next", "observation"]
        )
        reward = batch["next", "reward"].squeeze(-1)
        alive = torch.tensor([1.0, 0.0, 1.0, 1.0])  # only the terminated one stops
        y = reward + GAMMA * alive * next_target.min(0).values
        if critic_loss == "wis":
            expected = (rho * (values - y) ** 2).mean(-1).sum()
        elif critic_loss == "vtrace":
            v = target.min(0).values + rho * (y - target.min(0).values)
            expected = ((values - v) ** 2).mean(-1).sum()
        else:
            expected = ((values - y) ** 2).mean(-1).sum()
        torch.testing.assert_close(out["loss_critic"], expected.detach())
        torch.testing.assert_close(out["importance_weight_mean"], rho.mean().detach())
        assert out["clip_fraction"].item() == 0.25

    @pytest.mark.parametrize("critic_loss", ["wis", "vtrace", "none"])
    def test_critic_loss_alone_equals_the_joint_term_without_online_next_values(
        self, tiny_actor, tiny_critic, critic_loss
    ):
        # a critic-only step calls critic_loss alone: same loss and gradient as the
        # joint forward's term, with the target (not online) critics at s'
        loss = make_loss(tiny_actor, tiny_critic, critic_loss=critic_loss)
        perturb_(loss.target_value_network_params, 0.3, seed=3)
        batch = hand_batch(tiny_actor)
        alone = loss.critic_loss(batch.clone())[0]
        joint = loss(batch.clone())["loss_critic"]
        torch.testing.assert_close(alone, joint)
        params = list(loss.value_network_params.values(True, True))
        torch.testing.assert_close(
            torch.autograd.grad(alone, params), torch.autograd.grad(joint, params)
        )
        values = loss.value_predictions(batch, online_next=False)
        expected = {"value", "target_next_value"}
        assert set(values) == expected | (
            {"target_value"} if critic_loss == "vtrace" else set()
        )

    @pytest.mark.parametrize("reduction", ["min", "mean"])
    def test_combined_state_values_follow_ensemble_reduction(
        self, tiny_actor, tiny_critic, reduction
    ):
        loss = make_loss(tiny_actor, tiny_critic, ensemble_reduction=reduction)
        perturb_(loss.value_network_params, 0.3, seed=4)
        batch = hand_batch(tiny_actor)
        values = linear_values(loss.value_network_params, batch["observation"])
        expected = values.min(0).values if reduction == "min" else values.mean(0)
        torch.testing.assert_close(loss.state_values(batch), values)
        torch.testing.assert_close(loss.state_values(batch, combined=True), expected)

    @pytest.mark.parametrize(
        "pessimism, reference",
        [(1.0, lambda v: v.min(0).values), (0.0, lambda v: v.mean(0))],
        ids=["one_is_the_min", "zero_is_the_mean"],
    )
    def test_pessimistic_reduction_of_twin_critics_spans_mean_to_min(
        self, tiny_actor, tiny_critic, pessimism, reference
    ):
        loss = make_loss(
            tiny_actor,
            tiny_critic,
            ensemble_reduction="pessimistic",
            ensemble_pessimism=pessimism,
        )
        perturb_(loss.value_network_params, 0.3, seed=4)
        batch = hand_batch(tiny_actor)
        values = linear_values(loss.value_network_params, batch["observation"])
        torch.testing.assert_close(
            loss.state_values(batch, combined=True), reference(values)
        )

    @pytest.mark.parametrize(
        "kwargs, target_combine, advantage_combine",
        [
            (
                {"ensemble_reduction": "mean", "ratio_clip": 1.5},
                lambda v: v.mean(0),
                lambda v: v.mean(0),
            ),
            (
                # for two members the population std is half their distance
                {"ensemble_reduction": "pessimistic", "ensemble_pessimism": 0.5},
                lambda v: v.mean(0) - 0.5 * (v[0] - v[1]).abs() / 2,
                lambda v: v.mean(0) - 0.5 * (v[0] - v[1]).abs() / 2,
            ),
            (
                {"ensemble_reduction": "min", "advantage_ensemble_reduction": "mean"},
                lambda v: v.min(0).values,
                lambda v: v.mean(0),
            ),
            (
                {"ensemble_reduction": "mean", "advantage_ensemble_reduction": "min"},
                lambda v: v.mean(0),
                lambda v: v.min(0).values,
            ),
        ],
        ids=[
            "mean",
            "pessimistic_half",
            "min_target_mean_advantage",
            "mean_target_min_advantage",
        ],
    )
    def test_ensemble_reductions_enter_target_and_advantage(
        self, tiny_actor, tiny_critic, kwargs, target_combine, advantage_combine
    ):
        loss = make_loss(tiny_actor, tiny_critic, **kwargs)
        perturb_(loss.value_network_params, 0.3, seed=4)
        perturb_(loss.target_value_network_params, 0.3, seed=3)
        batch = hand_batch(tiny_actor)
        out = loss(batch)

        obs, next_obs = batch["observation"], batch["next", "observation"]
        loc, scale = linear_gaussian(loss.actor_network_params, obs)
        log_ratio = (
            normal_log_prob(loc, scale, batch["action"]) - batch["action_log_prob"]
        )
        rho = torch.minimum(log_ratio.exp(), torch.tensor(loss.ratio_clip))
        reward = batch["next", "reward"].squeeze(-1)
        alive = torch.tensor([1.0, 0.0, 1.0, 1.0])
        values = linear_values(loss.value_network_params, obs)
        next_target = linear_values(loss.target_value_network_params, next_obs)
        y = reward + GAMMA * alive * target_combine(next_target)
        expected_critic = (rho * (values - y) ** 2).mean(-1).sum()
        next_values = linear_values(loss.value_network_params, next_obs)
        advantage = (
            reward
            + GAMMA * alive * advantage_combine(next_values)
            - advantage_combine(values)
        )
        torch.testing.assert_close(out["loss_critic"], expected_critic.detach())
        torch.testing.assert_close(out["advantage_mean"], advantage.mean().detach())
        torch.testing.assert_close(
            out["loss_actor"], -(rho * advantage).mean().detach()
        )

    @pytest.mark.parametrize("with_projection", [False, True])
    def test_vlearn_loss_actor_matches_hand_computation(
        self, tiny_actor, tiny_critic, with_projection
    ):
        projection = make_projection() if with_projection else None
        loss = make_loss(tiny_actor, tiny_critic, projection=projection, ratio_clip=1.5)
        perturb_(loss.target_actor_network_params, 0.5, seed=4)
        perturb_(loss.target_value_network_params, 0.3, seed=3)
        batch = hand_batch(tiny_actor)
        out = loss(batch)

        obs = batch["observation"]
        loc, scale = linear_gaussian(loss.actor_network_params, obs)
        if with_projection:
            old_loc, old_scale = linear_gaussian(loss.target_actor_network_params, obs)
            proj_loc, proj_scale = projection.project(loc, scale, old_loc, old_scale)
            mean_part, cov_part = projection.trust_region_distance(
                loc, scale, proj_loc.detach(), proj_scale.detach()
            )
            expected_tr = (mean_part + cov_part).mean()
            assert expected_tr.item() > 1e-3  # the trust region is active
        else:
            proj_loc, proj_scale, expected_tr = loc, scale, torch.zeros(())
        log_ratio = (
            normal_log_prob(proj_loc, proj_scale, batch["action"])
            - batch["action_log_prob"]
        )
        rho = torch.minimum(log_ratio.exp(), torch.tensor(1.5))
        values = linear_values(loss.value_network_params, obs).min(0).values
        next_values = linear_values(
            loss.value_network_params, batch["next", "observation"]
        )
        alive = torch.tensor([1.0, 0.0, 1.0, 1.0])
        advantage = (
            batch["next", "reward"].squeeze(-1)
            + GAMMA * alive * next_values.min(0).values
            - values
        )
        expected = -(rho * advantage.detach()).mean()
        torch.testing.assert_close(out["loss_actor"], expected)
        torch.testing.assert_close(out["loss_trust_region"], expected_tr.detach())
        torch.testing.assert_close(out["advantage_mean"], advantage.mean().detach())
        # The actor gradient is that of the plain computation.
        grads = torch.autograd.grad(
            out["loss_actor"], list(loss.actor_network_params.values(True, True))
        )
        expected_grads = torch.autograd.grad(
            expected, list(loss.actor_network_params.values(True, True))
        )
        for grad, expected_grad in zip(grads, expected_grads):
            torch.testing.assert_close(grad, expected_grad)

    @pytest.mark.parametrize("with_projection", [False, True])
    def test_vlearn_loss_truncated_score_keeps_the_value_and_weights_the_score(
        self, tiny_actor, tiny_critic, with_projection
    ):
        batch = hand_batch(tiny_actor)  # ratios 2.7, 0.61, 0.14, 1.22: one above 1.5
        outs, grads = {}, {}
        for estimator in ("ratio", "truncated_score"):
            projection = make_projection() if with_projection else None
            torch.manual_seed(0)  # the same critics for both estimators
            loss = make_loss(
                tiny_actor,
                tiny_critic,
                projection=projection,
                ratio_clip=1.5,
                policy_gradient=estimator,
            )
            out = loss(batch.clone())
            params = list(loss.actor_network_params.values(True, True))
            log_prob, advantage = hand_log_prob_and_advantage(loss, batch)
            rho = torch.minimum(
                (log_prob - batch["action_log_prob"]).exp(), torch.tensor(1.5)
            )
            # the score-function form: rho_bar * grad log pi~ * A, for every sample
            score = -(rho.detach() * log_prob * advantage).mean()
            outs[estimator] = out["loss_actor"].detach()
            grads[estimator] = torch.autograd.grad(out["loss_actor"], params)
            if estimator == "truncated_score":
                for grad, expected in zip(
                    grads[estimator], torch.autograd.grad(score, params)
                ):
                    torch.testing.assert_close(grad, expected)
        torch.testing.assert_close(outs["ratio"], outs["truncated_score"])
        # the truncated sample is the only difference, and it makes one
        assert not all(
            torch.allclose(a, b)
            for a, b in zip(grads["ratio"], grads["truncated_score"])
        )

    @pytest.mark.parametrize("with_projection", [False, True])
    def test_vlearn_loss_dual_clip_truncates_negative_advantages_at_dual_clip(
        self, tiny_actor, tiny_critic, with_projection
    ):
        batch = hand_batch(tiny_actor)  # ratios 2.7, 0.61, 0.14, 1.22
        projection = make_projection() if with_projection else None
        loss = make_loss(
            tiny_actor,
            tiny_critic,
            projection=projection,
            policy_gradient="dual_clip",
            dual_clip=2.0,
        )
        out = loss(batch.clone())
        log_prob, advantage = hand_log_prob_and_advantage(loss, batch)
        assert (advantage < 0).any() and (advantage >= 0).any()
        ratio = (log_prob - batch["action_log_prob"]).exp()
        # truncated at 1 (ratio_clip) where A >= 0, at 2 (dual_clip) where A < 0; a
        # truncated sample keeps its value and loses its gradient
        cap = torch.where(advantage < 0, 2.0, 1.0)
        rho = torch.where(ratio <= cap, ratio, cap)
        expected = -(rho * advantage).mean()
        torch.testing.assert_close(out["loss_actor"], expected)
        params = list(loss.actor_network_params.values(True, True))
        for grad, expected_grad in zip(
            torch.autograd.grad(out["loss_actor"], params),
            torch.autograd.grad(expected, params),
        ):
            torch.testing.assert_close(grad, expected_grad)

    @pytest.mark.parametrize("option", ["advantage_centering", "advantage_normalization"])
    def test_vlearn_loss_centres_or_standardises_the_advantage_over_the_batch(
        self, tiny_actor, tiny_critic, option
    ):
        torch.manual_seed(0)
        loss = make_loss(tiny_actor, tiny_critic, ratio_clip=1.5, **{option: True})
        batch = hand_batch(tiny_actor)
        out = loss(batch.clone())
        log_prob, advantage = hand_log_prob_and_advantage(loss, batch)
        used = advantage - advantage.mean()
        if option == "advantage_normalization":
            used = used / advantage.std()
        rho = importance_weights(log_prob, batch["action_log_prob"], 1.5)
        expected = -(rho * used).mean()
        torch.testing.assert_close(out["loss_actor"], expected)
        # the diagnostics report the advantage before it is centred
        torch.testing.assert_close(out["advantage_mean"], advantage.mean())
        params = list(loss.actor_network_params.values(True, True))
        for grad, expected_grad in zip(
            torch.autograd.grad(out["loss_actor"], params),
            torch.autograd.grad(expected, params),
        ):
            torch.testing.assert_close(grad, expected_grad)

    def test_vlearn_loss_centred_advantage_ignores_a_constant_shift_of_the_rewards(
        self, tiny_actor, tiny_critic
    ):
        # A constant added to every reward shifts every advantage by it; centred, the
        # actor's loss and gradient do not see it (uncentred they do).
        batch = hand_batch(tiny_actor)
        shifted = batch.clone()
        shifted["next", "reward"] += 5.0
        # without terminations, the shift reaches every advantage alike
        for data in (batch, shifted):
            data["next", "terminated"].zero_()
        results = {}
        for centring in (False, True):
            for name, data in (("plain", batch), ("shifted", shifted)):
                torch.manual_seed(0)
                loss = make_loss(
                    tiny_actor, tiny_critic, ratio_clip=1.5, advantage_centering=centring
                )
                out = loss(data.clone())
                params = list(loss.actor_network_params.values(True, True))
                results[centring, name] = torch.autograd.grad(out["loss_actor"], params)
        for a, b in zip(results[True, "plain"], results[True, "shifted"]):
            torch.testing.assert_close(a, b)
        assert not all(
            torch.allclose(a, b)
            for a, b in zip(results[False, "plain"], results[False, "shifted"])
        )

    def test_vlearn_loss_dual_clip_at_ratio_clip_is_the_ratio_estimator(
        self, tiny_actor, tiny_critic
    ):
        batch = hand_batch(tiny_actor)
        grads, values = [], []
        for options in ({}, {"policy_gradient": "dual_clip", "dual_clip": 1.5}):
            torch.manual_seed(0)  # the same critics for both estimators
            loss = make_loss(tiny_actor, tiny_critic, ratio_clip=1.5, **options)
            out = loss(batch.clone())
            values.append(out["loss_actor"])
            params = list(loss.actor_network_params.values(True, True))
            grads.append(torch.autograd.grad(out["loss_actor"], params))
        torch.testing.assert_close(values[1], values[0])
        for grad, expected in zip(*grads[::-1]):
            torch.testing.assert_close(grad, expected)

    @pytest.mark.parametrize("with_projection", [False, True])
    def test_vlearn_loss_gradient_routing(
        self, tiny_actor, tiny_critic, with_projection
    ):
        projection = make_projection() if with_projection else None
        loss = make_loss(
            tiny_actor, tiny_critic, projection=projection, entropy_coef=0.1
        )
        perturb_(loss.target_actor_network_params, 0.5, seed=4)
        out = loss(make_batch(tiny_actor))
        assert_grad_only(loss, out["loss_critic"], ("value_network_params",))
        assert_grad_only(loss, out["loss_actor"], ("actor_network_params",))
        assert_grad_only(loss, out["loss_entropy"], ("actor_network_params",))
        if with_projection:
            assert_grad_only(loss, out["loss_trust_region"], ("actor_network_params",))
        else:
            assert not out["loss_trust_region"].requires_grad
        params = list(loss.parameters())
        assert len(params) == len({id(p) for p in params})
        for key in out.keys():
            assert key.startswith("loss_") or not out[key].requires_grad, key

    @pytest.mark.parametrize("family", ["normal", "tanh", "full"])
    def test_vlearn_loss_finite_gradients_at_old_policy(self, family):
        torch.manual_seed(0)
        actor = make_actor(family)
        loss = make_loss(actor, make_critic(), projection=make_projection(family))
        out = loss(make_batch(actor))
        sum(out[key] for key in LOSSES).backward()
        for name, p in loss.named_parameters():
            assert torch.isfinite(p.grad).all(), name

    def test_vlearn_loss_truncated_bootstraps_terminated_does_not(
        self, tiny_actor, tiny_critic
    ):
        loss = make_loss(tiny_actor, tiny_critic)
        batch = make_batch(tiny_actor)  # sample 0 terminated, sample 1 truncated
        _, meta = loss.critic_loss(batch)
        reward = batch["next", "reward"].squeeze(-1)
        next_value = linear_values(
            loss.target_value_network_params, batch["next", "observation"]
        )
        next_value = next_value.min(0).values
        torch.testing.assert_close(meta["value_target"][0], reward[0])
        torch.testing.assert_close(
            meta["value_target"][1], reward[1] + GAMMA * next_value[1]
        )
        assert (next_value[:2].abs() > 1e-2).all()  # so the two cases differ

    @pytest.mark.parametrize("critic_loss", ["wis", "none"])
    def test_vlearn_loss_bandit_converges_to_its_estimate(self, critic_loss):
        """Paper §3.2: WIS reaches Σρr/Σρ, no-IS the behaviour mean."""
        torch.manual_seed(0)
        actor, critic = make_actor("normal", obs_dim=1, act_dim=1), make_critic(
            obs_dim=1
        )
        with torch.no_grad():
            layer = actor.module[0].module[0]
            layer.weight.zero_()
            layer.bias.copy_(torch.tensor([1.0, 0.0]))  # π = N(1, 1)
        loss = make_loss(actor, critic, critic_loss=critic_loss, ratio_clip=1e3)
        size = 512
        action = torch.randn(size, 1)  # b = N(0, 1)
        behaviour = -0.5 * action.squeeze(-1) ** 2 - 0.5 * math.log(2 * math.pi)
        reward = action + 0.1 * torch.randn(size, 1)
        batch = TensorDict(
            observation=torch.zeros(size, 1), action=action, action_log_prob=behaviour,
            next=TensorDict(
                observation=torch.zeros(size, 1), reward=reward,
                done=torch.ones(size, 1, dtype=torch.bool),
                terminated=torch.ones(size, 1, dtype=torch.bool), batch_size=[size]),
            batch_size=[size],
        )  # fmt: skip
        # The loss is quadratic in each bias, curvature 2 mean(ρ̄) ≈ 2: lr 0.3 contracts
        # the error by ≤ 0.5 a step.
        optim = torch.optim.SGD(loss.value_network_params.parameters(), lr=0.3)
        for _ in range(100):
            optim.zero_grad()
            loss.critic_loss(batch)[0].backward()
            optim.step()
        rho = (
            -0.5 * (action.squeeze(-1) - 1.0) ** 2
            - 0.5 * math.log(2 * math.pi)
            - behaviour
        ).exp()
        wis = (rho * reward.squeeze(-1)).sum() / rho.sum()
        expected = wis if critic_loss == "wis" else reward.mean()
        assert (wis - reward.mean()).abs() > 0.5  # the two estimates are far apart
        fitted = loss.value_network_params["module", "bias"].squeeze(-1)
        torch.testing.assert_close(fitted, expected.expand(2), rtol=0, atol=1e-4)

    def test_vlearn_loss_set_keys_renames_and_rejects_unknown(self, tiny_actor, batch):
        critic = TensorDictModule(torch.nn.Linear(OBS_DIM, 1), ["observation"], ["v"])
        renamed = make_loss(tiny_actor, critic)
        renamed.set_keys(
            value="v", reward="r", done="d", terminated="term",
            behaviour_log_prob="blp", priority="prio",
        )  # fmt: skip
        default = make_loss(tiny_actor, make_critic())
        default.load_state_dict(renamed.state_dict())
        other = batch.clone()
        other.rename_key_("action_log_prob", "blp")
        for old, new in (("reward", "r"), ("done", "d"), ("terminated", "term")):
            other.rename_key_(("next", old), ("next", new))
        out, expected = renamed(other), default(batch)
        for key in expected.keys():
            torch.testing.assert_close(out[key], expected[key])
        torch.testing.assert_close(other["prio"], batch["td_error"])
        assert ("next", "r") in renamed.in_keys and "blp" in renamed.in_keys
        renamed.set_keys(reward=None)
        assert renamed.tensor_keys.reward == "reward"
        with pytest.raises(ValueError, match="reward_key is not an accepted"):
            renamed.set_keys(reward_key="r")

    def test_vlearn_loss_reduction(self, tiny_actor, tiny_critic, batch):
        loss = make_loss(tiny_actor, tiny_critic, reduction="none")
        perturb_(loss.target_actor_network_params, 0.5, seed=4)
        per_sample = loss(batch.clone())
        for key in LOSSES:
            assert per_sample[key].shape == batch.shape, key
        loss.reduction = "mean"
        mean = loss(batch.clone())
        loss.reduction = "sum"
        total = loss(batch.clone())
        for key in LOSSES:
            torch.testing.assert_close(mean[key], per_sample[key].mean())
            torch.testing.assert_close(total[key], per_sample[key].sum())
        loss.reduction = "mean"
        weight = torch.linspace(0.1, 2.0, batch.shape[0])
        weighted = loss(batch.clone().set("priority_weight", weight))
        for key in LOSSES:
            expected = (per_sample[key] * weight).sum() / weight.sum()
            torch.testing.assert_close(weighted[key], expected)
        loss.use_prioritized_weights = False
        unweighted = loss(batch.clone().set("priority_weight", weight))
        torch.testing.assert_close(unweighted["loss_critic"], mean["loss_critic"])

    @pytest.mark.parametrize(
        "options",
        [{"stacked_ensemble": False}, {"deactivate_vmap": True}],
        ids=["vmap", "loop"],
    )
    def test_vlearn_loss_stacked_ensemble_equals_vmap_and_loop(self, options):
        # float64 and a two-layer LayerNorm critic, so every stacked layer kind is used
        torch.manual_seed(0)
        actor = make_actor("tanh").double()
        critic = TensorDictModule(
            torch.nn.Sequential(
                torch.nn.Linear(OBS_DIM, 8),
                torch.nn.LayerNorm(8),
                torch.nn.ReLU(),
                torch.nn.Linear(8, 1),
            ),
            in_keys=["observation"],
            out_keys=["state_value"],
        ).double()
        data = make_batch(actor.float()).apply(
            lambda x: x.double() if x.is_floating_point() else x
        )
        actor.double()
        stacked = make_loss(actor, critic, projection=make_projection())
        other = make_loss(actor, critic, projection=make_projection(), **options)
        assert stacked._uses_stacked_ensemble()
        assert not other._uses_stacked_ensemble()
        perturb_(stacked.target_value_network_params, 0.1, seed=3)
        other.load_state_dict(stacked.state_dict())
        out, expected = stacked(data.clone()), other(data.clone())
        for key in expected.keys():
            torch.testing.assert_close(out[key], expected[key], msg=key)
        sum(out[key] for key in LOSSES).backward()
        sum(expected[key] for key in LOSSES).backward()
        for (name, p), q in zip(stacked.named_parameters(), other.parameters()):
            torch.testing.assert_close(p.grad, q.grad, msg=name)

    def test_vlearn_loss_critics_start_different(self, tiny_actor, tiny_critic):
        weight = make_loss(tiny_actor, tiny_critic).value_network_params[
            "module", "weight"
        ]
        assert not torch.equal(weight[0], weight[1])

    def test_vlearn_loss_state_dict_round_trip(self, tiny_actor, tiny_critic, batch):
        loss = make_loss(tiny_actor, tiny_critic)
        perturb_(loss.target_actor_network_params, 0.5, seed=4)
        perturb_(loss.target_value_network_params, 0.3, seed=3)
        torch.manual_seed(9)
        restored = make_loss(make_actor(), make_critic())
        restored.load_state_dict(loss.state_dict())
        out, expected = restored(batch.clone()), loss(batch.clone())
        for key in expected.keys():
            torch.testing.assert_close(out[key], expected[key], rtol=0, atol=0)

    def test_vlearn_loss_changes_only_td_error_of_batch(
        self, tiny_actor, tiny_critic, batch
    ):
        loss = make_loss(tiny_actor, tiny_critic)
        before = batch.clone()
        loss(batch)
        assert batch["td_error"].shape == batch.shape
        assert not batch["td_error"].requires_grad
        assert set(batch.keys(True)) - set(before.keys(True)) == {"td_error"}
        assert (batch.exclude("td_error") == before).all()

    def test_vlearn_loss_prioritized_replay_round_trip(self, tiny_actor, tiny_critic):
        loss = make_loss(tiny_actor, tiny_critic)
        buffer = TensorDictPrioritizedReplayBuffer(
            alpha=0.7, beta=0.5, storage=LazyTensorStorage(64), batch_size=8,
            priority_key="td_error",
        )  # fmt: skip
        buffer.extend(make_batch(tiny_actor, batch_size=64))
        before = buffer._sampler._sum_tree[torch.arange(64)].clone()
        sample = buffer.sample()
        out = loss(sample)
        assert torch.isfinite(out["loss_critic"])
        buffer.update_tensordict_priority(sample)
        after = buffer._sampler._sum_tree[torch.arange(64)]
        changed = (after != before).nonzero().squeeze(-1)
        assert set(changed.tolist()) == set(sample["index"].tolist())

    def test_vlearn_loss_compiled_update_equals_eager(self):
        """A compiled update (loss, backward, Adam, SoftUpdate) of tiny nets: ~60 s CPU."""
        torch._dynamo.reset()
        losses, steps = [], []
        for _ in range(2):
            torch.manual_seed(0)
            projection = make_projection()
            loss = make_loss(make_actor(), make_critic(), projection=projection)
            optim = torch.optim.Adam(loss.parameters(), lr=1e-2)
            updater = SoftUpdate(loss, tau=0.1)

            def step(batch, loss=loss, optim=optim, updater=updater):
                out = loss(batch)
                sum(out[key] for key in LOSSES).backward()
                optim.step()
                optim.zero_grad()
                updater.step()
                return out.detach()

            losses.append(loss)
            steps.append(step)
        compiled = torch.compile(steps[1])
        for i in range(3):
            batch = make_batch(losses[0].actor_network, seed=10 + i)
            # Off-policy, so that no ratio sits exactly at the clip, where clip_fraction
            # would count float rounding.
            batch["action_log_prob"] += torch.linspace(-1.0, 1.0, batch.shape[0])
            eager, out = steps[0](batch.clone()), compiled(batch.clone())
            for key in eager.keys():
                torch.testing.assert_close(out[key], eager[key], rtol=1e-5, atol=1e-6)
        target = losses[1].target_actor_network_params
        torch.testing.assert_close(target, losses[0].target_actor_network_params)


class TestVLearnLossDiagnostics:
    @pytest.mark.parametrize("family", ["normal", "full"])
    def test_vlearn_loss_kl_diagnostics_match_torch_distributions(self, family):
        torch.manual_seed(0)
        actor = make_actor(family)
        loss = make_loss(actor, make_critic(), projection=make_projection(family))
        perturb_(loss.target_actor_network_params, 0.5, seed=3)  # pi_old != pi
        batch = make_batch(actor)
        out = loss(batch)
        policy = loss.policy_params(batch)
        keys = loss.tensor_keys

        def dist(loc, scale):
            if family == "full":
                return torch.distributions.MultivariateNormal(loc, scale_tril=scale)
            return torch.distributions.Independent(
                torch.distributions.Normal(loc, scale), 1
            )

        projected = dist(policy[keys.proj_loc], policy[keys.proj_scale])
        old = dist(policy[keys.old_loc], policy[keys.old_scale])
        current = dist(policy[keys.loc], policy[keys.scale])
        kl = torch.distributions.kl_divergence
        torch.testing.assert_close(out["kl_projected_old"], kl(projected, old).mean())
        torch.testing.assert_close(
            out["kl_current_projected"], kl(current, projected).mean()
        )
        torch.testing.assert_close(out["entropy"], projected.entropy().mean())
        # The KL projection bounds KL(projected || old) by mean_bound + cov_bound per state.
        assert bool((kl(projected, old) <= 0.05 + 0.005 + 1e-5).all())

    def test_vlearn_loss_reports_bound_activity(self, tiny_actor, tiny_critic, batch):
        loss = make_loss(tiny_actor, tiny_critic, projection=make_projection())
        out = loss(batch)  # pi = pi_old: no bound binds
        assert out["mean_bound_active"].item() == 0.0
        assert out["cov_bound_active"].item() == 0.0
        perturb_(loss.target_actor_network_params, 1.0, seed=4)
        out = loss(batch)
        assert out["mean_bound_active"].item() > 0.5
        assert out["cov_bound_active"].item() > 0.5

    @pytest.mark.parametrize("floor", ["below_all", "between", "above_all"])
    def test_vlearn_loss_reports_the_share_of_states_held_at_the_entropy_floor(
        self, tiny_actor, tiny_critic, batch, floor
    ):
        free = make_loss(tiny_actor, tiny_critic, projection=make_projection())
        perturb_(free.target_actor_network_params, 0.3, seed=4)
        with torch.no_grad():
            proj_scale = free.policy_params(batch)[free.tensor_keys.proj_scale]
            entropy = gaussian_entropy(proj_scale).sort().values
        # A floor in the widest gap between two states' entropies, so that rounding
        # cannot move a state across it.
        gaps = entropy[1:] - entropy[:-1]
        widest = int(gaps.argmax())
        assert gaps[widest] > 1e-2
        beta, expected = {
            "below_all": (entropy[0].item() - 1.0, 0.0),
            "between": (
                (entropy[widest] + entropy[widest + 1]).item() / 2,
                (widest + 1) / len(entropy),
            ),
            "above_all": (entropy[-1].item() + 1.0, 1.0),
        }[floor]
        projection = TRPLProjection(
            "kl", 0.05, 0.005, entropy_control=EntropyControl(target=beta)
        )
        floored = make_loss(tiny_actor, tiny_critic, projection=projection)
        floored.target_actor_network_params.update_(free.target_actor_network_params)
        out = floored(batch)
        assert "entropy_bound_active" in floored.out_keys
        assert out["entropy_bound_active"].item() == pytest.approx(expected)

    def test_vlearn_loss_reports_no_entropy_floor_without_entropy_control(
        self, tiny_actor, tiny_critic, batch
    ):
        loss = make_loss(tiny_actor, tiny_critic, projection=make_projection())
        assert "entropy_bound_active" not in loss.out_keys
        assert "entropy_bound_active" not in loss(batch).keys()


class TestVLearnLossInputs:
    def test_vlearn_loss_rejects_missing_behaviour_log_prob(
        self, tiny_actor, tiny_critic, batch
    ):
        with pytest.raises(KeyError, match=r"'action_log_prob'.*return_log_prob=True"):
            make_loss(tiny_actor, tiny_critic)(batch.exclude("action_log_prob"))

    def test_vlearn_loss_rejects_behaviour_log_prob_with_grad(
        self, tiny_actor, tiny_critic, batch
    ):
        batch["action_log_prob"] = batch["action_log_prob"].requires_grad_()
        with pytest.raises(ValueError, match="'action_log_prob' requires grad"):
            make_loss(tiny_actor, tiny_critic)(batch)

    @pytest.mark.parametrize(
        "key", ["action_log_prob", ("next", "reward")], ids=["log_prob", "reward"]
    )
    def test_vlearn_loss_rejects_non_finite(self, tiny_actor, tiny_critic, batch, key):
        batch[key][0] = float("nan") if key == "action_log_prob" else float("inf")
        with pytest.raises(ValueError, match="non-finite values at"):
            make_loss(tiny_actor, tiny_critic)(batch)
        # With the check off the loss runs (and is not finite: garbage in, garbage out).
        make_loss(tiny_actor, tiny_critic, check_inputs=False)(batch)

    @pytest.mark.parametrize("key", ["reward", "terminated", "observation"])
    def test_vlearn_loss_rejects_missing_next(
        self, tiny_actor, tiny_critic, batch, key
    ):
        with pytest.raises(KeyError, match=rf"\('next', '{key}'\)"):
            make_loss(tiny_actor, tiny_critic)(batch.exclude(("next", key)))

    def test_vlearn_loss_rejects_missing_action(self, tiny_actor, tiny_critic, batch):
        with pytest.raises(KeyError, match="'action'"):
            make_loss(tiny_actor, tiny_critic)(batch.exclude("action"))

    def test_vlearn_loss_rejects_non_probabilistic_actor(self, tiny_critic):
        actor = TensorDictModule(
            torch.nn.Linear(OBS_DIM, ACT_DIM), ["observation"], ["action"]
        )
        with pytest.raises(TypeError, match="needs a ProbabilisticActor"):
            VLearnLoss(actor, tiny_critic)

    def test_vlearn_loss_rejects_non_gaussian(self, tiny_critic):
        module = TensorDictModule(
            torch.nn.Linear(OBS_DIM, ACT_DIM), ["observation"], ["param"]
        )
        actor = ProbabilisticActor(module, in_keys=["param"], distribution_class=Delta)
        with pytest.raises(TypeError, match="projects Gaussian policies.*Delta"):
            VLearnLoss(actor, tiny_critic)

    def test_vlearn_loss_rejects_tanh_loc(self, tiny_actor, tiny_critic):
        actor = ProbabilisticActor(
            tiny_actor.module[0], in_keys=["loc", "scale"],
            distribution_class=TanhNormal,
            distribution_kwargs={"tanh_loc": True},
        )  # fmt: skip
        with pytest.raises(ValueError, match="tanh_loc"):
            VLearnLoss(actor, tiny_critic)

    @pytest.mark.parametrize(
        "kwargs, match",
        [
            (
                {"critic_loss": "q"},
                r"critic_loss='q'; choose one of \['none', 'vtrace', 'wis'\]",
            ),
            ({"ratio_clip": 0.0}, "ratio_clip=0.0"),
            ({"loss_function": "huber"}, "loss_function='huber'"),
            ({"reduction": "max"}, "reduction='max'"),
            ({"num_value_nets": 0}, "num_value_nets=0"),
            (
                {"ensemble_reduction": "max"},
                r"ensemble_reduction='max'; choose one of "
                r"\['min', 'mean', 'pessimistic'\]",
            ),
            (
                {"advantage_ensemble_reduction": "median"},
                r"advantage_ensemble_reduction='median'; choose one of",
            ),
            (
                {"ensemble_reduction": "pessimistic"},
                r"ensemble_pessimism=None with ensemble_reduction='pessimistic'",
            ),
            (
                {"advantage_ensemble_reduction": "pessimistic"},
                r"ensemble_pessimism=None with ensemble_reduction='min' and "
                r"advantage_ensemble_reduction='pessimistic'",
            ),
            (
                {"ensemble_pessimism": 0.5},
                r"ensemble_pessimism=0.5 with ensemble_reduction='min'",
            ),
            (
                {"ensemble_reduction": "pessimistic", "ensemble_pessimism": math.nan},
                r"ensemble_pessimism=nan; it must be a finite number",
            ),
            (
                {"policy_gradient": "reinforce"},
                r"policy_gradient='reinforce'; choose one of "
                r"\['ratio', 'truncated_score', 'dual_clip'\]",
            ),
            (
                {"policy_gradient": "dual_clip", "dual_clip": 0.5},
                r"dual_clip=0.5: .* at least ratio_clip=1.0",
            ),
        ],
        ids=[
            "critic_loss",
            "ratio_clip",
            "loss_function",
            "reduction",
            "num_value_nets",
            "ensemble_reduction",
            "advantage_ensemble_reduction",
            "pessimism_missing",
            "advantage_pessimism_missing",
            "pessimism_unused",
            "pessimism_nan",
            "policy_gradient",
            "dual_clip",
        ],
    )
    def test_vlearn_loss_rejects_bad_options(
        self, tiny_actor, tiny_critic, kwargs, match
    ):
        with pytest.raises(ValueError, match=match):
            VLearnLoss(tiny_actor, tiny_critic, **kwargs)

    def test_vlearn_loss_rejects_projection_of_other_cov_type(self, tiny_critic):
        with pytest.raises(ValueError, match="cov_type='diag'.*cov_type='full'"):
            VLearnLoss(
                make_actor("full"), tiny_critic, projection=make_projection("normal")
            )

    @pytest.mark.parametrize("shift", [500.0, -500.0], ids=["huge_ratio", "tiny_ratio"])
    def test_vlearn_loss_extreme_log_ratio_stays_finite(
        self, tiny_actor, tiny_critic, batch, shift
    ):
        batch["action_log_prob"] = batch["action_log_prob"] - shift
        loss = make_loss(tiny_actor, tiny_critic, ratio_clip=2.0)
        out = loss(batch)
        expected_weight = 2.0 if shift > 0 else 0.0
        assert out["importance_weight_max"].item() == expected_weight
        for key in out.keys():
            assert torch.isfinite(out[key]).all(), key
        sum(out[key] for key in LOSSES).backward()
        for name, p in loss.named_parameters():
            assert torch.isfinite(p.grad).all(), name

    def test_importance_weights_and_ess(self):
        log_prob = torch.tensor(
            [0.0, 1000.0, -1000.0, math.log(0.5)], requires_grad=True
        )
        weights = importance_weights(log_prob, torch.zeros(4), clip=1.0)
        torch.testing.assert_close(weights, torch.tensor([1.0, 1.0, 0.0, 0.5]))
        weights.sum().backward()
        # At the clip boundary (ρ = ε_ρ = 1, on-policy) the gradient still flows.
        torch.testing.assert_close(log_prob.grad, torch.tensor([1.0, 0.0, 0.0, 0.5]))
        torch.testing.assert_close(
            effective_sample_size(weights.detach()), torch.tensor(2.5**2 / (4 * 2.25))
        )
        assert effective_sample_size(torch.zeros(3)).item() == 0.0

    @pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
    def test_importance_weights_at_the_cap_up_to_round_off_keep_their_gradient(self, dtype):
        # A log-prob recomputed for a stored action differs from the stored one by
        # round-off of either sign; on-policy, the gradient must flow for both signs.
        eps = torch.finfo(dtype).eps
        log_prob = torch.tensor([4 * eps, -4 * eps, 1e-2], dtype=dtype, requires_grad=True)
        weights = importance_weights(log_prob, torch.zeros(3, dtype=dtype), clip=1.0)
        assert (weights <= 1.0).all()
        weights.sum().backward()
        torch.testing.assert_close(
            log_prob.grad, torch.tensor([1.0, 1.0, 0.0], dtype=dtype), rtol=1e-5, atol=0
        )
        assert clip_fraction(log_prob, torch.zeros(3, dtype=dtype), 1.0).item() == pytest.approx(1 / 3)
