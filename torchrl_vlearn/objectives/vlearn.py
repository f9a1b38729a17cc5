"""The Vlearn objective as a TorchRL :class:`~torchrl.objectives.LossModule`."""

from __future__ import annotations

from dataclasses import dataclass

import torch
from tensordict import TensorDict, TensorDictBase, TensorDictParams
from tensordict.nn import ProbabilisticTensorDictSequential, TensorDictModule
from tensordict.utils import NestedKey
from torch import Tensor
from torch.distributions import Distribution
from torchrl.objectives.common import LossModule
from torchrl.objectives.utils import (
    _vmap_func,
    dispatch_value_estimator,
    distance_loss,
    ValueEstimators,
)

from torchrl_vlearn.objectives._checks import (
    _as_tuple,
    _check_batch,
    _check_ensemble_reductions,
    _check_estimators,
    _check_options,
    _check_projection,
    _gaussian_of,
)
from torchrl_vlearn.objectives._diagnostics import DIAGNOSTICS, loss_diagnostics
from torchrl_vlearn.objectives._targets import (
    _NEEDS_TARGET_VALUE,
    _TARGETS,
    _reduce_ensemble,
    importance_weights,
    off_policy_lambda_return,
    retrace_advantage,
)
from torchrl_vlearn.modules import gaussian_entropy
from torchrl_vlearn.modules.ensemble import stacked_forward

__all__ = ["VLearnLoss"]


