"""The actor's off-policy GAE (``VLearnLoss(advantage_lambda=...)``, issue 7).

:func:`retrace_advantage` must reduce to what TorchRL already computes in its special
cases: GAE on-policy, V-trace's policy-gradient advantage at lambda = 1, the one-step
TD error at lambda = 0.
"""

from __future__ import annotations

import pytest
import torch
from conftest import make_actor, make_critic, OBS_DIM
from hypothesis import given, settings, strategies as st
from tensordict import TensorDict
from torchrl.objectives.value.functional import (
    generalized_advantage_estimate,
    vtrace_advantage_estimate,
)
from torchrl_vlearn.objectives import retrace_advantage, VLearnLoss

pytestmark = pytest.mark.filterwarnings(
    "ignore:No target network updater:UserWarning"
)

GAMMA = 0.9
# TorchRL's GAE and V-trace form their discounts (gamma * int(not_done)) in float32
TORCHRL_TOL = dict(rtol=1e-6, atol=1e-6)


def _trajectories(seed: int, batch: int, time: int):
    g = torch.Generator().manual_seed(seed)
    value = torch.randn(batch, time, dtype=torch.float64, generator=g)
    next_value = torch.randn(batch, time, dtype=torch.float64, generator=g)
    reward = torch.randn(batch, time, dtype=torch.float64, generator=g)
    done = torch.rand(batch, time, generator=g) < 0.2
    terminated = done & (torch.rand(batch, time, generator=g) < 0.5)
    log_ratio = torch.randn(batch, time, dtype=torch.float64, generator=g)
    # within an episode, step t's next state is step t+1's state
    next_value[:, :-1] = torch.where(done[:, :-1], next_value[:, :-1], value[:, 1:])
    return value, next_value, reward, done, terminated, log_ratio


def _delta(value, next_value, reward, terminated, gamma=GAMMA):
    return reward + gamma * (~terminated) * next_value - value


_shapes = dict(
    seed=st.integers(0, 10_000), batch=st.integers(1, 4), time=st.integers(1, 9)
)


@settings(max_examples=40, deadline=None)
@given(lmbda=st.floats(0.0, 1.0), **_shapes)
def test_on_policy_traces_give_torchrl_gae(lmbda, seed, batch, time):
    value, next_value, reward, done, terminated, _ = _trajectories(seed, batch, time)
    delta = _delta(value, next_value, reward, terminated)
    ours = retrace_advantage(delta, torch.ones_like(delta), done, GAMMA, lmbda)
    expected, _ = generalized_advantage_estimate(
        GAMMA, lmbda, *(x.unsqueeze(-1) for x in (value, next_value, reward)),
        done.unsqueeze(-1), terminated.unsqueeze(-1),
    )  # fmt: skip
    torch.testing.assert_close(ours, expected.squeeze(-1), **TORCHRL_TOL)


@settings(max_examples=40, deadline=None)
@given(**_shapes)
def test_lambda_one_is_vtrace_policy_gradient_advantage(seed, batch, time):
    value, next_value, reward, done, terminated, log_ratio = _trajectories(
        seed, batch, time
    )
    rho = log_ratio.exp().clamp_max(1.0)
    delta = _delta(value, next_value, reward, terminated)
    ours = retrace_advantage(delta, rho, done, GAMMA, 1.0)
    # TorchRL's V-trace multiplies in the actor's truncated weight rho_t; ours leaves
    # it to the loss.
    vtrace, _ = vtrace_advantage_estimate(
        GAMMA, log_ratio.unsqueeze(-1), torch.zeros_like(log_ratio).unsqueeze(-1),
        *(x.unsqueeze(-1) for x in (value, next_value, reward)),
        done.unsqueeze(-1), terminated.unsqueeze(-1),
    )  # fmt: skip
    torch.testing.assert_close(rho * ours, vtrace.squeeze(-1), **TORCHRL_TOL)


@settings(max_examples=20, deadline=None)
@given(**_shapes)
def test_lambda_zero_is_the_one_step_td_error(seed, batch, time):
    value, next_value, reward, done, terminated, log_ratio = _trajectories(
        seed, batch, time
    )
    delta = _delta(value, next_value, reward, terminated)
    trace = log_ratio.exp().clamp_max(1.0)
    assert torch.equal(retrace_advantage(delta, trace, done, GAMMA, 0.0), delta)


