"""Hydra configs of the Vlearn loss, projection and trainer, in TorchRL's config system.

Importing :mod:`torchrl_vlearn.trainers` stores them in hydra's ``ConfigStore`` next to
TorchRL's own (:mod:`torchrl.trainers.algorithms.configs`, imported here, registers those):

=================  ==========  ============================
group              name        node
=================  ==========  ============================
``loss``           ``vlearn``  :class:`VLearnLossConfig`
``trainer``        ``vlearn``  :class:`VLearnTrainerConfig`
``projection``     ``trpl``    :class:`TRPLProjectionConfig`
=================  ==========  ============================

so a TorchRL-style primary config composes them with TorchRL's env, network, model,
collector, replay-buffer, optimizer, target-updater and logger configs::

    defaults:
      - loss@loss: vlearn
      - trainer@trainer: vlearn
      - optimizer@optimizer: adam
      - target_net_updater@target_net_updater: soft
      ...

As in TorchRL, each ``_target_`` is a ``_make_*`` factory that accepts instances or
partials for the components and wires them together (the optimizer gets the loss's
parameters, the target updater the loss).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import torch
from hydra.core.config_store import ConfigStore
from omegaconf import ListConfig, MISSING
from torchrl.collectors import BaseCollector
from torchrl.objectives.utils import SoftUpdate, TargetNetUpdater
from torchrl.trainers.algorithms.configs.common import ConfigBase
from torchrl.trainers.algorithms.configs.objectives import LossConfig
from torchrl.trainers.algorithms.configs.trainers import TrainerConfig
from torchrl.trainers.trainers import TrainerHookBase

from torchrl_vlearn.modules import EntropyControl, TRPLProjection
from torchrl_vlearn.objectives import VLearnLoss
from torchrl_vlearn.trainers.vlearn import VLearnTrainer

__all__ = [
    "EntropyControlConfig",
    "TRPLProjectionConfig",
    "VLearnLossConfig",
    "VLearnTrainerConfig",
]


@dataclass
class EntropyControlConfig(ConfigBase):
    """Hydra configuration for :class:`~torchrl_vlearn.modules.EntropyControl` (its fields)."""

    target: float = MISSING
    initial: float | None = None
    schedule: str = "constant"
    total_steps: int = 1
    decay: float = 0.999
    equality: bool = False
    _target_: str = "torchrl_vlearn.modules.EntropyControl"

    def __post_init__(self) -> None:
        """Nothing to check before instantiation; EntropyControl validates its values."""


@dataclass
class TRPLProjectionConfig(ConfigBase):
    """Hydra configuration for :class:`~torchrl_vlearn.modules.TRPLProjection`.

    Defaults are the W2 bounds of the TRPL code (SPEC §5) for a diagonal Gaussian.
    """

    kind: str = "w2"  # "kl", "w2" or "frobenius"
    mean_bound: float = 0.03  # epsilon_mu
    cov_bound: float = 1e-3  # epsilon_Sigma
    cov_type: str = "diag"  # "diag" (scale) or "full" (scale_tril)
    in_keys: Any = None
    out_keys: Any = None
    entropy_control: Any = None  # an EntropyControlConfig, or None (off)
    kl_iters: int = 10  # Newton steps of the KL solve (at most, on the CPU in eager mode)
    _target_: str = "torchrl_vlearn.trainers.configs._make_trpl_projection"

    def __post_init__(self) -> None:
        """Nothing to check before instantiation; TRPLProjection validates its values."""


@dataclass
class VLearnLossConfig(LossConfig):
    """Hydra configuration for :class:`~torchrl_vlearn.objectives.VLearnLoss`.

    Every keyword of ``VLearnLoss.__init__`` is a field, plus ``gamma`` for its TD(0)
    value estimator. ``projection`` defaults to :class:`TRPLProjectionConfig`; set it to
    ``null`` for the unprojected ablation.
    """

    actor_network: Any = None
    value_network: Any = None
    projection: Any = field(default_factory=TRPLProjectionConfig)
    num_value_nets: int = 2
    critic_loss: str = "wis"  # "wis", "vtrace" or "none" (SPEC §3)
    ratio_clip: float = 1.0  # epsilon_rho
    trust_region_coef: float = 1.0  # alpha_TR
    advantage_normalization: bool = False
    advantage_centering: bool = False  # subtract the batch mean only
    advantage_lambda: float = 0.0  # 0: one-step (SPEC §4); > 0: [slices, time] batches
    critic_lambda: float = 0.0  # 0: one-step target (SPEC §3); > 0: [slices, time]
    ensemble_reduction: str = "min"  # "min" (SPEC §3), "mean" or "pessimistic"
    ensemble_pessimism: float | None = None  # beta of "pessimistic": mean - beta * std
    advantage_ensemble_reduction: str | None = None  # None: ensemble_reduction's
    policy_gradient: str = "ratio"  # "ratio" (SPEC §4), "truncated_score", "dual_clip"
    dual_clip: float = 3.0  # ratio truncation for negative advantages ("dual_clip")
    entropy_coef: float = 0.0
    loss_function: str = "l2"
    reduction: str = "mean"
    deactivate_vmap: bool = False
    stacked_ensemble: bool = True  # critics by stacked matmuls where the network allows
    use_prioritized_weights: Any = "auto"
    check_inputs: bool = True
    gamma: float = 0.99  # discount of the TD(0) targets
    _target_: str = "torchrl_vlearn.trainers.configs._make_vlearn_loss"

    def __post_init__(self) -> None:
        """Nothing to check before instantiation; VLearnLoss validates its values."""


@dataclass
class VLearnTrainerConfig(TrainerConfig):
    """Hydra configuration for :class:`~torchrl_vlearn.trainers.VLearnTrainer`.

    Every keyword of ``VLearnTrainer.__init__`` is a field, plus ``hooks`` (extra
    :class:`~torchrl.trainers.TrainerHookBase` instances to register). ``collector`` and
    ``optimizer`` may be partials (the optimizer receives ``loss_module.parameters()``),
    ``target_net_updater`` a partial taking the loss (``loss_module``); ``None`` uses
    ``SoftUpdate(loss, tau=5e-3)`` (SPEC §2), and
    ``{_target_: torchrl_vlearn.objectives.VLearnTargetUpdate, _partial_: true,
    tau_pi: 0.05}`` moves the old policy at a rate of its own (as the recipes'
    ``preset=fast``). ``total_frames=None`` takes the collector's.
    """

    collector: Any = MISSING
    loss_module: Any = MISSING
    optimizer: Any = MISSING
    replay_buffer: Any = MISSING
    target_net_updater: Any = None
    total_frames: int | None = None
    optim_steps_per_batch: int | None = None  # None: one step per collected frame
    frame_skip: int = 1
    batch_size: int | None = None  # None: the replay buffer's
    clip_grad_norm: bool = True
    clip_norm: float | None = 40.0  # per parameter group (critic, actor)
    logger: Any = None
    log_interval: int = 10000
    random_action_log_prob: float | None = None  # None: uniform on the action box
    log_rewards: bool = True
    log_actions: bool = True
    progress_bar: bool = True
    seed: int | None = None
    save_trainer_interval: int = 10000
    save_trainer_file: Any = None
    checkpoint: Any = None
    checkpoint_rotation: Any = None
    checkpoint_metadata: Any = None
    log_timings: bool = False
    auto_log_optim_steps: bool = True
    done_key: Any = "done"
    reward_key: Any = "reward"
    episode_reward_key: Any = "reward_sum"
    action_key: Any = "action"
    hooks: list[Any] | None = None
    _target_: str = "torchrl_vlearn.trainers.configs._make_vlearn_trainer"

    def __post_init__(self) -> None:
        """Nothing to check before instantiation; VLearnTrainer validates its values."""


def _key(key: Any):
    """A hydra list of strings as a nested key: ``[next, reward]`` -> ``("next", "reward")``."""
    if isinstance(key, (list, tuple, ListConfig)):
        key = tuple(key)
        return key[0] if len(key) == 1 else key
    return key


def _built(obj: Any, **kwargs) -> Any:
    """Calls a partial (or an un-instantiated node) left by hydra; returns others as is."""
    if hasattr(obj, "_target_"):
        from hydra.utils import instantiate

        return instantiate(obj, **kwargs)
    if callable(obj) and hasattr(obj, "func"):
        return obj(**kwargs)
    return obj


def _make_trpl_projection(**kwargs) -> TRPLProjection:
    control = kwargs.pop("entropy_control", None)
    if control is not None and not isinstance(control, EntropyControl):
        control = EntropyControl(**dict(control))
    for name in ("in_keys", "out_keys"):
        if kwargs.get(name) is not None:
            kwargs[name] = [_key(k) for k in kwargs[name]]
    return TRPLProjection(entropy_control=control, **kwargs)


def _make_vlearn_loss(**kwargs) -> VLearnLoss:
    gamma = kwargs.pop("gamma", 0.99)
    actor = _built(kwargs.pop("actor_network"))
    value = _built(kwargs.pop("value_network"))
    kwargs["projection"] = _built(kwargs.get("projection"))
    if actor is None or value is None:
        raise ValueError(
            "loss: vlearn needs actor_network and value_network; set them, e.g. "
            "loss.actor_network=${models.policy_model} and "
            "loss.value_network=${models.value_model}."
        )
    loss = VLearnLoss(actor, value, **kwargs)
    loss.make_value_estimator(gamma=gamma)
    return loss


def _make_vlearn_trainer(**kwargs) -> VLearnTrainer:
    hooks = kwargs.pop("hooks", None)
    collector = _built(kwargs.pop("collector"))
    if not isinstance(collector, BaseCollector):
        raise TypeError(
            f"trainer.collector must build a TorchRL collector; got {type(collector).__name__}."
        )
    loss = _built(kwargs.pop("loss_module"))
    optimizer = kwargs.pop("optimizer")
    if not isinstance(optimizer, torch.optim.Optimizer):
        optimizer = _built(optimizer, params=loss.parameters())
    updater = kwargs.pop("target_net_updater", None)
    if updater is None:
        updater = SoftUpdate(loss, tau=5e-3)
    elif not isinstance(updater, TargetNetUpdater):
        updater = _built(updater, loss_module=loss)
    if kwargs.get("total_frames") is None:
        kwargs["total_frames"] = collector.total_frames
    for name in ("done_key", "reward_key", "episode_reward_key", "action_key"):
        kwargs[name] = _key(kwargs[name])
    trainer = VLearnTrainer(
        collector=collector,
        loss_module=loss,
        optimizer=optimizer,
        target_net_updater=updater,
        **kwargs,
    )
    for index, hook in enumerate(hooks or ()):
        if not isinstance(hook, TrainerHookBase):
            raise TypeError(
                f"trainer.hooks[{index}] must be a TrainerHookBase with a register(trainer) "
                f"method; got {type(hook).__name__}."
            )
        hook.register(trainer)
    return trainer


def _register_configs() -> None:
    cs = ConfigStore.instance()
    cs.store(group="loss", name="vlearn", node=VLearnLossConfig)
    cs.store(group="trainer", name="vlearn", node=VLearnTrainerConfig)
    cs.store(group="projection", name="trpl", node=TRPLProjectionConfig)