class VLearnLoss(LossModule):
    r"""State-value actor-critic loss with importance weights and a trust region.

    Vlearn (Otto et al., ICLR 2025) learns only a state-value critic :math:`V(s)` from
    replayed transitions, weighting each squared Bellman error by the truncated
    importance weight of the stored action, and updates a Gaussian policy by an
    importance-weighted policy gradient through a differentiable trust-region projection
    (TRPL). With :math:`\tilde\pi` the projection of the current policy
    :math:`\pi_\theta` onto the trust region around the old policy :math:`\pi_{old}`,
    and :math:`b` the behaviour policy (SPEC §2–4):

    .. math::
        \bar\rho &= \min\big(\exp(\log\tilde\pi(a|s) - \log b(a|s)),
            \epsilon_\rho\big) \\
        y &= r + \gamma (1 - \text{terminated}) \min_i \bar V_i(s') \\
        \mathcal{L}_V &= \sum_i \frac{1}{K}\sum_k
            \bar\rho_k \big(V_i(s_k) - y_k\big)^2 \\
        \hat A &= r + \gamma (1 - \text{terminated}) \min_i V_i(s') - \min_i V_i(s) \\
        \mathcal{L}_\pi &= -\frac{1}{K}\sum_k \rho_k \hat A_k \\
        \mathcal{L}_{TR} &= \frac{\alpha_{TR}}{K}
            \sum_k d\big(\pi_\theta, \mathrm{sg}(\tilde\pi)\big)

    :math:`\bar\rho` is detached, :math:`\rho` carries the gradient through the
    projection, :math:`\hat A` uses the online critics without gradient, and critic and
    actor see the same minibatch. The old policy is the target copy of the actor's
    parameters (``target_actor_network_params``) and the target critics are
    ``target_value_network_params``: ``SoftUpdate(loss, tau=5e-3)`` moves both at one
    rate (SPEC §2); :class:`~torchrl_vlearn.objectives.VLearnTargetUpdate` gives the old
    policy a rate of its own (``tau_pi``) or a hard copy every K updates.

    .. note::
        ``loss_actor`` is :math:`\mathcal{L}_\pi` only; the SPEC's actor objective is
        ``loss_actor + loss_trust_region`` (+ ``loss_entropy``), kept apart so each term
        can be logged. Summing every ``loss_*`` entry, as TorchRL trainers do, gives the
        full objective.

    .. note::
        For :class:`~torchrl.modules.TanhNormal` the projection acts on the pre-squash
        Gaussian (KL is invariant under the bijection), and the ratio scores the stored
        action with the ``TanhNormal`` built from the projected parameters. ``entropy``
        (and the entropy bonus) is then that of the pre-squash Gaussian, which has a
        closed form.

    Args:
        actor_network (ProbabilisticActor): a Gaussian policy: ``IndependentNormal``,
            ``TanhNormal`` (without ``tanh_loc``) or ``MultivariateNormal`` over
            ``scale_tril``.
        value_network (TensorDictModule): writes the state value at ``state_value``. It
            is copied ``num_value_nets`` times with fresh initialisations, as a vmapped
            ensemble.

    Keyword Args:
        projection (TRPLProjection, optional): the trust-region projection of the
            current policy onto the old one. ``None`` uses the current policy
            unprojected and no trust region loss (an ablation). Defaults to ``None``.
        num_value_nets (int, optional): :math:`N`, critics in the ensemble. Defaults to
            ``2``.
        critic_loss (str, optional): ``"wis"`` (Vlearn), ``"vtrace"`` (1-step V-trace,
            regressing on :math:`\min_i\bar V_i(s) + \bar\rho(y - \min_i\bar V_i(s))`)
            or ``"none"`` (:math:`\rho \equiv 1`). Defaults to ``"wis"``.
        ratio_clip (float, optional): :math:`\epsilon_\rho`. Defaults to ``1.0``.
        trust_region_coef (float, optional): :math:`\alpha_{TR}`. Defaults to ``1.0``.
        advantage_normalization (bool, optional): standardise :math:`\hat A` over the
            batch. Defaults to ``False``.
        advantage_centering (bool, optional): subtract the batch mean of :math:`\hat A`
            (a constant baseline) without dividing by its standard deviation, so the
            actor's step keeps its scale against the trust-region term. With truncated
            weights a negative mean advantage is not harmless: it lowers
            :math:`\min(\tilde\pi/b, \epsilon_\rho)` of every replayed action and
            moves the policy away from its data. ``advantage_normalization`` centres as
            well. Defaults to ``False``.
        advantage_lambda (float, optional): :math:`\lambda` of the actor's advantage.
            ``0`` is the paper's one-step :math:`\hat A = r + \gamma V(s') - V(s)`, on
            batches of any shape. In :math:`(0, 1]` the advantage sums the TD errors of
            the later steps of a replayed slice through truncated traces
            :math:`\min(1, \tilde\pi/b)` (off-policy GAE,
            :func:`~torchrl_vlearn.objectives.retrace_advantage`); the batch must then
            be trajectory slices, ``[num_slices, time]`` with time last, as
            ``SliceSampler(..., output_layout="batch_time")`` samples them. The critic
            keeps its one-step target. Defaults to ``0.0``.
        critic_lambda (float, optional): :math:`\lambda` of the critic's target. ``0``
            is the paper's one-step :math:`y` (SPEC §3). In :math:`(0, 1]` the target
            is the off-policy :math:`\lambda`-return along replayed slices, the later
            steps' TD errors of the target critics weighted as V-trace weights them
            (:func:`~torchrl_vlearn.objectives.off_policy_lambda_return`); the batch
            must be trajectory slices, as for ``advantage_lambda``. Only with
            ``critic_loss="wis"``. Defaults to ``0.0``.
        ensemble_reduction (str, optional): how the critic ensemble's values combine in
            the targets and (unless ``advantage_ensemble_reduction`` is given) the
            advantage: ``"min"`` (SPEC §3, pessimistic) or
            ``"mean"``. With small rewards and :math:`\gamma` near 1, the min's downward
            bias compounds through bootstrapping (a fixed point near
            :math:`-\gamma\delta/(2(1-\gamma))` for a twin spread
            :math:`\delta = |V_1 - V_2|`, since their min is their mean less
            :math:`\delta/2`); the mean has no such bias. ``"pessimistic"``: the mean
            less ``ensemble_pessimism`` times the ensemble's (population) standard
            deviation, which for two critics runs from the mean (0) to the min (1).
            Defaults to ``"min"``.
        ensemble_pessimism (float, optional): :math:`\beta` of the
            ``"pessimistic"`` reduction, :math:`\bar V - \beta\,\sigma_V`; required
            where either reduction is ``"pessimistic"`` and rejected otherwise. Kept
            as the buffer ``ensemble_pessimism`` (saved in the ``state_dict``), which
            may be changed during training, e.g. by
            :class:`~torchrl_vlearn.objectives.AdaptivePessimism`. Defaults to
            ``None``.
        advantage_ensemble_reduction (str, optional): the reduction of the actor's
            advantage, if it is to differ from the critic target's
            (``ensemble_reduction``): e.g. ``"mean"`` here with ``"min"`` there keeps
            the critic's target pessimistic while the actor's advantage loses the min's
            spread-dependent term :math:`\delta(s)/2 - \gamma\delta(s')/2`. Defaults
            to ``None`` (the same as ``ensemble_reduction``).
        policy_gradient (str, optional): the actor's estimator. ``"ratio"`` (SPEC §4)
            differentiates :math:`\rho = \min(\tilde\pi/b, \epsilon_\rho)`, so a
            truncated sample gives no gradient. ``"truncated_score"`` (IMPALA's form) uses
            :math:`\bar\rho\,\nabla\log\tilde\pi(a|s)\,\hat A`: the same value and
            the same gradient where :math:`\rho < \epsilon_\rho`, and a gradient of
            weight :math:`\epsilon_\rho` where the ratio is truncated (the trust
            region, not the truncation, then limits the step). ``"dual_clip"`` (the
            pessimism of dual-clip PPO) truncates the ratio at :math:`\epsilon_\rho`
            where :math:`\hat A \ge 0`, as ``"ratio"`` does, but at ``dual_clip`` where
            :math:`\hat A < 0`: a sample the projected policy already prefers to the
            behaviour policy (:math:`\rho > \epsilon_\rho`) still has its probability
            pushed down when its advantage is negative, and no sample is pushed up
            past the truncation. Defaults to ``"ratio"``.
        dual_clip (float, optional): the truncation of the ratio for negative
            advantages under ``policy_gradient="dual_clip"``, :math:`\ge\epsilon_\rho`
            (equal: the ``"ratio"`` estimator). Unused by the other estimators.
            Defaults to ``3.0``.
        entropy_coef (float, optional): weight of the bonus ``loss_entropy`` :math:`=
            -c\,H(\tilde\pi)`; the entry exists only if positive. Defaults to ``0.0``.
        loss_function (str, optional): ``"l2"``, ``"l1"`` or ``"smooth_l1"`` for the
            critic. Defaults to ``"l2"``.
        reduction (str, optional): ``"mean"``, ``"sum"`` or ``"none"`` (losses keep the
            batch shape; diagnostics stay scalars). Defaults to ``"mean"``.
        deactivate_vmap (bool, optional): run the ensemble in a Python loop instead of
            :func:`torch.vmap` (and instead of ``stacked_ensemble``). Defaults to
            ``False``.
        stacked_ensemble (bool, optional): evaluate the critic ensemble by batched
            matmuls over the stacked parameters (one ``baddbmm`` per linear layer,
            :func:`~torchrl_vlearn.modules.stacked_forward`) where the value network is
            built only of linear and LayerNorm layers, elementwise activations and
            residual blocks; otherwise, or with ``False``, by :func:`torch.vmap` over a
            functional call, as TorchRL's losses do. Same values and gradients up to
            rounding; on a CPU at batch 256 it takes about 40% off the critics'
            forward time. An attribute of the same name switches it later. Defaults to
            ``True``.
        use_prioritized_weights (bool or str, optional): weight the reduction by
            ``priority_weight`` when present (``"auto"`` or ``True``). Defaults to
            ``"auto"``.
        check_inputs (bool, optional): check that rewards and behaviour log-probs are
            finite. The check syncs with the device, so it is skipped under
            :func:`torch.compile`; turn it off for eager GPU speed. Defaults to
            ``True``.

    Returns:
        :meth:`forward` returns a batch-less TensorDict with ``loss_critic``,
        ``loss_actor``, ``loss_trust_region`` (and ``loss_entropy``), and the detached
        diagnostics listed in :attr:`out_keys` (``entropy_bound_active``, the share of
        states the projection's entropy control holds at its bound, only with entropy
        control). It writes the per-sample ``td_error`` into the input batch.

    Raises:
        TypeError: if the actor is not a ProbabilisticActor over a supported Gaussian.
        ValueError: for an unknown ``critic_loss``, ``loss_function``, ``reduction``,
            ensemble reduction or ``policy_gradient``; a non-positive ``ratio_clip``; a
            ``dual_clip`` below it; a :math:`\lambda` outside :math:`[0, 1]`;
            ``critic_lambda`` with a ``critic_loss`` other than ``"wis"``;
            ``ensemble_pessimism`` given without a ``"pessimistic"`` reduction or missing
            with one; or a projection of the wrong covariance type. Each message names
            the option and the fix. From :meth:`forward`: a batch that is not
            ``[num_slices, time]`` where a :math:`\lambda` option needs slices, or has
            non-finite rewards or log-probs.
        KeyError: from :meth:`forward`, a batch missing an entry the loss reads (for
            the behaviour log-prob the message names
            ``ProbabilisticActor(..., return_log_prob=True)``).

    Examples:
        >>> import torch
        >>> from tensordict import TensorDict
        >>> from tensordict.nn import NormalParamExtractor, TensorDictModule
        >>> from torchrl.modules import IndependentNormal, MLP, ProbabilisticActor
        >>> from torchrl.modules import ValueOperator
        >>> from torchrl.objectives import SoftUpdate
        >>> from torchrl_vlearn.objectives import VLearnLoss
        >>> torch.manual_seed(0)  # doctest: +ELLIPSIS
        <torch._C.Generator object at ...>
        >>> actor = ProbabilisticActor(
        ...     TensorDictModule(
        ...         torch.nn.Sequential(MLP(in_features=3, out_features=4),
        ...                             NormalParamExtractor()),
        ...         in_keys=["observation"], out_keys=["loc", "scale"]),
        ...     in_keys=["loc", "scale"], distribution_class=IndependentNormal,
        ...     return_log_prob=True)
        >>> critic = ValueOperator(MLP(in_features=3, out_features=1),
        ...                        in_keys=["observation"])
        >>> loss = VLearnLoss(actor, critic)
        >>> loss.make_value_estimator(gamma=0.99)  # doctest: +ELLIPSIS
        VLearnLoss(...)
        >>> batch = actor(TensorDict(observation=torch.randn(8, 3), batch_size=[8]))
        >>> batch["next"] = TensorDict(
        ...     observation=torch.randn(8, 3), reward=torch.randn(8, 1),
        ...     done=torch.zeros(8, 1, dtype=torch.bool),
        ...     terminated=torch.zeros(8, 1, dtype=torch.bool), batch_size=[8])
        >>> batch["action_log_prob"] = batch["action_log_prob"].detach()
        >>> updater = SoftUpdate(loss, tau=5e-3)  # moves V targets and pi_old
        >>> out = loss(batch)
        >>> sorted(k for k in out.keys() if k.startswith("loss_"))
        ['loss_actor', 'loss_critic', 'loss_trust_region']
        >>> out["importance_weight_mean"].item()  # on-policy data: rho = 1
        1.0
        >>> batch["td_error"].shape
        torch.Size([8])
        >>> optim = torch.optim.Adam(loss.parameters(), lr=3e-4)
        >>> sum(v for k, v in out.items() if k.startswith("loss_")).backward()
        >>> optim.step(); updater.step()
    """

    @dataclass
    class _AcceptedKeys:
        """Entries read from or written to the batch; change them with :meth:`set_keys`.

        Attributes:
            action (NestedKey): the stored action. Adopted from the actor; defaults to
                ``"action"``.
            behaviour_log_prob (NestedKey): :math:`\\log b(a|s)`, written at collection
                time by ``ProbabilisticActor(..., return_log_prob=True)``. Adopted from
                the actor; defaults to ``"action_log_prob"``.
            value (NestedKey): where the value network writes :math:`V(s)`. Defaults to
                ``"state_value"``.
            reward (NestedKey): the reward, under ``"next"``. Defaults to ``"reward"``.
            done (NestedKey): the done flag, under ``"next"``. Defaults to ``"done"``.
            terminated (NestedKey): the flag that stops bootstrapping, under ``"next"``.
                Defaults to ``"terminated"``.
            priority (NestedKey): where the per-sample TD error is written for
                prioritized replay. Defaults to ``"td_error"``.
            priority_weight (NestedKey): the importance weights of prioritized replay.
                Defaults to ``"priority_weight"``.
            loc (NestedKey): where the actor writes its mean. Adopted from the actor;
                defaults to ``"loc"``.
            scale (NestedKey): where the actor writes its std (or Cholesky factor).
                Adopted from the actor; defaults to ``"scale"``.
            old_loc, old_scale, proj_loc, proj_scale (NestedKey): the old and projected
                parameters in the output of :meth:`policy_params`, never in the batch.
                Default to ``"old_loc"``, ``"old_scale"``, ``"proj_loc"``,
                ``"proj_scale"`` (``"old_scale_tril"``, ``"proj_scale_tril"`` for a full
                covariance).
            proj_log_prob (NestedKey): :math:`\\log\\tilde\\pi(a|s)` in the output of
                :meth:`policy_params`. Defaults to ``"proj_log_prob"``.
        """

        action: NestedKey = "action"
        behaviour_log_prob: NestedKey = "action_log_prob"
        value: NestedKey = "state_value"
        reward: NestedKey = "reward"
        done: NestedKey = "done"
        terminated: NestedKey = "terminated"
        priority: NestedKey = "td_error"
        priority_weight: NestedKey = "priority_weight"
        loc: NestedKey = "loc"
        scale: NestedKey = "scale"
        old_loc: NestedKey = "old_loc"
        old_scale: NestedKey = "old_scale"
        proj_loc: NestedKey = "proj_loc"
        proj_scale: NestedKey = "proj_scale"
        proj_log_prob: NestedKey = "proj_log_prob"

    default_keys = _AcceptedKeys
    tensor_keys: _AcceptedKeys
    default_value_estimator = ValueEstimators.TD0

    actor_network: TensorDictModule
    value_network: TensorDictModule
    actor_network_params: TensorDictParams
    value_network_params: TensorDictParams
    target_actor_network_params: TensorDictParams
    target_value_network_params: TensorDictParams

    def __init__(
        self,
        actor_network: ProbabilisticTensorDictSequential,
        value_network: TensorDictModule,
        *,
        projection: torch.nn.Module | None = None,
        num_value_nets: int = 2,
        critic_loss: str = "wis",
        ratio_clip: float = 1.0,
        trust_region_coef: float = 1.0,
        advantage_normalization: bool = False,
        advantage_centering: bool = False,
        advantage_lambda: float = 0.0,
        critic_lambda: float = 0.0,
        ensemble_reduction: str = "min",
        ensemble_pessimism: float | None = None,
        advantage_ensemble_reduction: str | None = None,
        policy_gradient: str = "ratio",
        dual_clip: float = 3.0,
        entropy_coef: float = 0.0,
        loss_function: str = "l2",
        reduction: str = "mean",
        deactivate_vmap: bool = False,
        stacked_ensemble: bool = True,
        use_prioritized_weights: str | bool = "auto",
        check_inputs: bool = True,
    ) -> None:
        self._in_keys = None
        self._out_keys = None
        dist_class, dist_kwargs, scale_kwarg, full, dist_in_keys = _gaussian_of(
            actor_network
        )
        _check_options(
            critic_loss, ratio_clip, loss_function, reduction, num_value_nets
        )
        _check_projection(projection, dist_class, full)
        if advantage_ensemble_reduction is None:
            advantage_ensemble_reduction = ensemble_reduction
        _check_ensemble_reductions(
            ensemble_reduction, advantage_ensemble_reduction, ensemble_pessimism
        )
        _check_estimators(
            policy_gradient, dual_clip, ratio_clip, critic_loss,
            advantage_lambda=advantage_lambda, critic_lambda=critic_lambda,
        )  # fmt: skip
        super().__init__()
        self.convert_to_functional(
            actor_network, "actor_network", create_target_params=True
        )
        self.convert_to_functional(
            value_network,
            "value_network",
            num_value_nets,
            create_target_params=True,
            compare_against=list(actor_network.parameters()),
        )
        self.projection = projection
        self.num_value_nets = num_value_nets
        self._critic_target = _TARGETS[critic_loss]
        self.critic_loss_type = critic_loss
        self._needs_target_value = critic_loss in _NEEDS_TARGET_VALUE
        self.ratio_clip = float(ratio_clip)
        self.register_coeff_buffer("trust_region_coef", float(trust_region_coef))
        self.register_coeff_buffer("entropy_coef", float(entropy_coef))
        self._use_entropy = entropy_coef > 0
        self.advantage_normalization = advantage_normalization
        self.advantage_centering = advantage_centering
        self.advantage_lambda = float(advantage_lambda)
        self.critic_lambda = float(critic_lambda)
        self.ensemble_reduction = ensemble_reduction
        # a buffer, not a float: it may change while training (AdaptivePessimism), a
        # compiled update reads its current value, and a checkpoint keeps it
        self.register_coeff_buffer(
            "ensemble_pessimism",
            None if ensemble_pessimism is None else float(ensemble_pessimism),
        )
        self.advantage_ensemble_reduction = advantage_ensemble_reduction
        self.policy_gradient = policy_gradient
        self.dual_clip = float(dual_clip)
        self.loss_function = loss_function
        self.reduction = reduction
        self.deactivate_vmap = deactivate_vmap
        self.stacked_ensemble = stacked_ensemble
        self._stacked_value = stacked_forward(value_network)
        self.use_prioritized_weights = use_prioritized_weights
        self.check_inputs = check_inputs
        self._dist_class, self._dist_kwargs = dist_class, dist_kwargs
        self._scale_kwarg, self._cov_type = scale_kwarg, "full" if full else "diag"
        self._make_vmap()
        suffix = "_tril" if full else ""
        self.set_keys(
            action=actor_network.dist_sample_keys[0],
            behaviour_log_prob=actor_network.log_prob_keys[0],
            loc=dist_in_keys["loc"],
            scale=dist_in_keys[scale_kwarg],
            old_scale="old_scale" + suffix,
            proj_scale="proj_scale" + suffix,
        )

    def _make_vmap(self) -> None:
        self._vmap_value = _vmap_func(
            self.value_network,
            (None, 0),
            randomness=self.vmap_randomness,
            pseudo_vmap=self.deactivate_vmap,
        )

    def make_value_estimator(self, value_type: ValueEstimators = None, **hyperparams):
        """Builds the 1-step TD(0) estimator of the targets; ``gamma`` defaults to 0.99.

        Only :attr:`ValueEstimators.TD0 <torchrl.objectives.utils.ValueEstimators.TD0>`
        is supported: Vlearn uses 1-step targets on purpose (SPEC §3). It bootstraps
        through ``("next", "truncated")`` and masks only ``("next", "terminated")``.
        """
        value_type, hp = self._prepare_value_estimator_kwargs(value_type, **hyperparams)
        if value_type is None:
            return self
        dispatch_value_estimator(
            self,
            value_type,
            supported=(ValueEstimators.TD0,),
            tensor_keys={
                "value": self.tensor_keys.value,
                "reward": self.tensor_keys.reward,
                "done": self.tensor_keys.done,
                "terminated": self.tensor_keys.terminated,
            },
            value_network=None,
            deactivate_vmap=self.deactivate_vmap,
            **hp,
        )
        return self

    def _set_in_keys(self) -> None:
        keys = self.tensor_keys
        obs = [*self.actor_network.in_keys, *self.value_network.in_keys]
        in_keys = [keys.action, keys.behaviour_log_prob, *obs]
        in_keys += [("next", key) for key in (keys.reward, keys.done, keys.terminated)]
        in_keys += [("next", key) for key in self.value_network.in_keys]
        self._in_keys = list(dict.fromkeys(in_keys))

    @property
    def in_keys(self) -> list[NestedKey]:
        if self._in_keys is None:
            self._set_in_keys()
        return self._in_keys

    @in_keys.setter
    def in_keys(self, values) -> None:
        self._in_keys = values

    @property
    def out_keys(self) -> list[str]:
        if self._out_keys is None:
            losses = ["loss_critic", "loss_actor", "loss_trust_region"]
            losses += ["loss_entropy"] if self._use_entropy else []
            controls_entropy = (
                self.projection is not None
                and self.projection.entropy_bound() is not None
            )
            entropy_bound = ["entropy_bound_active"] if controls_entropy else []
            self._out_keys = losses + list(DIAGNOSTICS) + entropy_bound
        return self._out_keys

    @out_keys.setter
    def out_keys(self, values) -> None:
        self._out_keys = values

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        """All losses and diagnostics of one minibatch; writes its ``td_error``."""
        self._check_batch(tensordict)
        policy = self.policy_params(tensordict)
        values = self.value_predictions(tensordict)
        loss_critic, critic_meta = self.critic_loss(tensordict, policy, values)
        loss_actor, actor_meta = self.actor_loss(tensordict, policy, values)
        loss_tr, _ = self.trust_region_loss(tensordict, policy)
        tensordict.set(self.tensor_keys.priority, critic_meta["td_error"])
        out = {
            "loss_critic": loss_critic,
            "loss_actor": loss_actor,
            "loss_trust_region": loss_tr,
        }
        if self._use_entropy:
            out["loss_entropy"] = self.entropy_loss(tensordict, policy)[0]
        out.update(
            self._diagnostics(tensordict, policy, values, critic_meta, actor_meta)
        )
        return TensorDict(out, batch_size=[])

    def policy_params(self, tensordict: TensorDictBase) -> TensorDictBase:
        r"""Current, old, projected Gaussian parameters; :math:`\log\tilde\pi(a|s)`.

        The actor runs once with its parameters and once, without gradient, with the old
        ones, on a selection of the batch: the batch itself is not written (``get_dist``
        would overwrite stored ``loc``/``scale``, SPEC §6).

        Returns:
            A TensorDict of the batch shape with the entries ``loc``, ``scale``,
            ``old_loc``, ``old_scale``, ``proj_loc``, ``proj_scale`` and
            ``proj_log_prob`` (as named in :attr:`tensor_keys`); all but the old ones
            carry gradient.
        """
        keys = self.tensor_keys
        gaussians = self._policy_gaussians(tensordict)
        dist = self._projected(gaussians)
        gaussians[keys.proj_log_prob] = dist.log_prob(tensordict.get(keys.action))
        return TensorDict(gaussians, batch_size=tensordict.batch_size)

    @torch.no_grad()
    def projected_dist(self, tensordict: TensorDictBase) -> Distribution:
        r"""The projected policy :math:`\tilde\pi(\cdot|s)` at the batch's states,
        without gradient: the policy every ratio scores (SPEC §2), whose mode is the
        evaluation action (SPEC §4;
        :class:`~torchrl_vlearn.modules.ProjectedMeanPolicy` acts with it)."""
        return self._projected(self._policy_gaussians(tensordict))

    def _policy_gaussians(self, tensordict: TensorDictBase) -> dict[str, Tensor]:
        keys = self.tensor_keys
        obs = tensordict.select(*self.actor_network.in_keys, strict=False)
        with self.actor_network_params.to_module(self.actor_network):
            current = self.actor_network.get_dist_params(obs.copy())
        with (
            torch.no_grad(),
            self.target_actor_network_params.to_module(self.actor_network),
        ):
            old = self.actor_network.get_dist_params(obs.copy())
        loc, scale = current.get(keys.loc), current.get(keys.scale)
        old_loc, old_scale = old.get(keys.loc), old.get(keys.scale)
        if self.projection is None:
            proj_loc, proj_scale = loc, scale
        else:
            proj_loc, proj_scale = self.projection.project(
                loc, scale, old_loc, old_scale
            )
        return {
            keys.loc: loc, keys.scale: scale, keys.old_loc: old_loc,
            keys.old_scale: old_scale, keys.proj_loc: proj_loc,
            keys.proj_scale: proj_scale,
        }  # fmt: skip

    def _projected(self, gaussians: dict[str, Tensor]) -> Distribution:
        keys = self.tensor_keys
        return self._dist_class(
            loc=gaussians[keys.proj_loc],
            **{self._scale_kwarg: gaussians[keys.proj_scale]},
            **self._dist_kwargs,
        )

    def value_predictions(
        self, tensordict: TensorDictBase, *, online_next: bool = True
    ) -> dict[str, Tensor]:
        """Ensemble values at ``s`` and ``s'``, online and target, as ``[N, *batch]``.

        Only the online values at ``s`` are computed with gradient, in a call of their
        own: a single call on the concatenation of ``s`` and ``s'`` would backpropagate
        through twice the rows. The target values at ``s`` are computed only for the
        V-trace critic, the one variant that uses them.

        Args:
            tensordict: the minibatch.
            online_next: also the online critics at ``s'``, which only the advantage
                uses; the critic loss alone (e.g. a critic-only step) does without them.

        Returns:
            ``value`` (online at ``s``, with gradient), ``next_value`` (online at
            ``s'``, if ``online_next``), ``target_next_value`` and, for
            ``critic_loss="vtrace"``, ``target_value`` (target networks at ``s``); all but
            ``value`` are detached.
        """
        in_keys = self.value_network.in_keys
        states = tensordict.select(*in_keys)
        next_states = tensordict.get("next").select(*in_keys)
        values = {"value": self._ensemble(states, self.value_network_params)}
        with torch.no_grad():
            target = self.target_value_network_params.data
            if online_next and not self._uses_stacked_ensemble():
                # Online and target critics at s' in one vmapped call: stacking the 2N
                # parameter sets costs less than a second call (stacked matmuls need
                # neither, so they make two calls and copy nothing).
                both = self._ensemble(
                    next_states, torch.cat([self.value_network_params.data, target], 0)
                )
                n = self.num_value_nets
                values["next_value"], values["target_next_value"] = both[:n], both[n:]
            else:
                values["target_next_value"] = self._ensemble(next_states, target)
                if online_next:
                    values["next_value"] = self._ensemble(
                        next_states, self.value_network_params.data
                    )
            if self._needs_target_value:
                values["target_value"] = self._ensemble(
                    states, self.target_value_network_params
                )
        return values

    def state_values(
        self,
        tensordict: TensorDictBase,
        *,
        target: bool = False,
        combined: bool = False,
    ) -> Tensor:
        """The ensemble's :math:`V_i(s)` (or the targets' :math:`\\bar V_i(s)`), ``[N, *batch]``;
        with ``combined=True`` reduced over the ensemble as the critic's targets
        are (``ensemble_reduction``), ``[*batch]``.

        For diagnostics and evaluation, e.g. the value error against Monte-Carlo returns.
        """
        params = (
            self.target_value_network_params if target else self.value_network_params
        )
        values = self._ensemble(tensordict.select(*self.value_network.in_keys), params)
        return self._combine(values) if combined else values

    def _combine(self, values: Tensor) -> Tensor:
        """The ensemble ``[N, *batch]`` reduced as the critic's targets reduce it."""
        return _reduce_ensemble(
            self.ensemble_reduction, values, self.ensemble_pessimism
        )

    def _combine_for_advantage(self, values: Tensor) -> Tensor:
        """The ensemble ``[N, *batch]`` reduced as the actor's advantage reduces it."""
        return _reduce_ensemble(
            self.advantage_ensemble_reduction, values, self.ensemble_pessimism
        )

    def _uses_stacked_ensemble(self) -> bool:
        # The stacked function returns the network's one output; set_keys may since have
        # pointed tensor_keys.value elsewhere, and then vmap reports the missing entry.
        return (
            self.stacked_ensemble
            and not self.deactivate_vmap
            and self._stacked_value is not None
            and _as_tuple(self.value_network.out_keys[0])
            == _as_tuple(self.tensor_keys.value)
        )

    def _ensemble(self, states: TensorDictBase, params: TensorDictParams) -> Tensor:
        if self._uses_stacked_ensemble():
            value = self._stacked_value(states, params)
        else:
            value = self._vmap_value(states, params).get(self.tensor_keys.value)
        # Value heads end in a singleton feature dimension; the losses use batch shape.
        return value.squeeze(-1) if value.shape[-1] == 1 else value

    def critic_loss(
        self,
        tensordict: TensorDictBase,
        policy: TensorDictBase | None = None,
        values: dict[str, Tensor] | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        r"""The critic loss of the chosen variant, summed over the ensemble (SPEC §3).

        For ``"wis"``, :math:`\sum_i \bar\rho\,\ell(V_i(s), y)` per sample, reduced;
        :math:`y` is the off-policy :math:`\lambda`-return if ``critic_lambda > 0``.

        Args:
            tensordict: the minibatch.
            policy, values: the outputs of :meth:`policy_params` and
                :meth:`value_predictions`; computed if not given.

        Returns:
            The reduced loss and ``{"td_error", "importance_weight", "value_target"}``
            (per sample, detached).
        """
        policy = self.policy_params(tensordict) if policy is None else policy
        if values is None:
            values = self.value_predictions(tensordict, online_next=False)
        with torch.no_grad():
            weight = self._weights(tensordict, policy)
            target_next_value = self._combine(values["target_next_value"])
            y = self._bootstrap(tensordict, target_next_value)
            if self.critic_lambda > 0:
                keys = self.tensor_keys
                y = off_policy_lambda_return(
                    y,
                    target_next_value.reshape(y.shape),
                    weight,
                    self._weights(tensordict, policy, clip=1.0),
                    tensordict.get(("next", keys.done)).reshape(y.shape),
                    self.value_estimator.gamma,
                    self.critic_lambda,
                )
            target_value = values.get("target_value")
            if target_value is not None:
                target_value = self._combine(target_value)
            target, scale = self._critic_target(y, target_value, weight)
        value = values["value"]
        error = distance_loss(value, target.expand_as(value), self.loss_function)
        loss = (scale * error).sum(0)
        td_error = (value.detach() - target).abs().max(0).values
        loss = self._reduce_loss(loss, tensordict, weights=self._priority(tensordict))
        return loss, {
            "td_error": td_error,
            "importance_weight": weight,
            "value_target": y,
        }

    def actor_loss(
        self,
        tensordict: TensorDictBase,
        policy: TensorDictBase | None = None,
        values: dict[str, Tensor] | None = None,
    ) -> tuple[Tensor, dict[str, Tensor]]:
        r"""The importance-weighted policy gradient through the projection (SPEC §4).

        :math:`-\rho\hat A` per sample, reduced; the advantage comes from the online
        critics without gradient (through later steps' traces if ``advantage_lambda >
        0``), :math:`\rho` carries the gradient of :math:`\log\tilde\pi(a|s)`.

        Returns:
            The reduced loss and ``{"advantage"}`` (per sample, before normalisation).
        """
        policy = self.policy_params(tensordict) if policy is None else policy
        values = self.value_predictions(tensordict) if values is None else values
        keys = self.tensor_keys
        log_prob = policy.get(keys.proj_log_prob)
        behaviour = tensordict.get(keys.behaviour_log_prob)
        with torch.no_grad():
            next_value = self._combine_for_advantage(values["next_value"])
            advantage = self._bootstrap(tensordict, next_value)
            advantage = advantage - self._combine_for_advantage(values["value"].detach())
            if self.advantage_lambda > 0:
                done = tensordict.get(("next", keys.done)).reshape(advantage.shape)
                advantage = retrace_advantage(
                    advantage,
                    self._weights(tensordict, policy, clip=1.0),
                    done,
                    self.value_estimator.gamma,
                    self.advantage_lambda,
                )
            used = advantage
            if self.advantage_normalization or self.advantage_centering:
                used = advantage - advantage.mean()
            if self.advantage_normalization:
                used = used / advantage.std().clamp_min(1e-6)
        ratio = importance_weights(log_prob, behaviour, self.ratio_clip)
        if self.policy_gradient == "truncated_score":
            # value rho_bar, gradient rho_bar * grad log pi~: truncated samples still pull
            ratio = ratio.detach() * torch.exp(log_prob - log_prob.detach())
        elif self.policy_gradient == "dual_clip":
            # pessimistic: a bad action the policy already favours is still pushed down
            negative = importance_weights(log_prob, behaviour, self.dual_clip)
            ratio = torch.where(used < 0, negative, ratio)
        loss = self._reduce_loss(
            -ratio * used, tensordict, weights=self._priority(tensordict)
        )
        return loss, {"advantage": advantage}

    def trust_region_loss(
        self, tensordict: TensorDictBase, policy: TensorDictBase | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        r"""Trust-region loss :math:`\alpha_{TR} d(\pi_\theta, \mathrm{sg}(\tilde\pi))`.

        Per sample, reduced (SPEC §4).

        :math:`d` is the projection's own mean + covariance distance. Without a
        projection the loss is zero (and has no gradient).
        """
        policy = self.policy_params(tensordict) if policy is None else policy
        keys = self.tensor_keys
        loc, scale = policy.get(keys.loc), policy.get(keys.scale)
        if self.projection is None:
            distance = torch.zeros(loc.shape[:-1], dtype=loc.dtype, device=loc.device)
        else:
            mean_part, cov_part = self.projection.trust_region_distance(
                loc,
                scale,
                policy.get(keys.proj_loc).detach(),
                policy.get(keys.proj_scale).detach(),
            )
            distance = mean_part + cov_part
        loss = self.trust_region_coef * distance
        loss = self._reduce_loss(loss, tensordict, weights=self._priority(tensordict))
        return loss, {"distance": distance.detach()}

    def entropy_loss(
        self, tensordict: TensorDictBase, policy: TensorDictBase | None = None
    ) -> tuple[Tensor, dict[str, Tensor]]:
        r"""The entropy bonus :math:`-c\,H(\tilde\pi)` per sample, reduced."""
        policy = self.policy_params(tensordict) if policy is None else policy
        keys = self.tensor_keys
        entropy = gaussian_entropy(policy.get(keys.proj_scale), self._cov_type)
        loss = -self.entropy_coef * entropy
        loss = self._reduce_loss(loss, tensordict, weights=self._priority(tensordict))
        return loss, {"entropy": entropy.detach()}

    def _weights(
        self, tensordict: TensorDictBase, policy: TensorDictBase, clip: float | None = None
    ) -> Tensor:
        """``min(clip, π̃/b)`` without gradient: ρ̄ at ``ratio_clip`` (the default), or
        Retrace's traces ``c`` at ``clip=1`` for the λ estimates."""
        return importance_weights(
            policy.get(self.tensor_keys.proj_log_prob).detach(),
            tensordict.get(self.tensor_keys.behaviour_log_prob),
            self.ratio_clip if clip is None else clip,
        )

    def _bootstrap(self, tensordict: TensorDictBase, next_value: Tensor) -> Tensor:
        """``r + gamma (1 - terminated) V(s')`` through the TD(0) estimator."""
        reward = tensordict.get(("next", self.tensor_keys.reward))
        next_value = next_value.reshape(reward.shape)
        target = self.value_estimator.value_estimate(tensordict, next_value=next_value)
        return target.reshape(next_value.shape[: tensordict.batch_dims])

    def _priority(self, tensordict: TensorDictBase) -> Tensor | None:
        weights = self._maybe_get_priority_weight(tensordict)
        return None if weights is None else weights.reshape(tensordict.shape)

    @torch.no_grad()
    def _diagnostics(
        self, tensordict, policy, values, critic_meta, actor_meta
    ) -> dict[str, Tensor]:
        return loss_diagnostics(
            policy,
            values,
            critic_meta,
            actor_meta,
            tensordict.get(self.tensor_keys.behaviour_log_prob),
            keys=self.tensor_keys,
            cov_type=self._cov_type,
            ratio_clip=self.ratio_clip,
            projection=self.projection,
        )

    def _check_batch(self, tensordict: TensorDictBase) -> None:
        """Structural checks (always; they compile), value checks (eager, opt-out)."""
        name = self._slice_option
        _check_batch(
            tensordict,
            self.tensor_keys,
            self.value_network.in_keys,
            slice_option=None if name is None else (name, getattr(self, name)),
            check_values=self.check_inputs and not torch.compiler.is_compiling(),
        )

    @property
    def _slice_option(self) -> str | None:
        """The name of the λ option that needs trajectory slices, or ``None``."""
        for name in ("advantage_lambda", "critic_lambda"):
            if getattr(self, name) > 0:
                return name
        return None
