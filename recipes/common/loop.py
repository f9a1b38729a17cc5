"""The training loop both recipes run:

    collect -> extend -> update -> log -> evaluate -> checkpoint

with each block timed under ``timeit``."""

from __future__ import annotations

import contextlib
import csv
import json
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

import numpy as np
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from torch import nn
from torchrl._utils import timeit
from torchrl.modules import (
    ProbabilisticActor,
)
from torchrl.record.loggers import WandbLogger
from torchrl_vlearn.data import uniform_log_prob
from torchrl_vlearn.modules import (
    NormalizedObservation,
    RunningObservationNorm,
)

from recipes.common.checkpoints import (
    CHECKPOINT_VERSION,
    CheckpointError,
    check_resume_config,
    last_checkpoint_path,
    load_checkpoint,
    load_module_state,
    rng_state,
    save_checkpoint,
    set_rng_state,
)
from recipes.common.data import (
    fill_warmup_log_prob,
    load_replay_buffer_state,
    make_collector,
    make_replay_buffer,
    next_trajectory_id,
    offset_trajectory_ids,
    replay_buffer_state,
)
from recipes.common.envs import make_environment
from recipes.common.episodes import EpisodeRecorder
from recipes.common.evaluation import evaluate, evaluate_with_values
from recipes.common.loggers import make_logger
from recipes.common.networks import make_observation_norm
from recipes.common.options import require_bool, require_count, require_polyak_rate
from recipes.common.provenance import write_provenance


@dataclass
class OptimizerGroup:
    """One optimiser, its parameters and the loss terms it descends.

    Gradients come from one backward pass through the sum of every group's terms; each
    group then clips its own gradient norm and steps, in list order (critic first,
    SPEC §4).
    """

    name: str
    loss_keys: tuple[str, ...]
    params: list[torch.Tensor]
    optimizer: torch.optim.Optimizer


@dataclass
class Agent:
    """What a recipe hands the harness: networks, loss, optimisers, target updater."""

    actor: ProbabilisticActor
    loss_module: nn.Module
    target_updater: object
    groups: list[OptimizerGroup]
    eval_policy: nn.Module | None = None
    # rollout -> V(s_t): enables the eval/value_error diagnostic (V against MC returns)
    value_fn: Callable[[TensorDictBase], torch.Tensor] | None = None
    # batch -> the critic's loss alone (writing the batch's priority): enables
    # optim.critic_updates > 1, critic-only steps between the joint ones
    critic_loss_fn: Callable[[TensorDictBase], torch.Tensor] | None = None
    # a finished training episode of the policy ([T]: observations normalised as the
    # networks see them, rewards, step counts) -> metrics to log: e.g. adapting the
    # critics' pessimism to their error against its returns
    episode_hook: Callable[[TensorDictBase], dict] | None = None


def _check_counts(cfg: DictConfig) -> None:
    c, ar = cfg.collector, cfg.env.action_repeat
    for key in ("total_frames", "frames_per_batch", "init_random_frames"):
        if c[key] % ar:
            raise ValueError(
                f"collector.{key}={c[key]} is not a multiple of env.action_repeat={ar}; "
                "counters are in frames and a policy step is action_repeat frames."
            )
    if c.init_random_frames % c.frames_per_batch:
        raise ValueError(
            f"collector.init_random_frames={c.init_random_frames} must be a multiple of "
            f"collector.frames_per_batch={c.frames_per_batch}: the collector decides "
            "random vs policy actions per batch."
        )


def _updates_per_batch(cfg: DictConfig) -> int:
    """Gradient steps per collector batch: ``optim.utd_ratio`` x its policy steps."""
    steps = cfg.collector.frames_per_batch // cfg.env.action_repeat
    updates = cfg.optim.utd_ratio * steps
    whole = round(updates)
    # A fraction would be dropped without a word (and 0 means no learning at all).
    if whole < 1 or abs(updates - whole) > 1e-6:
        raise ValueError(
            f"optim.utd_ratio={cfg.optim.utd_ratio} gives {updates:g} gradient steps per "
            f"collector batch of {steps} policy steps (collector.frames_per_batch="
            f"{cfg.collector.frames_per_batch} / env.action_repeat={cfg.env.action_repeat}); "
            f"it must be a whole number >= 1: use a multiple of 1/{steps}."
        )
    return whole


