"""Deterministic evaluation, with the critic's values along the rollouts."""

from __future__ import annotations


import torch
from tensordict import TensorDictBase
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl_vlearn.objectives import value_error


def evaluate(env, policy, *, episodes: int, max_steps: int) -> list[float]:
    """Returns of ``episodes`` full episodes of ``policy`` (``None``: uniform random).

    The policy acts deterministically (the distribution's mode: ``tanh(loc)`` for
    ``TanhNormal``), as SPEC §4 evaluates.
    """
    return [
        float(r["next", "reward"].sum())
        for r in _rollouts(env, policy, episodes, max_steps)
    ]


def _rollouts(env, policy, episodes: int, max_steps: int) -> list[TensorDictBase]:
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return [
            env.rollout(max_steps, policy, break_when_any_done=True)
            for _ in range(episodes)
        ]


def evaluate_with_values(
    env, policy, value_fn, *, episodes: int, max_steps: int, gamma: float
) -> tuple[list[float], float]:
    """Episode returns, and the critic's mean error against Monte-Carlo returns.

    ``value_fn`` maps a rollout (``[T]`` TensorDict) to ``V(s_t)``, ``[T]``. The error is
    the mean of ``V(s_t) - G_t`` with ``G_t`` the discounted return-to-go in policy steps,
    over the states with at least ``3 / (1 - gamma)`` steps left before the episode's end
    (truncation biases ``G_t`` by under ``e^-3`` of the value scale there), or over the
    first half of the episode if it is shorter.
    """
    returns, errors = [], []
    for rollout in _rollouts(env, policy, episodes, max_steps):
        reward = rollout["next", "reward"].reshape(-1)
        returns.append(float(reward.sum()))
        with torch.no_grad():
            values = value_fn(rollout).reshape(-1)
        errors.append(value_error(values, reward, gamma))
    return returns, float(torch.stack(errors).mean())
