"""The score-function SAC control (``recipes/sac/score_function.py``).

Its actor gradient must be an unbiased estimate of the gradient SAC's reparameterised actor
loss follows; everything else is TorchRL's ``SACLoss``.
"""

from __future__ import annotations

from pathlib import Path

import pytest
import torch
from omegaconf import OmegaConf
from tensordict import TensorDict
from torchrl.data import Bounded
from torchrl.objectives import SACLoss

from recipes.common import make_actor, make_critic
from recipes.sac.score_function import ScoreFunctionSACLoss

ROOT = Path(__file__).resolve().parents[1]
OBS, ACT = 3, 2


def _modules(distribution: str):
    net = OmegaConf.load(ROOT / "recipes" / "sac" / "config.yaml").network
    net.hidden_sizes = [8]
    net.distribution = distribution
    spec = Bounded(-1.0, 1.0, shape=(ACT,), dtype=torch.float64)
    return make_actor(net, OBS, spec).double(), make_critic(net, OBS, ACT).double()


def _losses(distribution: str, actor_samples: int):
    torch.manual_seed(0)
    actor, qvalue = _modules(distribution)
    common = dict(num_qvalue_nets=2, fixed_alpha=True, alpha_init=0.5)
    sf = ScoreFunctionSACLoss(actor, qvalue, actor_samples=actor_samples, **common)
    sac = SACLoss(actor, qvalue, **common)
    # The same actor and the same twin critics in both (each loss draws its own ensemble).
    sac.qvalue_network_params.data.copy_(sf.qvalue_network_params.data)
    sac.actor_network_params.data.copy_(sf.actor_network_params.data)
    return sf, sac


def _actor_gradient(loss, batch) -> torch.Tensor:
    params = list(loss.actor_network_params.values(True, True))
    value, _ = loss.actor_loss(batch)
    return torch.cat([g.flatten() for g in torch.autograd.grad(value, params)])


def _states(n: int) -> TensorDict:
    state = torch.tensor([[0.3, -1.2, 0.8]], dtype=torch.float64)
    return TensorDict({"observation": state.expand(n, OBS).clone()}, [n])


@pytest.mark.parametrize("distribution", ["tanh_normal", "normal"])
def test_actor_gradient_matches_the_reparameterised_one_in_expectation(distribution):
    # One state: SAC's gradient averaged over many reparameterised draws against the
    # score-function estimate with as many fresh actions, both of E[Q - α log π].
    draws = 100_000
    sf, sac = _losses(distribution, actor_samples=draws)
    torch.manual_seed(1)
    expected = _actor_gradient(sac, _states(draws))
    torch.manual_seed(2)
    estimate = _actor_gradient(sf, _states(1))
    assert expected.norm() > 1e-3
    relative_error = (estimate - expected).norm() / expected.norm()
    assert relative_error < 0.05, relative_error


def test_actor_gradient_includes_the_entropy_term():
    # Without α log π in the scored value the estimate would follow Q alone: with α = 0.5
    # the two gradients differ by far more than the test above allows.
    draws = 100_000
    sf, sac = _losses("normal", actor_samples=draws)
    torch.manual_seed(1)
    with_entropy = _actor_gradient(sac, _states(draws))
    sac.log_alpha.data.fill_(-30.0)  # α ≈ 0: Q alone
    torch.manual_seed(1)
    q_only = _actor_gradient(sac, _states(draws))
    assert (with_entropy - q_only).norm() / with_entropy.norm() > 0.2


def test_temperature_sees_the_mean_log_prob_of_the_drawn_actions():
    sf, _ = _losses("tanh_normal", actor_samples=4)
    _, meta = sf.actor_loss(_states(5))
    assert meta["log_prob"].shape == (5,) and not meta["log_prob"].requires_grad
    assert torch.isfinite(meta["log_prob"]).all()


@pytest.mark.parametrize("samples", [1, 0, 2.5])
def test_fewer_than_two_actions_per_state_is_refused_by_name(samples):
    actor, qvalue = _modules("tanh_normal")
    with pytest.raises(ValueError, match="loss.actor_samples"):
        ScoreFunctionSACLoss(actor, qvalue, actor_samples=samples)


def test_recipe_refuses_an_unknown_actor_gradient_by_name(tmp_path):
    from hydra import compose, initialize_config_dir

    from recipes.sac import train as sac_train

    with initialize_config_dir(str(ROOT / "recipes" / "sac"), version_base="1.3"):
        cfg = compose("config", overrides=["loss.actor_gradient=reinforce"])
    actor, qvalue = _modules("tanh_normal")
    with pytest.raises(ValueError, match="loss.actor_gradient='reinforce'"):
        sac_train.make_loss_module(cfg, actor, qvalue)
