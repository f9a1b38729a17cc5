"""Whole training episodes, reassembled from the collector's batches."""

from __future__ import annotations

import torch
from tensordict import TensorDictBase

from recipes.common.data import TRAJ_IDS

# What a finished episode keeps of each transition.
EPISODE_KEYS = ("observation", ("next", "reward"), ("next", "terminated"), "step_count")


class EpisodeRecorder:
    """Collects the transitions of each training episode until it ends.

    A collector batch interleaves its environments' trajectories, and an episode spans
    several batches; rows are grouped by trajectory id and put in step order. Only
    episodes seen from their first step are recorded (``step_count == 0``): one
    already under way when recording starts — a warm-up episode of random actions, or
    one cut by a resume — is skipped whole.
    """

    def __init__(self) -> None:
        self._open: dict[int, list[TensorDictBase]] = {}

    def add(self, batch: TensorDictBase) -> list[TensorDictBase]:
        """Record a flat batch ``[B]``; returns the episodes it finished, each ``[T]``."""
        batch = batch.select(*EPISODE_KEYS, TRAJ_IDS, ("next", "done"), strict=False)
        ids = batch.get(TRAJ_IDS).reshape(-1)
        step = batch.get("step_count").reshape(-1)
        done = batch.get(("next", "done")).reshape(-1)
        finished = []
        for traj in ids.unique().tolist():
            rows = batch[ids == traj]
            rows_step = step[ids == traj]
            if traj not in self._open:
                if not (rows_step == 0).any():
                    continue
                self._open[traj] = []
            self._open[traj].append(rows.select(*EPISODE_KEYS, strict=False))
            if done[ids == traj].any():
                parts = torch.cat(self._open.pop(traj))
                order = parts.get("step_count").reshape(-1).argsort()
                finished.append(parts[order])
        return finished