def _run_dir(cfg: DictConfig, algorithm: str) -> Path:
    if cfg.logger.run_dir:
        return Path(cfg.logger.run_dir)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = f"{algorithm}_{cfg.env.name}_s{cfg.seed}_{stamp}"
    return Path(cfg.logger.log_dir) / name


def _append_eval_row(path: Path, row: dict) -> None:
    new = not path.exists()
    with open(path, "a", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=list(row))
        if new:
            writer.writeheader()
        writer.writerow(row)


def _clip_and_step(group: OptimizerGroup, max_grad_norm: float) -> torch.Tensor:
    """Clip the group's gradient norm, step its optimiser; the norm before clipping."""
    norm = nn.utils.clip_grad_norm_(group.params, max_grad_norm)
    group.optimizer.step()
    return norm


def _make_update(agent: Agent, max_grad_norm: float, replay_buffer, prioritized: bool):
    loss_module, groups = agent.loss_module, agent.groups

    def update(batch: TensorDictBase) -> TensorDictBase:
        out = loss_module(batch)
        for group in groups:
            group.optimizer.zero_grad(set_to_none=True)
        # One backward through the summed terms: the losses keep their terms apart
        # (each loss_* reaches only its own parameters; tested with the losses), and one
        # pass costs half of one pass per group over a shared graph.
        sum(out[k] for group in groups for k in group.loss_keys).backward()
        metrics = {}
        for group in groups:  # in list order: the critic steps first (SPEC §4)
            metrics[f"grad_norm_{group.name}"] = _clip_and_step(group, max_grad_norm)
        agent.target_updater.step()
        if prioritized:
            replay_buffer.update_tensordict_priority(batch)
        scalars = {
            k: v.detach().float().mean()
            for k, v in out.items()
            if isinstance(v, torch.Tensor) and v.is_floating_point()
        }
        scalars.update(metrics)
        return TensorDict(scalars, [])

    return update


def _make_critic_update(
    agent: Agent, max_grad_norm: float, replay_buffer, prioritized: bool
):
    """A critic-only step: the critic group descends ``agent.critic_loss_fn`` and the
    critics' targets follow (``target_updater.step_critic``); actor and old policy stay.
    """
    (critic,) = [group for group in agent.groups if group.name == "critic"]

    def critic_update(batch: TensorDictBase) -> TensorDictBase:
        loss = agent.critic_loss_fn(batch)
        critic.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        norm = _clip_and_step(critic, max_grad_norm)
        agent.target_updater.step_critic()
        if prioritized:
            replay_buffer.update_tensordict_priority(batch)
        return TensorDict({"loss_critic": loss.detach(), "grad_norm_critic": norm}, [])

    return critic_update


def _check_critic_updates(cfg: DictConfig, agent: Agent | None = None) -> int:
    """``optim.critic_updates``: critic steps per actor step (1: only the joint step).
    Checked before anything is built, and against the recipe once its agent exists."""
    n = require_count(
        "optim.critic_updates",
        cfg.optim.get("critic_updates", 1),
        1,
        "the critic's gradient steps per actor step (1 = one joint step, as in the paper)",
    )
    if n > 1 and agent is not None and agent.critic_loss_fn is None:
        raise ValueError(
            f"optim.critic_updates={n}: recipe {cfg.algorithm!r} has no critic-only "
            "loss (Agent.critic_loss_fn); set optim.critic_updates=1."
        )
    return n


@dataclass
class Counters:
    """Where a run stands; checkpointed, so a resumed run continues the same counts."""

    frames: int = 0  # simulator steps collected
    updates: int = 0  # gradient steps taken
    next_eval: int = 0  # frame count of the next evaluation
    next_ckpt: int = 0  # frame count of the next checkpoint
    random_return: float | None = None  # the random policy's return, measured once


def _resolve_run_dir(
    cfg: DictConfig, algorithm: str, resume_state: dict | None
) -> Path:
    """A new run directory, or on resume the one holding ``checkpoints/`` (even if moved)."""
    if not resume_state:
        return _run_dir(cfg, algorithm)
    ckpt_dir = Path(cfg.resume).resolve().parent
    if ckpt_dir.name == "checkpoints":
        return ckpt_dir.parent
    return Path(resume_state["run_dir"])


