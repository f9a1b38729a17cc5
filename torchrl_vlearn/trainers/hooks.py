"""Trainer hooks of :class:`~torchrl_vlearn.trainers.VLearnTrainer`, usable on their own.

- :class:`RandomActionLogProb` (with :mod:`torchrl_vlearn.data`) gives the random warm-up
  transitions of a collector's ``init_random_frames`` their real behaviour density
  (SPEC §6): TorchRL leaves the policy outputs of those steps zero-filled.
- :class:`TransitionReplayBuffer` stores collected batches as single transitions.
- :class:`VLearnOptimizationStepper` runs one Vlearn update: loss, priorities, backward,
  gradient clipping per parameter group, optimizer step.
"""

from __future__ import annotations

from collections.abc import Iterable

import torch
from tensordict import TensorDict, TensorDictBase
from tensordict.utils import NestedKey
from torch import Tensor, nn
from torchrl_vlearn.data import random_action_mask, uniform_log_prob
from torchrl.trainers.trainers import (
    OptimizationStepper,
    ReplayBufferTrainer,
    Trainer,
    TrainerHookBase,
)

__all__ = [
    "RandomActionLogProb",
    "TransitionReplayBuffer",
    "VLearnOptimizationStepper",
    "random_action_mask",
    "uniform_log_prob",
]


class RandomActionLogProb(TrainerHookBase):
    """Writes the uniform behaviour density into random warm-up transitions (``batch_process``).

    Transitions found by :func:`random_action_mask` get ``log_prob`` at ``log_prob_key``;
    the others keep the log-prob the actor stored. The batch is changed in place and
    returned, so the replay buffer, registered after this hook, stores the fixed values.

    Args:
        log_prob (float): the behaviour log-density of a random action, usually
            :func:`uniform_log_prob` of the action spec.

    Keyword Args:
        log_prob_key (NestedKey, optional): the stored behaviour log-prob. Defaults to
            ``"action_log_prob"``.
        scale_key (NestedKey, optional): the actor's scale entry. Defaults to ``"scale"``.

    Examples:
        >>> hook = RandomActionLogProb(-2.0)
        >>> batch = TensorDict(
        ...     scale=torch.tensor([[0.0], [0.5]]), action_log_prob=torch.tensor([0.0, -1.3]),
        ...     batch_size=[2])
        >>> [round(x, 2) for x in hook(batch)["action_log_prob"].tolist()]
        [-2.0, -1.3]
    """

    def __init__(
        self,
        log_prob: float,
        *,
        log_prob_key: NestedKey = "action_log_prob",
        scale_key: NestedKey = "scale",
    ) -> None:
        self.log_prob = float(log_prob)
        self.log_prob_key = log_prob_key
        self.scale_key = scale_key
        self.random_transitions = 0  # counted for logging and tests

    def __call__(self, batch: TensorDictBase) -> TensorDictBase:
        mask = random_action_mask(batch, self.scale_key)
        stored = batch.get(self.log_prob_key, None)
        if stored is None:
            raise KeyError(
                f"The collected batch has no behaviour log-prob at {self.log_prob_key!r}. "
                "Collect with ProbabilisticActor(..., return_log_prob=True)."
            )
        fill = torch.full_like(stored, self.log_prob)
        batch.set(self.log_prob_key, torch.where(mask, fill, stored))
        self.random_transitions += int(mask.sum())
        return batch

    def state_dict(self) -> dict:
        return {"random_transitions": self.random_transitions}

    def load_state_dict(self, state_dict: dict) -> None:
        self.random_transitions = state_dict.get("random_transitions", 0)

    def register(self, trainer: Trainer, name: str = "random_action_log_prob") -> None:
        trainer.register_op("batch_process", self)
        trainer.register_module(name, self)


class TransitionReplayBuffer(ReplayBufferTrainer):
    """Replay-buffer hook that stores every collected batch as flat transitions.

    :class:`~torchrl.trainers.ReplayBufferTrainer` with ``flatten_tensordicts=True`` marks
    ``("next", "truncated")[..., -1]`` as ``True`` before flattening; on a ``[T]`` batch
    whose flag has shape ``[T, 1]`` that indexes the feature dimension and truncates every
    transition. Vlearn uses 1-step targets and bootstraps through truncation, so nothing
    needs marking: this hook only drops padded steps (``("collector", "mask")``) and
    flattens. Samples are moved to ``device`` if given.
    """

    def extend(self, batch: TensorDictBase) -> TensorDictBase:
        mask = batch.get(("collector", "mask"), None)
        flat = batch[mask] if mask is not None else batch.reshape(-1)
        self.replay_buffer.extend(flat)
        return batch


