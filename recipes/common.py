"""The training harness both recipes share.

``recipes/vlearn/train.py`` and ``recipes/sac/train.py`` differ only in the loss module and
its optimisers; everything else lives here once: environments (dm_control, Gymnasium
MuJoCo, MyoSuite), the actor and critic networks, TorchRL's ``Collector``, the replay
buffer, logging through ``torchrl.record.loggers``, deterministic evaluation, atomic
checkpoints with ``resume=<path>``, and the training loop itself, which reads

    collect -> extend -> update -> log -> evaluate -> checkpoint

with each block timed under ``timeit``.

Units: every data counter in the config (``total_frames``, ``frames_per_batch``,
``init_random_frames``, ``eval.every_frames``, ``checkpoint.every_frames``) counts *frames*,
i.e. simulator steps (SPEC §7). A policy step is ``env.action_repeat`` frames; one replay
transition is one policy step, and ``optim.utd_ratio`` is gradient steps per policy step.
"""

from __future__ import annotations

import contextlib
import csv
import ctypes.util
import json
import os
import random
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable

# dm_control picks an OpenGL backend on import and warns through glfw when there is no
# display. We never render, so headless machines get EGL when it exists, else no renderer.
if "MUJOCO_GL" not in os.environ and not os.environ.get("DISPLAY"):
    os.environ["MUJOCO_GL"] = "egl" if ctypes.util.find_library("EGL") else "disable"

import numpy as np
import torch
import tqdm
from omegaconf import DictConfig, OmegaConf
from tensordict import TensorDict, TensorDictBase
from tensordict.nn import (
    AddStateIndependentNormalScale,
    InteractionType,
    NormalParamExtractor,
    TensorDictModule,
)
from torch import nn
from torchrl._utils import timeit
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import (
    LazyTensorStorage,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
)
from torchrl.envs import (
    CatTensors,
    Compose,
    DoubleToFloat,
    EnvCreator,
    FrameSkipTransform,
    ParallelEnv,
    RewardSum,
    SerialEnv,
    StepCounter,
    TransformedEnv,
)
from torchrl.envs.utils import ExplorationType, set_exploration_type
from torchrl.modules import (
    IndependentNormal,
    ProbabilisticActor,
    TanhNormal,
    ValueOperator,
)
from torchrl.record.loggers import CSVLogger, Logger, TensorboardLogger, WandbLogger
from torchrl.weight_update import SharedMemWeightSyncScheme
from torchrl_vlearn.data import uniform_log_prob
from torchrl_vlearn.modules import (
    NormalizedObservation,
    ResidualBlock,
    RunningObservationNorm,
)

__all__ = [
    "Agent",
    "CheckpointError",
    "OptimizerGroup",
    "evaluate",
    "fill_warmup_log_prob",
    "load_checkpoint",
    "make_actor",
    "make_collector",
    "make_critic",
    "make_environment",
    "make_logger",
    "make_replay_buffer",
    "replay_buffer_state",
    "load_replay_buffer_state",
    "save_checkpoint",
    "train",
]