def restore_checkpoint(
    agent: Agent, replay_buffer, state: dict, path, obs_norm=None
) -> Counters:
    """Load a checkpoint's modules, optimisers, buffer and RNG; return its counters."""
    load_module_state("loss module", agent.loss_module, state["loss"], path)
    saved_norm = state.get("observation_norm")
    if (obs_norm is None) != (saved_norm is None):
        # the networks were trained on normalised inputs, or on raw ones: never mix
        saved = "true" if saved_norm is not None else "false"
        raise CheckpointError(
            f"{path} was trained with network.observation_norm={saved}, this run has "
            f"network.observation_norm={'true' if obs_norm is not None else 'false'}; "
            f"resume with network.observation_norm={saved}."
        )
    if obs_norm is not None:
        load_module_state("observation norm", obs_norm, saved_norm, path)
    for group in agent.groups:
        load_module_state(
            f"{group.name} optimizer",
            group.optimizer,
            state["optimizers"][group.name],
            path,
        )
    if state.get("target_updater") is not None:
        agent.target_updater.load_state_dict(state["target_updater"])
    if state.get("replay_buffer") is not None:
        load_replay_buffer_state(replay_buffer, state["replay_buffer"])
    set_rng_state(state["rng"])
    c = state["counters"]
    return Counters(
        c["frames"], c["updates"], c["next_eval"], c["next_ckpt"], c["random_return"]
    )


def _checkpoint_state(
    cfg: DictConfig,
    run_dir: Path,
    agent: Agent,
    replay_buffer,
    counters: Counters,
    logger,
    obs_norm=None,
) -> dict:
    """Everything a resume needs (see :func:`restore_checkpoint`)."""
    return {
        "version": CHECKPOINT_VERSION,
        "algorithm": cfg.algorithm,
        "run_dir": str(run_dir),
        "config": OmegaConf.to_container(cfg, resolve=True),
        "loss": agent.loss_module.state_dict(),
        "actor": agent.actor.state_dict(),
        "observation_norm": None if obs_norm is None else obs_norm.state_dict(),
        "optimizers": {g.name: g.optimizer.state_dict() for g in agent.groups},
        "target_updater": agent.target_updater.state_dict(),
        "replay_buffer": (
            replay_buffer_state(replay_buffer) if cfg.checkpoint.replay_buffer else None
        ),
        "counters": {
            "frames": counters.frames,
            "updates": counters.updates,
            "next_eval": counters.next_eval,
            "next_ckpt": counters.next_ckpt,
            "random_return": counters.random_return,
        },
        "logger_step": counters.frames,
        "wandb_id": getattr(getattr(logger, "experiment", None), "id", None),
        "rng": rng_state(),
    }


def normalize_transitions(
    sample: TensorDictBase, obs_norm: RunningObservationNorm
) -> TensorDictBase:
    """Normalise a sampled batch's ``observation`` and ``("next", "observation")``."""
    for key in ("observation", ("next", "observation")):
        sample.set(key, obs_norm(sample.get(key)))
    return sample


def _normalized_value_fn(value_fn, normalizing: NormalizedObservation):
    return lambda rollout: value_fn(normalizing.normalize(rollout))


def _episode_metrics(batch: TensorDictBase, action_repeat: int) -> dict:
    """Return and length (in frames) of the training episodes that ended in ``batch``."""
    done = batch["next", "done"].squeeze(-1)
    if not done.any():
        return {}
    return {
        "train/episode_return": batch["next", "episode_reward"][done].mean(),
        "train/episode_length": batch["next", "step_count"][done].float().mean()
        * action_repeat,
    }


def _behaviour_entropy(batch: TensorDictBase) -> dict:
    """``-mean(action_log_prob)`` of the policy's collected actions: a Monte-Carlo estimate
    of its entropy in the action space (after the tanh squash), the measure TorchRL's
    ``SACLoss`` logs as ``entropy`` — so the two recipes' exploration noise compare
    directly, which the loss's pre-squash Gaussian entropy does not."""
    if "action_log_prob" not in batch.keys():
        return {}
    return {"train/behaviour_entropy": -batch["action_log_prob"].float().mean()}


