"""The critic's off-policy lambda-return (``VLearnLoss(critic_lambda=...)``, issue 7).

:func:`off_policy_lambda_return` must reduce to what TorchRL already computes in its
special cases: the TD(lambda) return on-policy, V-trace's value target at lambda = 1,
and the paper's one-step target at lambda = 0.
"""

from __future__ import annotations

import pytest
import torch
from hypothesis import given, settings, strategies as st
from test_retrace_advantage import _loss, _slices, _trajectories, GAMMA, TORCHRL_TOL
from torchrl.objectives.value.functional import (
    td_lambda_return_estimate,
    vtrace_advantage_estimate,
)
from torchrl_vlearn.objectives import off_policy_lambda_return

pytestmark = pytest.mark.filterwarnings(
    "ignore:No target network updater:UserWarning"
)

_shapes = dict(
    seed=st.integers(0, 10_000), batch=st.integers(1, 4), time=st.integers(1, 9)
)


def _one_step(reward, next_value, terminated):
    return reward + GAMMA * (~terminated) * next_value


def _replayed(seed, batch, time):
    """Random slices with truncated weights and their one-step targets."""
    value, next_value, reward, done, terminated, log_ratio = _trajectories(
        seed, batch, time
    )
    rho = log_ratio.exp().clamp_max(1.0)
    y = _one_step(reward, next_value, terminated)
    return value, next_value, reward, done, terminated, log_ratio, rho, y


@settings(max_examples=40, deadline=None)
@given(lmbda=st.floats(0.0, 1.0), **_shapes)
def test_on_policy_it_is_torchrl_td_lambda_return(lmbda, seed, batch, time):
    _, next_value, reward, done, terminated, _ = _trajectories(seed, batch, time)
    y = _one_step(reward, next_value, terminated)
    ones = torch.ones_like(y)
    ours = off_policy_lambda_return(y, next_value, ones, ones, done, GAMMA, lmbda)
    expected = td_lambda_return_estimate(
        GAMMA, lmbda, next_value.unsqueeze(-1), reward.unsqueeze(-1),
        done.unsqueeze(-1), terminated.unsqueeze(-1),
    )  # fmt: skip
    # TorchRL's TD(lambda) runs to the end of its trajectory tensor; ours stops at the
    # slice's end as well, which is where a TorchRL trajectory tensor ends too.
    torch.testing.assert_close(ours, expected.squeeze(-1), **TORCHRL_TOL)


@settings(max_examples=40, deadline=None)
@given(**_shapes)
def test_lambda_one_bootstraps_on_the_vtrace_target(seed, batch, time):
    value, next_value, reward, done, terminated, log_ratio, rho, y = _replayed(
        seed, batch, time
    )
    ours = off_policy_lambda_return(y, next_value, rho, rho, done, GAMMA, 1.0)
    _, vtrace_target = vtrace_advantage_estimate(
        GAMMA, log_ratio.unsqueeze(-1), torch.zeros_like(log_ratio).unsqueeze(-1),
        *(x.unsqueeze(-1) for x in (value, next_value, reward)),
        done.unsqueeze(-1), terminated.unsqueeze(-1),
    )  # fmt: skip
    vtrace_target = vtrace_target.squeeze(-1)
    # y_t = r_t + gamma v_{t+1} inside an episode; the slice's last step and the step
    # before an episode's end keep the one-step target
    expected = y.clone()
    inside = ~done[:, :-1]
    expected[:, :-1] = torch.where(
        inside, reward[:, :-1] + GAMMA * vtrace_target[:, 1:], y[:, :-1]
    )
    torch.testing.assert_close(ours, expected, **TORCHRL_TOL)


@settings(max_examples=20, deadline=None)
@given(**_shapes)
def test_lambda_zero_is_the_one_step_target(seed, batch, time):
    _, next_value, _, done, _, _, rho, y = _replayed(seed, batch, time)
    ours = off_policy_lambda_return(y, next_value, rho, rho, done, GAMMA, 0.0)
    assert torch.equal(ours, y)


def test_a_later_action_the_policy_never_takes_adds_nothing():
    # next_value[t] is V(s_{t+1}); step 1's action has weight 0, so step 0's target
    # stays one-step, and step 1's own target still sees step 2 through c_2 = 1
    y = torch.tensor([[1.0, 2.0, 4.0]])
    next_value = torch.tensor([[0.5, 1.0, 0.0]])
    weight = torch.tensor([[1.0, 0.0, 1.0]])
    done = torch.zeros(1, 3, dtype=torch.bool)
    ours = off_policy_lambda_return(y, next_value, weight, weight, done, 0.5, 1.0)
    # step 1: y_1 + gamma * rho_2 * (y_2 - V(s_2)) = 2 + 0.5 * (4 - 1)
    torch.testing.assert_close(ours, torch.tensor([[1.0, 3.5, 4.0]]))


# --- in VLearnLoss --------------------------------------------------------------------


def test_critic_lambda_outside_zero_one_is_refused():
    with pytest.raises(ValueError, match=r"critic_lambda=-0.1.*\[0, 1\]"):
        _loss(0.0, critic_lambda=-0.1)


@pytest.mark.parametrize("critic_loss", ["vtrace", "none"])
def test_critic_lambda_is_refused_outside_the_weighted_target(critic_loss):
    with pytest.raises(ValueError, match=rf"critic_loss='{critic_loss}'.*critic_lambda=0"):
        _loss(0.0, critic_lambda=0.9, critic_loss=critic_loss)


def test_a_flat_batch_is_refused_with_critic_lambda():
    loss = _loss(0.0, critic_lambda=0.9)
    batch = _slices(loss.actor_network).reshape(-1)
    with pytest.raises(ValueError, match=r"critic_lambda=0.9.*\[num_slices, time\]"):
        loss(batch)


def test_critic_target_on_policy_is_td_lambda_of_the_target_critic():
    loss = _loss(0.0, critic_lambda=0.8, num_value_nets=1)
    batch = _slices(loss.actor_network)
    batch["next", "done"][1, 2] = batch["next", "terminated"][1, 2] = True
    _, meta = loss.critic_loss(batch)
    with torch.no_grad():
        next_value = loss.state_values(batch.get("next"), target=True, combined=True)
    expected = td_lambda_return_estimate(
        GAMMA, 0.8, next_value.unsqueeze(-1), batch["next", "reward"],
        batch["next", "done"], batch["next", "terminated"],
    )  # fmt: skip
    torch.testing.assert_close(meta["value_target"], expected.squeeze(-1))


def test_critic_lambda_leaves_the_actor_loss_alone():
    torch.manual_seed(0)
    loss = _loss(0.0, critic_lambda=0.9)
    batch = _slices(loss.actor_network)
    with_lambda = loss(batch.clone())
    loss.critic_lambda = 0.0
    without = loss(batch.clone())
    torch.testing.assert_close(with_lambda["loss_actor"], without["loss_actor"])
    assert not torch.allclose(with_lambda["loss_critic"], without["loss_critic"])
