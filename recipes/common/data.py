"""TorchRL's collector and the replay buffer (with its checkpoint state), and the behaviour
log-prob of random warm-up transitions before they are stored."""

from __future__ import annotations


import torch
from omegaconf import DictConfig
from tensordict import TensorDictBase
from torchrl.collectors import Collector, MultiSyncCollector
from torchrl.data import (
    LazyTensorStorage,
    SliceSampler,
    TensorDictPrioritizedReplayBuffer,
    TensorDictReplayBuffer,
)
from torchrl.weight_update import SharedMemWeightSyncScheme

from recipes.common.checkpoints import CheckpointError
from recipes.common.envs import make_environment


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
    thread so that seeded runs are reproducible. With ``slice_len: T`` a batch is
    ``batch_size / T`` trajectory slices of ``T`` consecutive steps, ``[slices, T]``
    (what ``VLearnLoss(advantage_lambda > 0)`` needs).
    """
    storage = LazyTensorStorage(rb_cfg.size, device=rb_cfg.device or device)
    slice_len = rb_cfg.get("slice_len")
    if slice_len is not None:
        return _make_slice_buffer(rb_cfg, storage, slice_len, batch_size)
    if rb_cfg.prioritized:
        return TensorDictPrioritizedReplayBuffer(
            alpha=rb_cfg.alpha,
            beta=rb_cfg.beta,
            storage=storage,
            batch_size=batch_size,
            priority_key="td_error",
        )
    return TensorDictReplayBuffer(storage=storage, batch_size=batch_size)


def _make_slice_buffer(rb_cfg, storage, slice_len: int, batch_size: int):
    if rb_cfg.prioritized:
        raise ValueError(
            "replay_buffer.slice_len with replay_buffer.prioritized=true is not "
            "supported: the loss's per-sample priorities are not per slice. Set "
            "replay_buffer.prioritized=false, or replay_buffer.slice_len=null with "
            "loss.critic_lambda=0 and loss.advantage_lambda=0 (preset=fast sets "
            "slice_len for its critic_lambda)."
        )
    if slice_len < 1 or batch_size % slice_len:
        raise ValueError(
            f"replay_buffer.slice_len={slice_len} must be a positive divisor of "
            f"optim.batch_size={batch_size} (a batch is batch_size / slice_len slices)."
        )
    # Steps are found by trajectory id and step count, not by storage order: with
    # several environments a collector batch interleaves their trajectories, and
    # consecutive batches continue them elsewhere in the storage.
    sampler = SliceSampler(
        slice_len=slice_len,
        traj_key=("collector", "traj_ids"),
        step_key="step_count",
        fragmented=True,
        strict_length=True,
        output_layout="batch_time",
    )
    return TensorDictReplayBuffer(
        storage=storage, sampler=sampler, batch_size=batch_size
    )


# Where the collector numbers its trajectories (slice samplers find them by it).
TRAJ_IDS = ("collector", "traj_ids")


def next_trajectory_id(replay_buffer) -> int:
    """One past the largest trajectory id in the buffer; 0 when it holds none."""
    filled = len(replay_buffer.storage)
    ids = replay_buffer.storage[:filled].get(TRAJ_IDS, None) if filled else None
    return 0 if ids is None else int(ids.max()) + 1


def offset_trajectory_ids(batch: TensorDictBase, offset: int) -> TensorDictBase:
    """``batch`` with its trajectory ids shifted by ``offset`` (a new tensor: the
    collector's own stays as it was).

    A resumed run's collector restarts its ids at 0 while the restored buffer still holds
    the first run's: shifted past them, no two trajectories share an id.
    """
    ids = batch.get(TRAJ_IDS, None)
    if offset and ids is not None:
        batch.set(TRAJ_IDS, ids + offset)
    return batch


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