@contextlib.contextmanager
def _subnormals_flushed(enabled: bool):
    """Flush subnormal floats to zero on the CPU (``torch.set_flush_denormal``) while inside.

    Subnormal activations and gradients make CPU matmuls several times slower, and they
    build up as training goes on: resumed from its 100k-frame checkpoint, preset=fast's
    humanoid-stand update went from 12.6 to 19-24 s per 1000 frames within 5k frames, and
    stayed at 12-14 s with flushing (docs/recipes.md). Flushing changes only values below
    1.2e-38 (float32). The flag is process-wide, so it is cleared again on the way out.
    """
    flushed = enabled and torch.set_flush_denormal(True)
    try:
        yield
    finally:
        if flushed:
            torch.set_flush_denormal(False)


def train(
    cfg: DictConfig,
    make_agent: Callable[[DictConfig, int, object], Agent],
    config_file: str | Path | None = None,
) -> dict:
    """Train, evaluate and checkpoint; returns the run summary (also ``summary.json``).

    Args:
        cfg: the recipe config (see ``recipes/*/config.yaml``).
        make_agent: ``(cfg, obs_dim, action_spec) -> Agent``, the recipe's only part.
        config_file: the recipe's ``config.yaml``. A resume compares the options its
            checkpoint predates with their defaults there (:func:`check_resume_config`).
    """
    flush = require_bool(
        "flush_denormal",
        cfg.flush_denormal,
        "true (flush subnormal floats to zero on the CPU) or false",
    )
    with _subnormals_flushed(flush):
        return _train(cfg, make_agent, config_file)


