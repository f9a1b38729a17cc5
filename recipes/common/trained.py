"""A run brought back from its last checkpoint, to evaluate, watch or analyse its policy
without training it further."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from omegaconf import DictConfig, OmegaConf
from torch import nn
from torchrl_vlearn.modules import NormalizedObservation, RunningObservationNorm

from recipes.common.checkpoints import load_run_checkpoint
from recipes.common.data import make_replay_buffer
from recipes.common.envs import make_environment
from recipes.common.loop import Agent, restore_checkpoint
from recipes.common.networks import make_observation_norm


def recipe_module(cfg: DictConfig):
    """The recipe module whose ``make_agent`` built a run of config ``cfg``."""
    if "projection" in cfg:  # only Vlearn's config has a trust region
        from recipes.vlearn import train
    else:
        from recipes.sac import train
    return train


@dataclass
class TrainedRun:
    """The agent of a run's last checkpoint, with what its policy needs to act."""

    cfg: DictConfig
    agent: Agent
    obs_norm: RunningObservationNorm | None
    replay_buffer: object | None
    frames: int
    path: Path

    @property
    def eval_policy(self) -> nn.Module:
        """The policy the run evaluated with (Vlearn: the projected policy's mean),
        reading raw observations as the environment gives them."""
        policy = self.agent.eval_policy or self.agent.actor
        if self.obs_norm is not None:
            policy = NormalizedObservation(policy, self.obs_norm)
        return policy


def load_trained_run(run_dir: str | Path, *, replay_buffer: bool = False) -> TrainedRun:
    """Rebuild ``run_dir``'s agent and observation norm from ``checkpoints/last.pt``.

    Args:
        run_dir: a run directory the recipes wrote.
        replay_buffer: also restore the replay buffer's rows (the run must have been made
            with ``checkpoint.replay_buffer=true``). Defaults to ``False``: a buffer can
            take gigabytes, and acting needs none of it.

    Raises:
        FileNotFoundError: no checkpoint in ``run_dir``.
        ValueError: ``replay_buffer=True`` and the checkpoint holds none.
    """
    path, state = load_run_checkpoint(run_dir)
    cfg = OmegaConf.create(state["config"])
    if replay_buffer and state.get("replay_buffer") is None:
        raise ValueError(
            f"{path} was saved without its replay buffer (checkpoint.replay_buffer=false): "
            "rerun the training with checkpoint.replay_buffer=true to analyse its "
            "transitions."
        )
    if not replay_buffer:
        state = {**state, "replay_buffer": None}
    env = make_environment(cfg.env)
    obs_dim = env.observation_spec["observation"].shape[-1]
    agent = recipe_module(cfg).make_agent(cfg, obs_dim, env.action_spec_unbatched)
    env.close()
    obs_norm = make_observation_norm(cfg.network, obs_dim, "cpu")
    buffer = make_replay_buffer(
        cfg.replay_buffer, batch_size=cfg.optim.batch_size, device="cpu"
    )
    # the loss holds the actor's parameters, which the acting module shares (tested)
    counters = restore_checkpoint(agent, buffer, state, path, obs_norm)
    return TrainedRun(
        cfg, agent, obs_norm, buffer if replay_buffer else None, counters.frames, path
    )