CHECKPOINT_VERSION = 1
ENV_LIBRARIES = ("dm_control", "gymnasium", "myosuite")
_ACTIVATIONS = {"relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "silu": nn.SiLU}
_DISTRIBUTIONS = ("tanh_normal", "normal")
_ARCHITECTURES = ("mlp", "residual")
_LOGGERS = ("csv", "wandb", "tensorboard", "none")


# ====================================================================================
# Environments
# ====================================================================================


def _dm_control_env(name: str, device: str) -> TransformedEnv:
    from dm_control import suite
    from torchrl.envs import DMControlEnv

    domain, _, task = name.partition("-")
    valid = sorted(f"{d}-{t}" for d, t in suite.ALL_TASKS)
    if f"{domain}-{task}" not in valid:
        raise ValueError(
            f"env.name={name!r} is not a dm_control task; write it as 'domain-task', "
            f"one of: {', '.join(valid)}."
        )
    env = DMControlEnv(domain, task, device=device)
    # dm_control observations are a dict of float64 arrays: one float32 vector (SPEC §6).
    obs_keys = list(env.observation_spec.keys())
    return TransformedEnv(env, CatTensors(in_keys=obs_keys, out_key="observation"))


def _gym_env(name: str, device: str, prefix: str) -> TransformedEnv:
    import gymnasium
    from torchrl.envs import GymEnv
    from torchrl.envs.libs.gym import set_gym_backend

    valid = sorted(
        k
        for k, spec in gymnasium.registry.items()
        if prefix in str(spec.entry_point).lower()
    )
    if name not in valid:
        raise ValueError(
            f"env.name={name!r} is not a registered {prefix} environment; one of: "
            f"{', '.join(valid)}."
        )
    with set_gym_backend("gymnasium"):
        return TransformedEnv(GymEnv(name, device=device))


def _myosuite_env(name: str, device: str) -> TransformedEnv:
    try:
        import myosuite  # noqa: F401  (importing registers the myo* gymnasium ids)
    except ImportError as err:
        raise ImportError(
            "env.library=myosuite needs MyoSuite: pip install -e '.[myosuite]' (it pins "
            "gymnasium<1.3, so use a separate environment if yours is newer)."
        ) from err
    return _gym_env(name, device, prefix="myosuite")


def _make_base_env(env_cfg: DictConfig, device: str) -> TransformedEnv:
    if env_cfg.library == "dm_control":
        return _dm_control_env(env_cfg.name, device)
    if env_cfg.library == "gymnasium":
        return _gym_env(env_cfg.name, device, prefix="mujoco")
    if env_cfg.library == "myosuite":
        return _myosuite_env(env_cfg.name, device)
    raise ValueError(
        f"env.library={env_cfg.library!r}; choose one of {list(ENV_LIBRARIES)}."
    )


def _make_single_env(env_cfg: DictConfig, device: str = "cpu") -> TransformedEnv:
    env = _make_base_env(env_cfg, device)
    # FrameSkip sums the reward over the repeated frames; StepCounter then counts policy
    # steps. Time limits arrive as `truncated` (never `terminated`).
    if env_cfg.action_repeat > 1:
        env.append_transform(FrameSkipTransform(env_cfg.action_repeat))
    env.append_transform(
        Compose(
            DoubleToFloat(),
            StepCounter(max_steps=env_cfg.get("max_episode_steps")),
            RewardSum(),
        )
    )
    return env


def make_environment(
    env_cfg: DictConfig,
    *,
    num_envs: int = 1,
    parallel: bool = False,
    device: str = "cpu",
):
    """Build a (batched) environment from the ``env`` config group.

    Args:
        env_cfg: ``library`` (one of ``ENV_LIBRARIES``), ``name`` (``"domain-task"`` for
            dm_control, a registered id otherwise), ``action_repeat`` and optional
            ``max_episode_steps`` (policy steps).

    Keyword Args:
        num_envs: environments stepped as one batch. Defaults to ``1`` (no batch dim).
        parallel: one process per environment (``ParallelEnv``) instead of ``SerialEnv``.
            Defaults to ``False``.
        device: environment device. Defaults to ``"cpu"``.

    Raises:
        ValueError: unknown library or environment name; the message lists valid names.
    """
    if num_envs == 1:
        return _make_single_env(env_cfg, device)
    # Validate the name here, in this process, so the error does not come from a worker.
    _make_base_env(env_cfg, device).close()
    creator = EnvCreator(lambda: _make_single_env(env_cfg, device))
    batched = ParallelEnv if parallel else SerialEnv
    return batched(num_envs, creator)


def fill_warmup_log_prob(
    batch: TensorDictBase, log_density: float, key: str = "action_log_prob"
) -> TensorDictBase:
    """Overwrite the behaviour log-prob of random warm-up transitions, in place.

    A collector's ``init_random_frames`` leaves policy outputs zero-filled (SPEC §6), but
    the IS weights need the true behaviour density: uniform on the action box, measured
    in the action space the actor's ``log_prob`` uses (the squashed space of
    ``TanhNormal``).
    """
    batch.set(key, torch.full_like(batch.get(key), log_density))
    return batch


# ====================================================================================
# Networks
# ====================================================================================


def require_bool(name: str, value, meaning: str) -> bool:
    """``value`` of the boolean option ``name``, or an error naming it and ``meaning``
    (what true and false do): hydra reads ``1`` or ``maybe`` as an int or a string."""
    if not isinstance(value, bool):
        raise ValueError(f"{name}={value!r}: expected {meaning}.")
    return value


def _mlp(in_features: int, out_features: int, net_cfg: DictConfig) -> nn.Sequential:
    if net_cfg.activation not in _ACTIVATIONS:
        raise ValueError(
            f"network.activation={net_cfg.activation!r}; choose one of "
            f"{sorted(_ACTIVATIONS)}."
        )
    architecture = net_cfg.get("architecture", "mlp")
    if architecture == "residual":
        return _residual_net(in_features, out_features, net_cfg)
    if architecture != "mlp":
        raise ValueError(
            f"network.architecture={architecture!r}; choose one of {list(_ARCHITECTURES)}."
        )
    layers: list[nn.Module] = []
    width = in_features
    for hidden in net_cfg.hidden_sizes:
        layers.append(nn.Linear(width, hidden))
        if net_cfg.layer_norm:
            layers.append(nn.LayerNorm(hidden))
        layers.append(_ACTIVATIONS[net_cfg.activation]())
        width = hidden
    layers.append(nn.Linear(width, out_features))
    return nn.Sequential(*layers)


def _residual_net(
    in_features: int, out_features: int, net_cfg: DictConfig
) -> nn.Sequential:
    """SimBa-style: linear embedding, one pre-LN residual block per ``hidden_sizes``
    entry, a final LayerNorm, a linear head. The residual path keeps the embedding's
    scale, and the LayerNorms keep the features bounded as inputs drift."""
    widths = set(net_cfg.hidden_sizes)
    if len(widths) != 1:
        raise ValueError(
            f"network.architecture=residual needs equal widths (one residual block per "
            f"entry), got {list(net_cfg.hidden_sizes)} in network.hidden_sizes (or, for "
            "the critics, network.critic_hidden_sizes where set); write e.g. "
            "[256, 256] for two blocks of width 256."
        )
    (width,) = widths
    activation = _ACTIVATIONS[net_cfg.activation]
    expansion = net_cfg.get("residual_expansion", 4)
    return nn.Sequential(
        nn.Linear(in_features, width),
        *(ResidualBlock(width, expansion, activation) for _ in net_cfg.hidden_sizes),
        nn.LayerNorm(width),
        nn.Linear(width, out_features),
    )


def make_actor(net_cfg: DictConfig, obs_dim: int, action_spec) -> ProbabilisticActor:
    """Gaussian policy ``observation -> (loc, scale) -> action``, with ``action_log_prob``.

    ``network.distribution`` is ``"tanh_normal"`` (squashed into the action box, TorchRL's
    SAC default) or ``"normal"`` (unbounded; the simulator clamps the control). The std is
    an output of the network, or with ``network.state_dependent_std=false`` one learned
    parameter per action dimension; both start at ``network.default_policy_scale``.
    """
    if net_cfg.distribution not in _DISTRIBUTIONS:
        raise ValueError(
            f"network.distribution={net_cfg.distribution!r}; choose one of "
            f"{list(_DISTRIBUTIONS)}."
        )
    act_dim = action_spec.shape[-1]
    scale = {
        "scale_mapping": f"biased_softplus_{net_cfg.default_policy_scale}",
        "scale_lb": net_cfg.scale_lb,
    }
    state_dependent = require_bool(
        "network.state_dependent_std",
        net_cfg.get("state_dependent_std", True),
        "true (the actor outputs the std) or false (one learned std per action "
        "dimension)",
    )
    if state_dependent:
        out_dim, to_loc_scale = 2 * act_dim, NormalParamExtractor(**scale)
    else:  # the network outputs the mean; one learned std per dimension (PPO's choice)
        out_dim, to_loc_scale = act_dim, AddStateIndependentNormalScale(
            act_dim, **scale
        )
    net = nn.Sequential(_mlp(obs_dim, out_dim, net_cfg), to_loc_scale)
    if net_cfg.distribution == "tanh_normal":
        dist_class = TanhNormal
        dist_kwargs = {
            "low": action_spec.space.low,
            "high": action_spec.space.high,
            "tanh_loc": False,
        }
    else:
        dist_class, dist_kwargs = IndependentNormal, {}
    return ProbabilisticActor(
        TensorDictModule(net, in_keys=["observation"], out_keys=["loc", "scale"]),
        in_keys=["loc", "scale"],
        spec=action_spec,
        distribution_class=dist_class,
        distribution_kwargs=dist_kwargs,
        return_log_prob=True,
        default_interaction_type=InteractionType.RANDOM,
    )


class _ConcatInputs(nn.Module):
    """Concatenate the inputs along the last dim, then apply ``net``: ``Q(s, a)``."""

    def __init__(self, net: nn.Module) -> None:
        super().__init__()
        self.net = net

    def forward(self, *inputs: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat(inputs, dim=-1))


def _critic_network_config(net_cfg: DictConfig) -> DictConfig:
    """``net_cfg`` with ``hidden_sizes`` replaced by ``critic_hidden_sizes`` where set."""
    critic_sizes = net_cfg.get("critic_hidden_sizes")
    if critic_sizes is None:
        return net_cfg
    if not OmegaConf.is_list(critic_sizes) and not isinstance(critic_sizes, (list, tuple)):
        raise ValueError(
            f"network.critic_hidden_sizes={critic_sizes!r}: expected a list of widths "
            "such as [256,256], or null for the actor's network.hidden_sizes."
        )
    if len(critic_sizes) == 0:
        raise ValueError(
            "network.critic_hidden_sizes=[]: expected at least one width, or null for "
            "the actor's network.hidden_sizes."
        )
    return OmegaConf.merge(net_cfg, {"hidden_sizes": list(critic_sizes)})


def make_critic(
    net_cfg: DictConfig, obs_dim: int, action_dim: int | None = None
) -> ValueOperator:
    """State-value ``V(s)`` (``action_dim=None``, writes ``state_value``) or ``Q(s, a)``.

    ``Q`` reads ``observation`` and ``action`` and writes ``state_action_value``. The
    widths are ``network.critic_hidden_sizes`` where set, else the actor's
    ``network.hidden_sizes`` (SimBa and BRO scale the critic, not the actor).
    """
    net_cfg = _critic_network_config(net_cfg)
    if action_dim is None:
        return ValueOperator(_mlp(obs_dim, 1, net_cfg), in_keys=["observation"])
    net = _ConcatInputs(_mlp(obs_dim + action_dim, 1, net_cfg))
    return ValueOperator(net, in_keys=["observation", "action"])


# ====================================================================================
# Collector, replay buffer, logger
# ====================================================================================


def make_collector(cfg: DictConfig, policy, *, total_steps: int, random_steps: int):
    """TorchRL ``Collector`` (or ``MultiSyncCollector``) over ``cfg.env``; counts in policy steps.

    ``collector.num_workers > 1`` runs that many processes, each with
    ``collector.num_envs`` environments, and splits the warm-up between them (each
    worker counts its own random frames).
    """
    c = cfg.collector
    steps_per_batch = c.frames_per_batch // cfg.env.action_repeat
    kwargs = dict(
        frames_per_batch=steps_per_batch,
        total_frames=total_steps,
        device=cfg.collector.device or None,
    )

    def env_fn():
        return make_environment(cfg.env, num_envs=c.num_envs, parallel=c.parallel_envs)

    if c.num_workers > 1:
        collector = MultiSyncCollector(
            [env_fn] * c.num_workers,
            policy,
            init_random_frames=random_steps // c.num_workers,
            # Workers act with a private copy, refreshed by update_policy_weights_()
            # after each round of updates, never with half-written weights.
            weight_sync_schemes={"policy": SharedMemWeightSyncScheme(atomic=True)},
            **kwargs,
        )
    else:
        collector = Collector(
            env_fn(),
            policy,
            init_random_frames=random_steps,
            auto_register_policy_transforms=False,  # the actor needs no env transform
            **kwargs,
        )
    return collector


def make_replay_buffer(rb_cfg: DictConfig, *, batch_size: int, device: str):
    """``TensorDictReplayBuffer`` or, with ``prioritized: true``, its prioritized sibling.

    Storage is a ``LazyTensorStorage`` of ``size`` transitions on ``rb_cfg.device``
    (defaults to the training device). No prefetch thread: sampling stays on the main
    thread so that seeded runs are reproducible.
    """
    storage = LazyTensorStorage(rb_cfg.size, device=rb_cfg.device or device)
    if rb_cfg.prioritized:
        return TensorDictPrioritizedReplayBuffer(
            alpha=rb_cfg.alpha,
            beta=rb_cfg.beta,
            storage=storage,
            batch_size=batch_size,
            priority_key="td_error",
        )
    return TensorDictReplayBuffer(storage=storage, batch_size=batch_size)


def replay_buffer_state(replay_buffer) -> dict:
    """The buffer's ``state_dict`` with only its filled rows of storage.

    A ``LazyTensorStorage``'s own state is its whole preallocated capacity (a 1M-transition
    buffer for dog-stand is gigabytes after a thousand transitions); the rows beyond its
    length hold nothing a resume needs. Sampler (PER priorities), writer cursor and counters
    are kept as they are, so :func:`load_replay_buffer_state` restores the buffer exactly.
    """
    state = replay_buffer.state_dict()
    filled = len(replay_buffer.storage)
    rows = replay_buffer.storage[:filled].clone() if filled else None
    state["_storage"] = {"filled_rows": rows}
    return state


def load_replay_buffer_state(replay_buffer, state: dict) -> None:
    """Inverse of :func:`replay_buffer_state`, into a freshly built buffer."""
    if "filled_rows" not in state["_storage"]:
        # A whole-capacity state_dict, as checkpoints before the filled rows held.
        replay_buffer.load_state_dict(state)
        return
    rows = state["_storage"]["filled_rows"]
    if rows is not None:
        capacity = replay_buffer.storage.max_size
        if rows.shape[0] > capacity:
            raise CheckpointError(
                f"the checkpoint's replay buffer holds {rows.shape[0]} transitions, more "
                f"than this run's replay_buffer.size={capacity}; resume with "
                f"replay_buffer.size>={rows.shape[0]}."
            )
        replay_buffer.storage.set(torch.arange(rows.shape[0]), rows)
    # The rest (writer cursor, sampler trees, counters) through TorchRL's own loader, with
    # the storage's state as it now is.
    replay_buffer.load_state_dict(
        {**state, "_storage": replay_buffer.storage.state_dict()}
    )


def make_logger(
    cfg: DictConfig, run_dir: Path, wandb_id: str | None = None
) -> Logger | None:
    """One of TorchRL's loggers, writing under ``run_dir``.

    ``csv`` writes ``run_dir/scalars/<metric>.csv`` (``step,value`` rows, step = frames).
    ``wandb`` honours ``WANDB_MODE`` and ``logger.wandb.mode`` (``online``/``offline``),
    with project, entity, group, tags and run name from the config.
    """
    backend = cfg.logger.backend or "none"
    if backend not in _LOGGERS:
        raise ValueError(f"logger.backend={backend!r}; choose one of {list(_LOGGERS)}.")
    if backend == "none":
        return None
    if backend == "csv":
        return CSVLogger(exp_name=run_dir.name, log_dir=str(run_dir.parent))
    if backend == "tensorboard":
        return TensorboardLogger(exp_name=run_dir.name, log_dir=str(run_dir.parent))
    w = cfg.logger.wandb
    kwargs = {
        "entity": w.entity,
        "group": w.group,
        "tags": list(w.tags or []),
        "config": OmegaConf.to_container(cfg, resolve=True),
    }
    if w.mode:
        kwargs["mode"] = w.mode
    return WandbLogger(
        exp_name=w.name or run_dir.name,
        save_dir=str(run_dir),
        project=w.project,
        id=wandb_id,
        log_env_packages=False,
        **kwargs,
    )


# ====================================================================================
# Evaluation
# ====================================================================================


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
        to_go, running = torch.empty_like(reward), torch.zeros(())
        for t in range(reward.numel() - 1, -1, -1):
            running = reward[t] + gamma * running
            to_go[t] = running
        usable = max(reward.numel() - int(3 / (1 - gamma)), reward.numel() // 2, 1)
        with torch.no_grad():
            values = value_fn(rollout).reshape(-1)
        errors.append((values[:usable] - to_go[:usable]).mean())
    return returns, float(torch.stack(errors).mean())


# ====================================================================================
# Checkpoints
# ====================================================================================


class CheckpointError(RuntimeError):
    """A checkpoint cannot be read, or does not match the run that tries to resume it."""


def save_checkpoint(path: Path, state: dict) -> None:
    """Write ``state`` atomically: a temporary file in the same directory, then rename.

    A run killed mid-write leaves the previous checkpoint intact.
    """
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}")
    with open(tmp, "wb") as f:
        torch.save(state, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)


def load_checkpoint(path: str | Path, *, algorithm: str) -> dict:
    """Read a checkpoint written by :func:`save_checkpoint` for ``algorithm``.

    Checkpoints are pickles (they hold RNG states and the replay buffer): load only
    files you wrote.

    Raises:
        CheckpointError: missing, unreadable or truncated file, another format version, or
            another algorithm. Never a silent fresh start.
    """
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"resume={str(path)!r}: no such checkpoint file.")
    try:
        state = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as err:  # torch raises several types for a damaged zip/pickle
        raise CheckpointError(
            f"resume={str(path)!r} is corrupt or not a checkpoint ({type(err).__name__}: "
            f"{err}). Point resume= at an intact checkpoint, or drop it to start afresh."
        ) from err
    if not isinstance(state, dict) or state.get("version") != CHECKPOINT_VERSION:
        found = (
            state.get("version") if isinstance(state, dict) else type(state).__name__
        )
        raise CheckpointError(
            f"resume={str(path)!r} has checkpoint version {found!r}; this harness reads "
            f"version {CHECKPOINT_VERSION}."
        )
    if state["algorithm"] != algorithm:
        raise CheckpointError(
            f"resume={str(path)!r} was written by the {state['algorithm']!r} recipe; "
            f"resume it with recipes/{state['algorithm']}/train.py, not {algorithm!r}."
        )
    return state


