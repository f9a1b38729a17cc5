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
from torchrl.envs.utils import ExplorationType, set_exploration_type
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


def _losses(distribution: str, actor_samples: int, actor_actions: str = "fresh"):
    torch.manual_seed(0)
    actor, qvalue = _modules(distribution)
    common = dict(num_qvalue_nets=2, fixed_alpha=True, alpha_init=0.5)
    sf = ScoreFunctionSACLoss(
        actor, qvalue, actor_samples=actor_samples, actor_actions=actor_actions, **common
    )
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


def test_actor_gradient_follows_the_entropy_term_not_q_alone():
    # With α = 0.5 the estimate must be far from the gradient of E[Q] alone (α ≈ 0), by much
    # more than the 5% it is allowed to be from the gradient of E[Q - α log π] above.
    draws = 100_000
    sf, sac = _losses("normal", actor_samples=draws)
    sac.log_alpha.data.fill_(-30.0)  # α ≈ 0: Q alone
    torch.manual_seed(1)
    q_only = _actor_gradient(sac, _states(draws))
    torch.manual_seed(2)
    estimate = _actor_gradient(sf, _states(1))
    assert (estimate - q_only).norm() / q_only.norm() > 0.2


def _replayed(sf, states: TensorDict, log_ratio: float = 0.0) -> TensorDict:
    # Actions the current policy draws, stored with log b = log π − log_ratio.
    with (
        torch.no_grad(),
        set_exploration_type(ExplorationType.RANDOM),
        sf.actor_network_params.to_module(sf.actor_network),
    ):
        batch = sf.actor_network(states.clone())
    batch["action_log_prob"] = batch["action_log_prob"] - log_ratio
    return batch


@pytest.mark.parametrize("distribution", ["tanh_normal", "normal"])
def test_replayed_actor_gradient_matches_the_reparameterised_one_on_policy(distribution):
    # Replayed actions from the current policy (ρ = 1, at the truncation, where the
    # gradient still flows): the importance-weighted estimate is then unbiased too.
    draws = 100_000
    sf, sac = _losses(distribution, actor_samples=4, actor_actions="replayed")
    torch.manual_seed(1)
    expected = _actor_gradient(sac, _states(draws))
    torch.manual_seed(2)
    estimate = _actor_gradient(sf, _replayed(sf, _states(draws)))
    assert expected.norm() > 1e-3
    relative_error = (estimate - expected).norm() / expected.norm()
    assert relative_error < 0.05, relative_error


def test_replayed_actions_the_policy_now_favours_past_the_truncation_give_no_gradient():
    # π/b = e² > 1 = ε_ρ everywhere: every weight is truncated, as in Vlearn (SPEC §4).
    sf, _ = _losses("tanh_normal", actor_samples=4, actor_actions="replayed")
    gradient = _actor_gradient(sf, _replayed(sf, _states(64), log_ratio=2.0))
    assert torch.count_nonzero(gradient) == 0
    gradient = _actor_gradient(sf, _replayed(sf, _states(64), log_ratio=-2.0))
    assert gradient.norm() > 0


def test_replayed_actions_without_their_behaviour_log_prob_are_refused_by_name():
    sf, _ = _losses("tanh_normal", actor_samples=4, actor_actions="replayed")
    batch = _replayed(sf, _states(5)).exclude("action_log_prob")
    with pytest.raises(KeyError, match="action_log_prob.*return_log_prob=True"):
        sf.actor_loss(batch)


def _transitions(sf, n: int, terminated: bool, next_shift: float = 0.0) -> TensorDict:
    # Replayed on-policy transitions whose reward is min_i Q_i(s, a): ended there, the
    # one-step return is Q(s, a) itself.
    batch = _replayed(sf, _states(n))
    with torch.no_grad():
        q = sf._vmap_qnetworkN0(
            batch.select("observation", "action"), sf._cached_detached_qvalue_params
        )
        reward = q["state_action_value"].min(0)[0]
    batch["next"] = TensorDict(
        {
            "observation": batch["observation"] + next_shift,
            "reward": reward,
            "terminated": torch.full((n, 1), terminated),
            "done": torch.full((n, 1), terminated),
        },
        [n],
    )
    return batch