def _param_groups(loss_module: nn.Module, optimizer: torch.optim.Optimizer):
    """Splits the optimizer's parameters into the critic's, the actor's and the rest."""
    owners = {}
    for name in ("value_network_params", "actor_network_params"):
        params = getattr(loss_module, name, None)
        if params is not None:
            owners.update({id(p): name for p in params.values(True, True)})
    groups: dict[str, list[Tensor]] = {"critic": [], "actor": [], "other": []}
    label = {"value_network_params": "critic", "actor_network_params": "actor"}
    for group in optimizer.param_groups:
        for p in group["params"]:
            groups[label.get(owners.get(id(p)), "other")].append(p)
    return {k: v for k, v in groups.items() if v}


def _clip(
    params: Iterable[Tensor], clip_grad_norm: bool, clip_norm: float | None
) -> Tensor:
    params = [p for p in params if p.grad is not None]
    if not params:
        return torch.zeros(())
    if clip_grad_norm and clip_norm is not None:
        return nn.utils.clip_grad_norm_(params, clip_norm)
    norm = torch.linalg.vector_norm(torch.stack([p.grad.norm() for p in params]))
    if clip_norm is not None:
        nn.utils.clip_grad_value_(params, clip_norm)
    return norm


class VLearnOptimizationStepper(OptimizationStepper):
    r"""One Vlearn update: loss, replay priorities, backward, clipping per group, step.

    The loss returns ``loss_critic`` (a function of the critic parameters only) and
    ``loss_actor``, ``loss_trust_region`` (and ``loss_entropy``), functions of the actor
    parameters only: importance weights of the critic and the advantage of the actor are
    detached (SPEC §3-4). The gradient of their sum with respect to each group is
    therefore the gradient of that group's own loss, and an element-wise optimizer such as
    Adam over both groups performs the same update as one optimizer per group. What does
    couple the groups is a global gradient-norm clip; this stepper clips the critic's, the
    actor's and any other parameters **each with its own norm** (``trainer.clip_norm``, 40
    by SPEC §4), which makes one optimizer over ``loss.parameters()`` equivalent to the
    recipe's two. Both groups see the same minibatch and the same forward pass, so the
    SPEC's "critic step first" has nothing to order.

    Per-sample ``td_error`` written by the loss is sent to the replay buffer (PER) before
    the backward pass, by ``update_priority`` when one is given.

    Keyword Args:
        update_priority (callable, optional): called with the sampled batch after the loss
            wrote ``td_error`` into it; e.g. ``TransitionReplayBuffer.update_priority``.
            Defaults to ``None``.

    Returns:
        :meth:`step` returns the detached loss output with ``grad_norm_critic`` and
        ``grad_norm_actor`` (before clipping) added.
    """

    updates_replay_priority = True

    def __init__(self, *, update_priority=None) -> None:
        self.update_priority = update_priority
        self._groups = None

    def step(self, trainer: Trainer, sub_batch: TensorDictBase) -> TensorDictBase:
        losses = trainer.compute_loss(sub_batch)
        if self.update_priority is not None:
            self.update_priority(sub_batch)
        if trainer.optimizer is None:
            raise RuntimeError(
                "VLearnOptimizationStepper needs trainer.optimizer; pass optimizer= to "
                "VLearnTrainer (e.g. torch.optim.Adam(loss.parameters(), lr=3e-4))."
            )
        total = sum(v for k, v in losses.items() if k.startswith("loss_"))
        total.backward()
        if self._groups is None:
            self._groups = _param_groups(trainer.loss_module, trainer.optimizer)
        norms = {
            f"grad_norm_{name}": _clip(
                params, trainer.clip_grad_norm, trainer.clip_norm
            )
            for name, params in self._groups.items()
        }
        trainer.optimizer.step()
        trainer.optimizer.zero_grad(set_to_none=True)
        out = losses.detach()
        out.update(TensorDict(norms, batch_size=[]).detach())
        return out

    def load_state_dict(self, state_dict: dict) -> None:
        self._groups = None