def _load_module_state(name: str, module, state: dict, path) -> None:
    try:
        module.load_state_dict(state)
    except (RuntimeError, KeyError, ValueError) as err:
        raise CheckpointError(
            f"resume={str(path)!r}: the saved {name} does not fit this config "
            f"(different network sizes, env or loss options?): {err}"
        ) from err


def _rng_state() -> dict:
    return {
        "torch": torch.get_rng_state(),
        "numpy": np.random.get_state(),
        "python": random.getstate(),
    }


def _set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    np.random.set_state(state["numpy"])
    random.setstate(state["python"])


# ====================================================================================
# The training loop
# ====================================================================================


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
    n = cfg.optim.get("critic_updates", 1)
    if not isinstance(n, int) or isinstance(n, bool) or n < 1:
        raise ValueError(
            f"optim.critic_updates={n!r}: expected an integer >= 1, the critic's "
            "gradient steps per actor step (1 = one joint step, as in the paper)."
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


def _restore(agent: Agent, replay_buffer, state: dict, path, obs_norm=None) -> Counters:
    """Load a checkpoint's modules, optimisers, buffer and RNG; return its counters."""
    _load_module_state("loss module", agent.loss_module, state["loss"], path)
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
        _load_module_state("observation norm", obs_norm, saved_norm, path)
    for group in agent.groups:
        _load_module_state(
            f"{group.name} optimizer",
            group.optimizer,
            state["optimizers"][group.name],
            path,
        )
    if state.get("target_updater") is not None:
        agent.target_updater.load_state_dict(state["target_updater"])
    if state.get("replay_buffer") is not None:
        load_replay_buffer_state(replay_buffer, state["replay_buffer"])
    _set_rng_state(state["rng"])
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
    """Everything a resume needs (see :func:`_restore`)."""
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
        "rng": _rng_state(),
    }