def _td_loss(sf):
    td = ScoreFunctionSACLoss(
        sf.actor_network,
        sf.qvalue_network,
        actor_samples=4,
        actor_actions="replayed",
        actor_advantage="td",
        num_qvalue_nets=2,
        fixed_alpha=True,
        alpha_init=0.5,
    )
    td.qvalue_network_params.data.copy_(sf.qvalue_network_params.data)
    td.actor_network_params.data.copy_(sf.actor_network_params.data)
    td.make_value_estimator(gamma=0.99)
    return td


def test_td_advantage_is_the_q_advantage_when_the_transition_ends_with_reward_q():
    sf, _ = _losses("tanh_normal", actor_samples=4, actor_actions="replayed")
    td = _td_loss(sf)
    batch = _transitions(sf, 32, terminated=True)
    torch.manual_seed(3)
    expected = _actor_gradient(sf, batch)
    torch.manual_seed(3)  # the same fresh actions at s (drawn before those at s')
    torch.testing.assert_close(_actor_gradient(td, batch), expected)


def test_td_advantage_bootstraps_from_the_next_state_unless_terminated():
    sf, _ = _losses("tanh_normal", actor_samples=4, actor_actions="replayed")
    td = _td_loss(sf)
    gradients = {}
    for terminated in (True, False):
        for shift in (0.0, 1.0):
            torch.manual_seed(3)
            batch = _transitions(sf, 32, terminated, next_shift=shift)
            torch.manual_seed(4)
            gradients[terminated, shift] = _actor_gradient(td, batch)
    torch.testing.assert_close(gradients[True, 0.0], gradients[True, 1.0])
    assert (gradients[False, 0.0] - gradients[False, 1.0]).norm() > 1e-3


def test_td_advantage_without_replayed_actions_is_refused_by_name():
    actor, qvalue = _modules("tanh_normal")
    with pytest.raises(ValueError, match="actor_actions='replayed'"):
        ScoreFunctionSACLoss(actor, qvalue, actor_advantage="td")


def test_an_unknown_actor_actions_is_refused_by_name():
    actor, qvalue = _modules("tanh_normal")
    with pytest.raises(ValueError, match="actor_actions='stored'"):
        ScoreFunctionSACLoss(actor, qvalue, actor_actions="stored")


def test_a_diverged_actor_is_refused_by_name():
    # A mean head at +inf with a finite std: the draws are inf, and so is log π of them.
    # (NaN parameters make torch's own sampler refuse a NaN std before this loss looks.)
    sf, _ = _losses("normal", actor_samples=4)
    linears = [m for m in sf.actor_network.modules() if isinstance(m, torch.nn.Linear)]
    with sf.actor_network_params.to_module(sf.actor_network), torch.no_grad():
        head = linears[-1]
        head.weight.zero_()
        head.bias[:ACT] = float("inf")  # loc; the scale half stays at its default
    with pytest.raises(FloatingPointError, match="actor has diverged"):
        sf.actor_loss(_states(5))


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


def test_recipe_passes_the_replayed_td_actor_to_the_loss():
    from hydra import compose, initialize_config_dir

    from recipes.sac import train as sac_train

    overrides = [
        "loss.actor_gradient=score_function",
        "loss.actor_actions=replayed",
        "loss.actor_advantage=td",
    ]
    with initialize_config_dir(str(ROOT / "recipes" / "sac"), version_base="1.3"):
        cfg = compose("config", overrides=overrides)
    actor, qvalue = _modules("tanh_normal")
    loss, _ = sac_train.make_loss_module(cfg, actor, qvalue)
    assert (loss.actor_actions, loss.actor_advantage) == ("replayed", "td")
