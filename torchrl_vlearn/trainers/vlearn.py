"""The Vlearn trainer on :class:`torchrl.trainers.Trainer` and its hooks."""

from __future__ import annotations

import pathlib
from functools import partial

import torch
from tensordict import TensorDict
from tensordict.utils import NestedKey
from torchrl.collectors import BaseCollector
from torchrl.objectives.utils import TargetNetUpdater
from torchrl.record.loggers import Logger
from torchrl.trainers.trainers import (
    LogScalar,
    TargetNetUpdaterHook,
    Trainer,
    UpdateWeights,
)

from torchrl_vlearn.objectives import VLearnLoss
from torchrl_vlearn.trainers.hooks import (
    RandomActionLogProb,
    TransitionReplayBuffer,
    uniform_log_prob,
    VLearnOptimizationStepper,
)

__all__ = ["VLearnTrainer"]


class VLearnTrainer(Trainer):
    r"""Off-policy Vlearn training on TorchRL's :class:`~torchrl.trainers.Trainer`.

    Built like TorchRL's ``SACTrainer``, from the trainer's hook stages:

    ======================  ================================================================
    stage                   hook
    ======================  ================================================================
    ``setup``               push the loss's actor weights to the collector's policy
    ``batch_process``       :class:`~torchrl_vlearn.trainers.RandomActionLogProb`: random
                            warm-up transitions get :math:`-\sum\log(h-l)` (SPEC §6), then
                            :class:`~torchrl_vlearn.trainers.TransitionReplayBuffer` extends
                            the buffer with every collected batch, warm-up included
    ``process_optim_batch`` sample a minibatch from the buffer
    optimization stepper    :class:`~torchrl_vlearn.trainers.VLearnOptimizationStepper`:
                            loss, priority update from ``td_error``, backward, per-group
                            gradient clipping, optimizer step
    ``post_optim``          ``target_net_updater.step()`` (V-targets **and**
                            :math:`\pi_{old}`), then the projection's entropy schedule
    ``post_steps``          :class:`~torchrl.trainers.UpdateWeights` to the collector
    ``pre_steps_log``       rewards, done fraction, action norm (as ``SACTrainer``)
    ======================  ================================================================

    After each optimization loop the trainer logs the mean over its steps of every entry
    of the loss output (``loss_critic``, ``loss_actor``, ``loss_trust_region`` and the
    diagnostics ``ess``, ``importance_weight_mean``, ``kl_projected_old``, ...), plus
    ``grad_norm_critic``, ``grad_norm_actor`` and ``optim_steps`` (TorchRL's
    ``auto_log_optim_steps``), every ``log_interval`` frames.

    Learning starts once ``collector.init_random_frames`` frames are collected; one
    optimizer step per collected frame (SPEC §4) is ``optim_steps_per_batch =
    frames_per_batch``.

    .. note::
        TorchRL's ``Trainer`` has one optimizer for the sum of the ``loss_*`` entries.
        Vlearn's critic and actor terms depend on disjoint parameters, so one element-wise
        optimizer over ``loss.parameters()`` equals one per network, provided gradients
        are clipped per network; :class:`VLearnOptimizationStepper` does that, each group
        at ``clip_norm``. A learning rate per network is a pair of optimizer
        ``param_groups``.

    .. note::
        Departures from ``SACTrainer``: the buffer is extended at ``batch_process`` (SAC
        extends inside the optimization loop, which runs only after warm-up, so the
        warm-up batches never reach its buffer), flattening does not set ``truncated``,
        and priorities are updated from the stepper instead of the deprecated
        ``post_loss`` stage. ``async_collection`` and the Ray learner are not supported:
        both bypass ``batch_process``, where warm-up densities are fixed.

    Args:
        collector (BaseCollector): a synchronous collector whose policy is a
            ``ProbabilisticActor(..., return_log_prob=True)`` of the loss's actor's
            architecture (its weights are overwritten from the loss).
        total_frames (int): frames to collect.
        loss_module (VLearnLoss): the loss, with its value estimator built.
        optimizer (torch.optim.Optimizer): over ``loss_module.parameters()``.
        replay_buffer (TensorDictReplayBuffer): storage of transitions; a prioritized
            sampler gets ``td_error`` priorities. Its ``batch_size`` is the minibatch
            size unless ``batch_size`` is given.
        target_net_updater (TargetNetUpdater): e.g. ``SoftUpdate(loss, tau=5e-3)``.

    Keyword Args:
        optim_steps_per_batch (int, optional): gradient steps per collected batch.
            Defaults to ``None``: the frames of a batch (one step per frame).
        frame_skip (int, optional): frames per collected step (action repeat), for the
            frame count. Defaults to ``1``.
        batch_size (int, optional): minibatch size. Defaults to ``None`` (the buffer's).
        clip_grad_norm (bool, optional): clip the norm (``True``) or the values of the
            gradients. Defaults to ``True``.
        clip_norm (float, optional): the clipping level, per parameter group. Defaults
            to ``40.0`` (SPEC §4); ``None`` disables clipping.
        logger (Logger, optional): a TorchRL logger. Defaults to ``None``.
        log_interval (int, optional): frames between two logged values of a metric.
            Defaults to ``10000``.
        random_action_log_prob (float, optional): the behaviour log-density of random
            warm-up actions. Defaults to ``None``: uniform on the collector's action box.
        log_rewards, log_actions (bool, optional): register ``SACTrainer``'s reward and
            action-norm logging. Default to ``True``. Reward logging reads the episode
            return at ``episode_reward_key``: give the env a ``RewardSum`` writing it.
        progress_bar, seed, save_trainer_interval, save_trainer_file, checkpoint,
        checkpoint_rotation, checkpoint_metadata, log_timings, auto_log_optim_steps:
            as in :class:`~torchrl.trainers.Trainer`.
        done_key, reward_key, episode_reward_key, action_key (NestedKey, optional):
            entries for logging. Default to ``"done"``, ``"reward"``, ``"reward_sum"``,
            ``"action"``.

    Raises:
        TypeError: if ``loss_module`` is not a :class:`~torchrl_vlearn.objectives.VLearnLoss`.
        ValueError: if an argument is missing, or warm-up needs a density that the
            action spec cannot give.

    Examples:
        >>> import torch
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.collectors import Collector
        >>> from torchrl.data import LazyTensorStorage, TensorDictReplayBuffer
        >>> from torchrl.envs import (
        ...     CatTensors, DMControlEnv, DoubleToFloat, RewardSum, TransformedEnv)
        >>> from torchrl.modules import MLP, ProbabilisticActor, TanhNormal, ValueOperator
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_vlearn.modules import TRPLProjection
        >>> from torchrl_vlearn.objectives import VLearnLoss
        >>> env = TransformedEnv(DMControlEnv("cartpole", "balance"), DoubleToFloat())
        >>> env = env.append_transform(CatTensors(["position", "velocity"], "observation"))
        >>> env = env.append_transform(RewardSum(in_keys=["reward"], out_keys=["reward_sum"]))  # logged returns
        >>> obs_dim = env.observation_spec["observation"].shape[-1]
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(
        ...         torch.nn.Sequential(MLP(in_features=obs_dim, out_features=2, num_cells=[16]),
        ...                             NormalParamExtractor()),
        ...         in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=TanhNormal,
        ...     spec=env.action_spec, return_log_prob=True)
        >>> critic = ValueOperator(MLP(in_features=obs_dim, out_features=1, num_cells=[16]),
        ...                        in_keys=["observation"])
        >>> loss = VLearnLoss(actor, critic, projection=TRPLProjection("kl", 0.05, 0.005))
        >>> loss.make_value_estimator(gamma=0.99)  # doctest: +ELLIPSIS
        VLearnLoss(...)
        >>> trainer = VLearnTrainer(
        ...     collector=Collector(env, actor, frames_per_batch=50, total_frames=150,
        ...                         init_random_frames=50,
        ...                         auto_register_policy_transforms=False),
        ...     total_frames=150, loss_module=loss,
        ...     optimizer=torch.optim.Adam(loss.parameters(), lr=3e-4),
        ...     replay_buffer=TensorDictReplayBuffer(storage=LazyTensorStorage(1000), batch_size=32),
        ...     target_net_updater=SoftUpdate(loss, tau=5e-3), progress_bar=False)
        >>> before = loss.value_network_params.clone()
        >>> trainer.train()
        >>> bool((loss.value_network_params != before).any())
        True
    """

    def __init__(
        self,
        *,
        collector: BaseCollector,
        total_frames: int,
        loss_module: VLearnLoss,
        optimizer: torch.optim.Optimizer,
        replay_buffer,
        target_net_updater: TargetNetUpdater,
        optim_steps_per_batch: int | None = None,
        frame_skip: int = 1,
        batch_size: int | None = None,
        clip_grad_norm: bool = True,
        clip_norm: float | None = 40.0,
        logger: Logger | None = None,
        log_interval: int = 10000,
        random_action_log_prob: float | None = None,
        log_rewards: bool = True,
        log_actions: bool = True,
        progress_bar: bool = True,
        seed: int | None = None,
        save_trainer_interval: int = 10000,
        save_trainer_file: str | pathlib.Path | None = None,
        checkpoint=None,
        checkpoint_rotation=None,
        checkpoint_metadata=None,
        log_timings: bool = False,
        auto_log_optim_steps: bool = True,
        done_key: NestedKey = "done",
        reward_key: NestedKey = "reward",
        episode_reward_key: NestedKey = "reward_sum",
        action_key: NestedKey = "action",
    ) -> None:
        _check_components(loss_module, optimizer, replay_buffer, target_net_updater)
        if optim_steps_per_batch is None:
            # Frames of one batch over all environments and workers (frames_per_batch of
            # a collector over a batched env counts steps per environment).
            optim_steps_per_batch = int(collector.requested_frames_per_batch)
        rb_hook = TransitionReplayBuffer(replay_buffer, batch_size=batch_size)
        stepper = VLearnOptimizationStepper(update_priority=rb_hook.update_priority)
        super().__init__(
            collector=collector,
            total_frames=total_frames,
            frame_skip=frame_skip,
            optim_steps_per_batch=optim_steps_per_batch,
            loss_module=loss_module,
            optimizer=optimizer,
            optimization_stepper=stepper,
            replay_buffer=replay_buffer,
            target_net_updater=target_net_updater,
            batch_size=batch_size,
            logger=logger,
            clip_grad_norm=clip_grad_norm,
            clip_norm=clip_norm,
            progress_bar=progress_bar,
            seed=seed,
            save_trainer_interval=save_trainer_interval,
            log_interval=log_interval,
            save_trainer_file=save_trainer_file,
            checkpoint=checkpoint,
            checkpoint_rotation=checkpoint_rotation,
            checkpoint_metadata=checkpoint_metadata,
            log_timings=log_timings,
            auto_log_optim_steps=auto_log_optim_steps,
        )
        keys = loss_module.tensor_keys
        if random_action_log_prob is None and collector.init_random_frames:
            random_action_log_prob = _collector_uniform_log_prob(collector, keys.action)
        if random_action_log_prob is not None:
            self.random_action_log_prob = RandomActionLogProb(
                random_action_log_prob,
                log_prob_key=keys.behaviour_log_prob,
                scale_key=keys.scale,
            )
            self.random_action_log_prob.register(self)
        # Registered after the warm-up fix: batch_process hooks run in order.
        self.register_op("batch_process", rb_hook.extend)
        self.register_op("process_optim_batch", rb_hook.sample)
        self.register_module("replay_buffer", rb_hook)
        self.register_op("post_optim", TargetNetUpdaterHook(target_net_updater))
        if getattr(loss_module.projection, "step", None) is not None:
            self.register_op("post_optim", loss_module.projection.step)

        weights = partial(TensorDict.from_module, loss_module.actor_network)
        self.register_op("setup", partial(_push_weights, collector, weights))
        self.register_op(
            "post_steps", UpdateWeights(collector, 1, policy_weights_getter=weights)
        )
        self._register_logging(
            done_key,
            reward_key,
            episode_reward_key,
            action_key,
            log_rewards,
            log_actions,
        )

    def _register_logging(
        self,
        done_key,
        reward_key,
        episode_reward_key,
        action_key,
        log_rewards,
        log_actions,
    ) -> None:
        scalars = [LogScalar(("next", done_key), "done_percentage", include_std=False)]
        if log_rewards:
            scalars += [
                LogScalar(
                    ("next", reward_key), "r_training", log_pbar=True, include_std=True
                ),
                LogScalar(
                    ("next", reward_key), "r_max", include_std=False, reduction="max"
                ),
                LogScalar(
                    ("next", episode_reward_key),
                    "r_total",
                    include_std=False,
                    reduction="max",
                ),
            ]
        if log_actions:
            scalars.append(LogScalar(action_key, "action_norm", include_std=True))
        for scalar in scalars:
            self.register_op("pre_steps_log", scalar)


def _push_weights(collector: BaseCollector, weights) -> None:
    collector.update_policy_weights_(weights())


def _collector_uniform_log_prob(
    collector: BaseCollector, action_key: NestedKey
) -> float:
    spec = collector.getattr_env("full_action_spec_unbatched")
    return uniform_log_prob(spec[action_key])


def _check_components(
    loss_module, optimizer, replay_buffer, target_net_updater
) -> None:
    if not isinstance(loss_module, VLearnLoss):
        raise TypeError(
            f"VLearnTrainer trains a VLearnLoss; got {type(loss_module).__name__}. For "
            "other losses use TorchRL's trainers (e.g. SACTrainer)."
        )
    missing = [
        name
        for name, value in (
            ("optimizer", optimizer),
            ("replay_buffer", replay_buffer),
            ("target_net_updater", target_net_updater),
        )
        if value is None
    ]
    if missing:
        raise ValueError(
            f"VLearnTrainer needs {', '.join(missing)}; e.g. optimizer=torch.optim.Adam("
            "loss.parameters(), lr=3e-4), replay_buffer=TensorDictReplayBuffer(storage="
            "LazyTensorStorage(1_000_000), batch_size=256), target_net_updater=SoftUpdate("
            "loss, tau=5e-3)."
        )