def _make_observation_norm(
    net_cfg: DictConfig, obs_dim: int, device
) -> RunningObservationNorm | None:
    """``network.observation_norm``: running statistics every network input is normalised
    with (SimBa's RSNorm); the replay buffer keeps raw observations."""
    if not net_cfg.get("observation_norm", False):
        return None
    return RunningObservationNorm(obs_dim).to(device)


def _normalize_transitions(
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
    cfg: DictConfig, make_agent: Callable[[DictConfig, int, object], Agent]
) -> dict:
    """Train, evaluate and checkpoint; returns the run summary (also ``summary.json``).

    Args:
        cfg: the recipe config (see ``recipes/*/config.yaml``).
        make_agent: ``(cfg, obs_dim, action_spec) -> Agent``, the recipe's only part.
    """
    flush = require_bool(
        "flush_denormal",
        cfg.flush_denormal,
        "true (flush subnormal floats to zero on the CPU) or false",
    )
    with _subnormals_flushed(flush):
        return _train(cfg, make_agent)


def _train(
    cfg: DictConfig, make_agent: Callable[[DictConfig, int, object], Agent]
) -> dict:
    _check_counts(cfg)
    _check_critic_updates(cfg)
    algorithm = cfg.algorithm
    resume_state = (
        load_checkpoint(cfg.resume, algorithm=algorithm) if cfg.resume else None
    )
    device = cfg.device or ("cuda" if torch.cuda.is_available() else "cpu")
    if cfg.num_threads:
        torch.set_num_threads(cfg.num_threads)
    torch.manual_seed(cfg.seed)
    np.random.seed(cfg.seed)
    random.seed(cfg.seed)

    run_dir = _resolve_run_dir(cfg, algorithm, resume_state)
    run_dir.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(
        cfg, run_dir / ("config.yaml" if not resume_state else "config_resume.yaml")
    )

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
    obs_norm = _make_observation_norm(cfg.network, obs_dim, device)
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
        counters = _restore(agent, replay_buffer, resume_state, cfg.resume, obs_norm)
        wandb_id = resume_state.get("wandb_id")
    frames, updates = counters.frames, counters.updates
    next_eval, next_ckpt = counters.next_eval, counters.next_ckpt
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
            save_checkpoint(run_dir / "checkpoints" / "last.pt", state)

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
    updates_per_batch = int(cfg.optim.utd_ratio * cfg.collector.frames_per_batch // ar)

    def sample_batch() -> TensorDictBase:
        with timeit("sample"):
            sample = replay_buffer.sample().to(device)
            if obs_norm is not None:
                sample = _normalize_transitions(sample, obs_norm)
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

        # --- log -----------------------------------------------------------------
        metrics.update(_episode_metrics(batch, ar))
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