def _train(
    cfg: DictConfig,
    make_agent: Callable[[DictConfig, int, object], Agent],
    config_file: str | Path | None,
) -> dict:
    _check_counts(cfg)
    updates_per_batch = _updates_per_batch(cfg)  # checked before anything is built
    _check_critic_updates(cfg)
    require_polyak_rate(
        "optim.tau", cfg.optim.tau, "each target critic moves toward its critic"
    )
    algorithm = cfg.algorithm
    resume_state = (
        load_checkpoint(cfg.resume, algorithm=algorithm) if cfg.resume else None
    )
    if resume_state:
        defaults = (
            OmegaConf.to_container(OmegaConf.load(config_file)) if config_file else None
        )
        check_resume_config(resume_state.get("config"), cfg, cfg.resume, defaults)
    device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)

    run_dir = _resolve_run_dir(cfg, algorithm, resume_state)
    run_dir.mkdir(parents=True, exist_ok=True)
    # A resumed run keeps the first part's records and adds its own beside them.
    suffix = "_resume" if resume_state else ""
    OmegaConf.save(cfg, run_dir / f"config{suffix}.yaml")
    write_provenance(run_dir / f"versions{suffix}.yaml")

    ar = cfg.env.action_repeat
    eval_env = make_environment(cfg.env)
    eval_env.set_seed(cfg.seed + 10_000)  # distinct from every training worker's seed
    # The random-policy baseline comes first, so that it does not depend on how much
    # randomness the recipe's network initialisation draws: same value for every recipe.
    random_returns = None
    if not resume_state:
        random_returns = evaluate(
            eval_env,
            None,
            episodes=cfg.eval.episodes,
            max_steps=cfg.eval.max_episode_steps,
        )
    obs_dim = eval_env.observation_spec["observation"].shape[-1]
    action_spec = eval_env.action_spec_unbatched
    agent = make_agent(cfg, obs_dim, action_spec)
    critic_updates = _check_critic_updates(cfg, agent)
    agent.loss_module.to(device)
    obs_norm = make_observation_norm(cfg.network, obs_dim, device)
    eval_policy = agent.eval_policy or agent.actor
    policy = agent.actor
    value_fn = agent.value_fn
    if obs_norm is not None:
        policy = NormalizedObservation(agent.actor, obs_norm)
        eval_policy = NormalizedObservation(eval_policy, obs_norm)
        if value_fn is not None:
            value_fn = _normalized_value_fn(agent.value_fn, policy)
    log_density = uniform_log_prob(action_spec)
    prioritized = cfg.replay_buffer.prioritized
    replay_buffer = make_replay_buffer(
        cfg.replay_buffer, batch_size=cfg.optim.batch_size, device=device
    )

    # Counters (frames = simulator steps; steps = policy steps = transitions).
    counters = Counters(
        next_eval=cfg.eval.every_frames, next_ckpt=cfg.checkpoint.every_frames
    )
    wandb_id = None
    if resume_state:
        counters = restore_checkpoint(
            agent, replay_buffer, resume_state, cfg.resume, obs_norm
        )
        wandb_id = resume_state.get("wandb_id")
    frames, updates = counters.frames, counters.updates
    next_eval, next_ckpt = counters.next_eval, counters.next_ckpt
    traj_offset = next_trajectory_id(replay_buffer)
    random_return = counters.random_return
    logger = make_logger(cfg, run_dir, wandb_id=wandb_id)

    def log(metrics: dict) -> None:
        if logger is not None:
            for name, value in metrics.items():
                logger.log_scalar(name, float(value), step=frames)

    eval_csv = run_dir / "eval.csv"
    max_eval_steps = cfg.eval.max_episode_steps

    def run_eval() -> float:
        value_error = {}
        with timeit("eval"):
            kwargs = {"episodes": cfg.eval.episodes, "max_steps": max_eval_steps}
            if value_fn is None:
                returns = evaluate(eval_env, eval_policy, **kwargs)
            else:
                returns, error = evaluate_with_values(
                    eval_env,
                    eval_policy,
                    value_fn,
                    gamma=cfg.loss.gamma,
                    **kwargs,
                )
                value_error = {"eval/value_error": error}
        mean, std = float(np.mean(returns)), float(np.std(returns))
        _append_eval_row(
            eval_csv,
            {
                "frames": frames,
                "policy_steps": frames // ar,
                "updates": updates,
                "return_mean": mean,
                "return_std": std,
                "episodes": len(returns),
            },
        )
        log({"eval/return": mean, "eval/return_std": std, **value_error})
        return mean

    if random_returns is not None:
        random_return = float(np.mean(random_returns))
        log({"eval/random_policy_return": random_return})
        n = len(random_returns)
        print(f"Random-policy return: {random_return:.1f} over {n} episodes.")

    def checkpoint() -> None:
        with timeit("checkpoint"):
            counters = Counters(frames, updates, next_eval, next_ckpt, random_return)
            state = _checkpoint_state(
                cfg, run_dir, agent, replay_buffer, counters, logger, obs_norm
            )
            save_checkpoint(last_checkpoint_path(run_dir), state)

    total_frames = cfg.collector.total_frames
    random_frames_left = max(0, cfg.collector.init_random_frames - frames)
    collector = make_collector(
        cfg,
        policy,
        total_steps=(total_frames - frames) // ar,
        random_steps=random_frames_left // ar,
    )
    # Seeded per run and, after a resume, per restart: never replay the same episodes.
    # The collector reset its envs when it was built: reset again so the first episode
    # starts from the seeded state too.
    collector.set_seed(cfg.seed + frames)
    collector.reset()
    update = _make_update(agent, cfg.optim.max_grad_norm, replay_buffer, prioritized)
    critic_update = None
    if critic_updates > 1:
        critic_update = _make_critic_update(
            agent, cfg.optim.max_grad_norm, replay_buffer, prioritized
        )
    if cfg.compile.enabled:
        update = torch.compile(update, mode=cfg.compile.mode)
        if critic_update is not None:
            critic_update = torch.compile(critic_update, mode=cfg.compile.mode)

    def sample_batch() -> TensorDictBase:
        with timeit("sample"):
            sample = replay_buffer.sample().to(device)
            if obs_norm is not None:
                sample = normalize_transitions(sample, obs_norm)
        return sample

    learning_starts = max(cfg.collector.init_random_frames, cfg.optim.batch_size * ar)
    if resume_state and len(replay_buffer) == 0:
        # Saved with checkpoint.replay_buffer=false: updating at once would fit the first
        # few hundred fresh transitions hundreds of times over. Refill a warm-up's worth.
        print(
            f"Resumed without a replay buffer (saved with checkpoint.replay_buffer=false): "
            f"collecting {learning_starts} frames with the current policy before the next "
            f"update. Save with checkpoint.replay_buffer=true for an exact resume."
        )
        learning_starts += frames

    pbar = tqdm.tqdm(
        total=total_frames,
        initial=frames,
        unit="frame",
        mininterval=cfg.logger.pbar_interval,
    )
    episodes = EpisodeRecorder() if agent.episode_hook is not None else None
    start, start_frames, last_eval = time.perf_counter(), frames, float("nan")
    timeit.reset()
    batches = iter(collector)
    while True:
        # --- collect -------------------------------------------------------------
        with timeit("collect"):
            batch = next(batches, None)
        if batch is None:  # the collector stops at collector.total_frames
            break
        batch = batch.reshape(-1)
        if frames < cfg.collector.init_random_frames:
            fill_warmup_log_prob(batch, log_density)
        batch_frames = batch.numel() * ar
        frames += batch_frames
        pbar.update(batch_frames)

        # --- extend --------------------------------------------------------------
        with timeit("extend"):
            # after a resume the new collector counts trajectories from 0 again
            batch = offset_trajectory_ids(batch, traj_offset)
            replay_buffer.extend(batch)  # raw observations: normalised when read
            if obs_norm is not None:
                obs_norm.update(batch["observation"])

        # --- update --------------------------------------------------------------
        metrics = {}
        if frames >= learning_starts:
            losses, critic_losses = [], []
            for _ in range(updates_per_batch):
                # optim.critic_updates - 1 critic-only steps, each on its own batch,
                # then the joint step (which steps the critic once more)
                for _ in range(critic_updates - 1):
                    critic_sample = sample_batch()
                    with timeit("critic_update"):
                        critic_losses.append(critic_update(critic_sample))
                sample = sample_batch()
                with timeit("update"):
                    losses.append(update(sample))
            updates += updates_per_batch
            metrics.update(
                {f"train/{k}": v for k, v in torch.stack(losses).mean().items()}
            )
            if critic_losses:
                metrics["train/loss_critic_only_steps"] = torch.stack(
                    critic_losses
                ).mean()["loss_critic"]
        collector.update_policy_weights_()

        # --- episode hook --------------------------------------------------------
        # only the policy's episodes: a batch of warm-up frames is random actions
        policy_batch = frames - batch_frames >= cfg.collector.init_random_frames
        if episodes is not None and policy_batch:
            with timeit("episode_hook"):
                # with several environments, episodes that end in the same batch
                # each run the hook; the last one's metrics are the ones logged
                for episode in episodes.add(batch):
                    if obs_norm is not None:
                        episode = policy.normalize(episode)
                    metrics.update(agent.episode_hook(episode))

        # --- log -----------------------------------------------------------------
        metrics.update(_episode_metrics(batch, ar))
        if policy_batch:  # warm-up frames carry the uniform density, not the policy's
            metrics.update(_behaviour_entropy(batch))
        elapsed = time.perf_counter() - start
        metrics.update(
            {
                "train/frames": frames,
                "train/policy_steps": frames // ar,
                "train/updates": updates,
                "time/frames_per_s": (frames - start_frames) / max(elapsed, 1e-9),
                **{f"time/{k}": v for k, v in timeit.todict(percall=False).items()},
            }
        )
        log(metrics)

        # --- evaluate, checkpoint ------------------------------------------------
        if frames >= next_eval or frames >= total_frames:
            last_eval = run_eval()
            while next_eval <= frames:
                next_eval += cfg.eval.every_frames
        pbar.set_postfix(
            fps=f"{metrics['time/frames_per_s']:.0f}",
            eval=f"{last_eval:.1f}",
            refresh=False,
        )
        if frames >= next_ckpt or frames >= total_frames:
            while next_ckpt <= frames:
                next_ckpt += cfg.checkpoint.every_frames
            checkpoint()
    pbar.close()
    collector.shutdown()
    eval_env.close()

    summary = {
        "algorithm": algorithm,
        "env": f"{cfg.env.library}/{cfg.env.name}",
        "seed": cfg.seed,
        "frames": frames,
        "policy_steps": frames // ar,
        "updates": updates,
        "final_eval_return": last_eval,
        "random_policy_return": random_return,
        "wall_time_s": time.perf_counter() - start,
        "run_dir": str(run_dir),
    }
    (run_dir / "summary.json").write_text(json.dumps(summary, indent=2))
    if logger is not None and isinstance(logger, WandbLogger):
        logger.experiment.finish()
    print(
        f"Final evaluation return {last_eval:.1f} (random policy {random_return:.1f}) after "
        f"{frames} frames / {frames // ar} policy steps / {updates} updates in "
        f"{summary['wall_time_s']:.0f} s. Logs, eval.csv, checkpoints: {run_dir}"
    )
    return summary
