"""Tests of :class:`torchrl_vlearn.objectives.AdaptivePessimism` and the Monte-Carlo
returns it measures the critics against.

The critics here are constants, :math:`V_i(s) = c_i` (a linear critic with zero weights),
so the twins' mean and spread are known exactly; with ``gamma = 0`` and a terminated
episode the return-to-go is the reward itself at every state.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings, strategies as st
from tensordict import TensorDict

from torchrl_vlearn.objectives import (
    AdaptivePessimism,
    discounted_return_to_go,
    value_error,
    VLearnLoss,
)
from torchrl_vlearn.objectives.pessimism import unbiased_return_steps

from conftest import make_actor, make_critic, OBS_DIM


def constant_critics_loss(c1: float, c2: float, pessimism: float | None = 1.0):
    """A VLearnLoss whose twin critics output ``c1`` and ``c2`` in every state."""
    torch.manual_seed(0)
    kwargs = (
        {"ensemble_reduction": "pessimistic", "ensemble_pessimism": pessimism}
        if pessimism is not None
        else {}
    )
    loss = VLearnLoss(make_actor(), make_critic(), **kwargs)
    params = loss.value_network_params
    with torch.no_grad():
        params["module", "weight"].zero_()
        params["module", "bias"].copy_(torch.tensor([[c1], [c2]]))
    return loss


def episode(rewards, terminated: bool = True) -> TensorDict:
    rewards = torch.as_tensor(rewards, dtype=torch.float32)
    steps = rewards.numel()
    done = torch.zeros(steps, 1, dtype=torch.bool)
    done[-1] = terminated
    return TensorDict(
        {
            "observation": torch.randn(steps, OBS_DIM),
            ("next", "reward"): rewards.reshape(steps, 1),
            ("next", "terminated"): done,
        },
        [steps],
    )


class TestReturnsToGo:
    @settings(max_examples=50, deadline=None)
    @given(
        rewards=st.lists(
            st.floats(-10, 10, allow_nan=False), min_size=1, max_size=30
        ),
        gamma=st.floats(0.0, 0.999),
    )
    def test_satisfy_the_bellman_recursion(self, rewards, gamma):
        reward = torch.tensor(rewards, dtype=torch.float64)
        to_go = discounted_return_to_go(reward, gamma)
        assert to_go[-1] == reward[-1]
        torch.testing.assert_close(to_go[:-1], reward[:-1] + gamma * to_go[1:])

    def test_first_return_is_the_discounted_sum(self):
        reward = torch.tensor([1.0, 2.0, 3.0], dtype=torch.float64)
        assert discounted_return_to_go(reward, 0.5)[0] == 1.0 + 0.5 * 2.0 + 0.25 * 3.0

    def test_truncated_episode_leaves_out_the_states_near_its_cut(self):
        # 3 / (1 - 0.5) = 6 steps before the end are left out of a 20-step episode
        assert unbiased_return_steps(20, 0.5) == 14
        reward = torch.randn(20, dtype=torch.float64)
        values = discounted_return_to_go(reward, 0.5).clone()
        values[14:] = 1e6  # states whose return the cut biases: never read
        assert value_error(values, reward, 0.5) == 0.0

    def test_short_truncated_episode_keeps_its_first_half(self):
        assert unbiased_return_steps(8, 0.99) == 4

    def test_terminated_episode_keeps_every_state(self):
        assert unbiased_return_steps(20, 0.99, terminated=True) == 20


class TestAdaptivePessimism:
    def test_rate_one_jumps_to_the_pessimism_with_no_error(self):
        # mean 0, spread 1, returns -0.3: V-bar - 0.3 sigma is unbiased
        loss = constant_critics_loss(-1.0, 1.0)
        ep = episode([-0.3] * 10)
        AdaptivePessimism(loss, rate=1.0, gamma=0.0).update(ep)
        assert loss.ensemble_pessimism.item() == pytest.approx(0.3)
        # the loss reads the buffer: its combined estimate is now unbiased on the episode
        combined = loss.state_values(ep, combined=True)
        assert combined.mean().item() == pytest.approx(-0.3)

    def test_moves_rate_of_the_way_from_where_it_was(self):
        loss = constant_critics_loss(-1.0, 1.0, pessimism=1.0)
        AdaptivePessimism(loss, rate=0.5, gamma=0.0).update(episode([-0.3] * 10))
        assert loss.ensemble_pessimism.item() == pytest.approx(0.65)

    def test_overestimating_mean_moves_toward_the_min(self):
        loss = constant_critics_loss(-1.0, 1.0, pessimism=0.0)
        AdaptivePessimism(loss, rate=0.1, gamma=0.0).update(episode([-5.0] * 10))
        assert loss.ensemble_pessimism.item() == pytest.approx(0.1)  # target 1, clipped

    def test_underestimating_mean_moves_toward_the_mean(self):
        loss = constant_critics_loss(-1.0, 1.0, pessimism=1.0)
        AdaptivePessimism(loss, rate=0.1, gamma=0.0).update(episode([5.0] * 10))
        assert loss.ensemble_pessimism.item() == pytest.approx(0.9)  # target 0, clipped

    def test_identical_critics_leave_the_pessimism_as_it_was(self):
        loss = constant_critics_loss(2.0, 2.0, pessimism=0.4)
        metrics = AdaptivePessimism(loss, rate=1.0, gamma=0.0).update(episode([0.0] * 5))
        assert loss.ensemble_pessimism.item() == pytest.approx(0.4)
        assert metrics["train/episode_ensemble_spread"] == 0.0

    def test_reports_both_errors_with_the_pessimism_it_measured_under(self):
        loss = constant_critics_loss(1.0, 3.0, pessimism=0.5)  # mean 2, spread 1
        metrics = AdaptivePessimism(loss, rate=1.0, gamma=0.0).update(episode([0.0] * 4))
        assert metrics["train/episode_value_error_mean"].item() == pytest.approx(2.0)
        assert metrics["train/episode_value_error"].item() == pytest.approx(1.5)
        assert metrics["train/ensemble_pessimism"].item() == pytest.approx(1.0)

    def test_adapted_pessimism_is_saved_with_the_loss(self):
        loss = constant_critics_loss(-1.0, 1.0)
        AdaptivePessimism(loss, rate=1.0, gamma=0.0).update(episode([-0.3] * 10))
        fresh = constant_critics_loss(-1.0, 1.0)
        fresh.load_state_dict(loss.state_dict())
        assert fresh.ensemble_pessimism.item() == pytest.approx(0.3)

    def test_refuses_a_loss_without_the_pessimistic_reduction(self):
        with pytest.raises(ValueError, match="ensemble_reduction='pessimistic'"):
            AdaptivePessimism(constant_critics_loss(0.0, 1.0, None), rate=0.1, gamma=0.9)

    @pytest.mark.parametrize("rate", [0.0, -0.1, 1.5])
    def test_refuses_a_rate_outside_zero_to_one(self, rate):
        with pytest.raises(ValueError, match=f"rate={rate!r}"):
            AdaptivePessimism(constant_critics_loss(0.0, 1.0), rate=rate, gamma=0.9)
