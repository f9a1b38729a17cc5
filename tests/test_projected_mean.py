"""ProjectedMeanPolicy: Vlearn's evaluation action is the projected policy's mode."""

from __future__ import annotations

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

from tests.conftest import make_actor, make_critic
from torchrl_vlearn.modules import ProjectedMeanPolicy, TRPLProjection
from torchrl_vlearn.objectives import VLearnLoss, VLearnTargetUpdate


def make_loss(family: str) -> VLearnLoss:
    torch.manual_seed(0)
    cov_type = "full" if family == "full" else "diag"
    loss = VLearnLoss(
        make_actor(family),
        make_critic(),
        projection=TRPLProjection("kl", 0.05, 0.005, cov_type=cov_type),
    )
    VLearnTargetUpdate(loss)
    with torch.no_grad():  # the actor far from pi_old: the projection binds
        loss.actor_network_params.data.apply_(lambda p: p.add_(0.5))
    return loss


def observations(n: int = 8) -> TensorDict:
    generator = torch.Generator().manual_seed(1)
    return TensorDict(observation=torch.randn(n, 3, generator=generator), batch_size=[n])


@pytest.mark.parametrize("family", ["normal", "tanh", "full"])
def test_action_is_the_projected_mode_not_the_actors(family):
    loss = make_loss(family)
    obs = observations()
    action = ProjectedMeanPolicy(loss)(obs.clone())["action"]
    scored = obs.clone().set("action", torch.zeros(8, 2))  # policy_params scores one
    proj_loc = loss.policy_params(scored)["proj_loc"].detach()
    expected = torch.tanh(proj_loc) if family == "tanh" else proj_loc
    torch.testing.assert_close(action, expected)
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        raw = loss.actor_network(obs.clone())["action"]
    assert not torch.allclose(action, raw)  # the raw mean is outside the trust region


def test_without_projection_it_is_the_actors_mode():
    torch.manual_seed(0)
    actor = make_actor("normal")
    loss = VLearnLoss(actor, make_critic())
    VLearnTargetUpdate(loss)
    obs = observations()
    with set_exploration_type(ExplorationType.DETERMINISTIC), torch.no_grad():
        raw = actor(obs.clone())["action"]
    torch.testing.assert_close(ProjectedMeanPolicy(loss)(obs.clone())["action"], raw)


def test_keys_follow_the_loss():
    loss = make_loss("normal")
    loss.set_keys(action="act")
    policy = ProjectedMeanPolicy(loss)
    assert policy.in_keys == ["observation"] and policy.out_keys == ["act"]
    assert policy(observations())["act"].shape == (8, 2)