def test_a_zero_trace_cuts_the_later_steps_off():
    delta = torch.tensor([[1.0, 2.0, 4.0]])
    done = torch.zeros(1, 3, dtype=torch.bool)
    trace = torch.tensor([[1.0, 0.0, 1.0]])
    advantage = retrace_advantage(delta, trace, done, 0.5, 1.0)
    # step 1's action is one the current policy would never take: step 0 keeps its own
    # TD error; step 1 still sees step 2 (c_2 = 1)
    torch.testing.assert_close(advantage, torch.tensor([[1.0, 4.0, 4.0]]))


# --- in VLearnLoss --------------------------------------------------------------------


def _loss(lmbda: float, **kwargs) -> VLearnLoss:
    actor = make_actor()
    loss = VLearnLoss(actor, make_critic(), advantage_lambda=lmbda, **kwargs)
    loss.make_value_estimator(gamma=GAMMA)
    return loss


def _slices(actor, num_slices: int = 4, time: int = 5, seed: int = 0) -> TensorDict:
    """Rollouts of a random walk: state t+1 is step t's next state."""
    g = torch.Generator().manual_seed(seed)
    states = torch.randn(num_slices, time + 1, OBS_DIM, generator=g).cumsum(1)
    with torch.no_grad():
        obs = states[:, :-1].clone()
        batch = actor(TensorDict(observation=obs, batch_size=[num_slices, time]))
    flags = torch.zeros(num_slices, time, 1, dtype=torch.bool)
    batch["next"] = TensorDict(
        observation=states[:, 1:].clone(),
        reward=torch.randn(num_slices, time, 1, generator=g),
        done=flags.clone(), terminated=flags.clone(), truncated=flags.clone(),
        batch_size=[num_slices, time],
    )  # fmt: skip
    return batch


def test_lambda_outside_zero_one_is_refused():
    with pytest.raises(ValueError, match=r"advantage_lambda=1.5.*\[0, 1\]"):
        _loss(1.5)


def test_a_flat_batch_is_refused_with_lambda():
    loss = _loss(0.95)
    batch = _slices(loss.actor_network).reshape(-1)
    with pytest.raises(ValueError, match=r"\[num_slices, time\].*SliceSampler"):
        loss(batch)


def test_shuffled_transitions_in_slice_shape_are_refused():
    loss = _loss(0.95)
    batch = _slices(loss.actor_network)
    shuffled = batch.reshape(-1)[torch.randperm(batch.numel())].reshape(batch.shape)
    with pytest.raises(ValueError, match="not trajectory slices"):
        loss(shuffled)


def test_an_episode_end_inside_a_slice_is_accepted():
    loss = _loss(0.95)
    batch = _slices(loss.actor_network)
    # a new episode starts at step 3 of slice 0: step 2's next state is terminal
    batch["observation"][0, 3] += 100.0
    with pytest.raises(ValueError, match="not trajectory slices"):
        loss(batch.clone())
    batch["next", "done"][0, 2] = True
    batch["next", "terminated"][0, 2] = True
    loss(batch)


def test_actor_advantage_on_policy_is_gae_of_the_online_critic():
    loss = _loss(0.8, num_value_nets=1)
    batch = _slices(loss.actor_network)
    batch["next", "done"][1, 2] = batch["next", "terminated"][1, 2] = True
    _, meta = loss.actor_loss(batch)
    with torch.no_grad():
        value = loss.state_values(batch, combined=True)
        next_value = loss.state_values(batch.get("next"), combined=True)
    expected, _ = generalized_advantage_estimate(
        GAMMA, 0.8, value.unsqueeze(-1), next_value.unsqueeze(-1),
        batch["next", "reward"], batch["next", "done"], batch["next", "terminated"],
    )  # fmt: skip
    torch.testing.assert_close(meta["advantage"], expected.squeeze(-1))


def test_lambda_zero_on_slices_equals_the_flat_batch():
    torch.manual_seed(0)
    loss = _loss(0.0)
    batch = _slices(loss.actor_network)
    on_slices = loss(batch.clone())
    flat = loss(batch.reshape(-1))
    for key in ("loss_critic", "loss_actor", "advantage_mean"):
        torch.testing.assert_close(on_slices[key], flat[key])


def test_gradients_on_slices_are_finite():
    loss = _loss(0.95)
    out = loss(_slices(loss.actor_network))
    (out["loss_actor"] + out["loss_critic"] + out["loss_trust_region"]).backward()
    grads = [p.grad for p in loss.parameters() if p.grad is not None]
    assert grads and all(torch.isfinite(g).all() for g in grads)
