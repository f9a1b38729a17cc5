"""VLearnTrainer, its hooks and its hydra configs (issue 6)."""

from __future__ import annotations

import csv
import dataclasses
import inspect
import math
import os
from pathlib import Path
from types import SimpleNamespace

os.environ.setdefault("MUJOCO_GL", "egl")

import hydra
import pytest
import torch
from hydra import compose, initialize_config_dir
from hydra.core.config_store import ConfigStore
from tensordict import TensorDict
from torchrl.data import Bounded, Unbounded
from torchrl.objectives import SoftUpdate

import torchrl_vlearn.trainers  # noqa: F401  (registers the configs)
from conftest import make_actor, make_batch, make_critic
from torchrl_vlearn.modules import TRPLProjection
from torchrl_vlearn.objectives import VLearnLoss
from torchrl_vlearn.trainers import (
    RandomActionLogProb,
    TRPLProjectionConfig,
    VLearnLossConfig,
    random_action_mask,
    uniform_log_prob,
    VLearnOptimizationStepper,
    VLearnTrainer,
)

pytest.importorskip("dm_control")

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "vlearn_trainer"
WARMUP, FRAMES, PER_BATCH = 100, 300, 100


def _compose(tmp_path, *overrides: str):
    """The example config, shrunk: 300 frames, learning after 100, tiny networks."""
    small = [
        f"collector.total_frames={FRAMES}",
        f"collector.frames_per_batch={PER_BATCH}",
        f"collector.init_random_frames={WARMUP}",
        f"replay_buffer.storage.max_size={FRAMES}",
        "replay_buffer.batch_size=32",
        "trainer.optim_steps_per_batch=4",
        "networks.policy_network.num_cells=[16]",
        "networks.value_network.num_cells=[16]",
        "trainer.progress_bar=false",
        "trainer.log_interval=0",
        f"logger.log_dir={tmp_path}",
        "logger.exp_name=run",
    ]
    with initialize_config_dir(config_dir=str(EXAMPLE), version_base="1.3"):
        return compose("config", overrides=small + list(overrides))


def _read_scalars(log_dir: Path, name: str) -> list[float]:
    path = log_dir / "run" / "scalars" / f"{name}.csv"
    with path.open() as f:
        return [float(row[1]) for row in csv.reader(f)]


@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    """One short training run on cartpole-swingup, with its state before training."""
    tmp_path = tmp_path_factory.mktemp("vlearn")
    torch.manual_seed(0)
    trainer = hydra.utils.instantiate(_compose(tmp_path).trainer)
    loss = trainer.loss_module
    before = TensorDict(
        critic=loss.value_network_params.clone(),
        actor=loss.actor_network_params.clone(),
        target_critic=loss.target_value_network_params.clone(),
        old_actor=loss.target_actor_network_params.clone(),
    )
    trainer.train()
    return trainer, before, tmp_path


class TestVLearnConfigs:
    def test_configs_registered_in_torchrl_groups(self):
        repo = ConfigStore.instance().repo
        assert "vlearn.yaml" in repo["loss"]
        assert "vlearn.yaml" in repo["trainer"]
        assert "trpl.yaml" in repo["projection"]
        assert "sac.yaml" in repo["loss"]  # TorchRL's own, composed alongside

    @pytest.mark.parametrize(
        "config, target",
        [(VLearnLossConfig, VLearnLoss), (TRPLProjectionConfig, TRPLProjection)],
        ids=["loss", "projection"],
    )
    def test_configs_have_a_field_for_every_keyword(self, config, target):
        keywords = set(inspect.signature(target.__init__).parameters) - {"self"}
        fields = {f.name for f in dataclasses.fields(config)}
        assert keywords - fields == set()

    def test_configs_compose_and_instantiate(self, tmp_path):
        cfg = _compose(tmp_path)
        assert cfg.loss._target_.endswith("_make_vlearn_loss")
        assert cfg.trainer._target_.endswith("_make_vlearn_trainer")
        trainer = hydra.utils.instantiate(cfg.trainer)
        try:
            loss = trainer.loss_module
            assert isinstance(trainer, VLearnTrainer)
            assert isinstance(loss, VLearnLoss)
            assert isinstance(loss.projection, TRPLProjection)
            assert loss.projection.kind == "w2" and loss.value_estimator.gamma == 0.99
            assert isinstance(trainer.target_net_updater, SoftUpdate)
            optimized = {
                id(p) for g in trainer.optimizer.param_groups for p in g["params"]
            }
            assert optimized == {id(p) for p in loss.parameters()}
            assert trainer.clip_norm == 40.0
            assert math.isclose(
                trainer.random_action_log_prob.log_prob, -math.log(2.0), rel_tol=1e-6
            )
        finally:
            trainer.shutdown()

    def test_configs_projection_null_is_the_unprojected_ablation(self, tmp_path):
        cfg = _compose(tmp_path, "loss.projection=null")
        trainer = hydra.utils.instantiate(cfg.trainer)
        try:
            assert trainer.loss_module.projection is None
        finally:
            trainer.shutdown()

    def test_configs_default_one_gradient_step_per_frame(self, tmp_path):
        cfg = _compose(tmp_path, "trainer.optim_steps_per_batch=null")
        trainer = hydra.utils.instantiate(cfg.trainer)
        try:
            assert trainer.optim_steps_per_batch == PER_BATCH
        finally:
            trainer.shutdown()


class TestVLearnTrainer:
    def test_trainer_run_changes_parameters(self, finished_run):
        trainer, before, _ = finished_run
        loss = trainer.loss_module
        after = TensorDict(
            critic=loss.value_network_params,
            actor=loss.actor_network_params,
            target_critic=loss.target_value_network_params,
            old_actor=loss.target_actor_network_params,
        )
        for group in ("critic", "actor", "target_critic", "old_actor"):
            moved = [
                (a - b).abs().max() > 0
                for a, b in zip(
                    after[group].values(True, True), before[group].values(True, True)
                )
            ]
            assert all(moved), f"{group}: some parameters did not move"

    def test_trainer_run_logs_finite_losses(self, finished_run):
        trainer, _, log_dir = finished_run
        assert trainer._optim_count == 4 * (
            FRAMES // PER_BATCH
        )  # learning from batch 1
        for name in (
            "loss_critic",
            "loss_actor",
            "loss_trust_region",
            "ess",
            "importance_weight_mean",
            "grad_norm_critic",
            "grad_norm_actor",
        ):
            values = _read_scalars(log_dir, name)
            assert len(values) == FRAMES // PER_BATCH, name
            assert all(math.isfinite(v) for v in values), name

    def test_trainer_warmup_transitions_carry_uniform_density(self, finished_run):
        trainer, _, _ = finished_run
        stored = trainer.replay_buffer[:]["action_log_prob"]
        assert len(trainer.replay_buffer) == FRAMES  # warm-up batches are stored too
        assert trainer.random_action_log_prob.random_transitions == WARMUP
        torch.testing.assert_close(
            stored[:WARMUP], torch.full((WARMUP,), -math.log(2.0))
        )
        assert bool((stored[WARMUP:] != -math.log(2.0)).all())

    def test_trainer_pushes_actor_weights_to_collector(self, finished_run):
        trainer, _, _ = finished_run
        learned = TensorDict.from_module(trainer.loss_module.actor_network)
        collected = TensorDict.from_module(trainer.collector.policy)
        for a, b in zip(learned.values(True, True), collected.values(True, True)):
            torch.testing.assert_close(a.data, b.data)

    def test_trainer_prioritized_buffer_updates_priorities(self, tmp_path):
        torch.manual_seed(0)
        cfg = _compose(
            tmp_path,
            "sampler@replay_buffer.sampler=prioritized",
            f"replay_buffer.sampler.max_capacity={FRAMES}",
            "replay_buffer.sampler.alpha=0.6",
            "replay_buffer.sampler.beta=0.4",
            "replay_buffer.sampler.eps=1e-8",
            "replay_buffer.sampler.reduction=max",
        )
        trainer = hydra.utils.instantiate(cfg.trainer)
        trainer.train()
        sampler = trainer.replay_buffer.sampler
        priorities = torch.tensor([sampler._sum_tree[i] for i in range(FRAMES)])
        # Extended transitions enter at the maximum priority; updated ones get |td_error|.
        assert priorities.unique().numel() > 10
        assert bool((priorities > 0).all())
        assert all(math.isfinite(v) for v in _read_scalars(tmp_path, "loss_critic"))

    def test_trainer_rejects_other_losses(self):
        with pytest.raises(TypeError, match="VLearnTrainer trains a VLearnLoss"):
            VLearnTrainer(
                collector=None,
                total_frames=1,
                loss_module=torch.nn.Linear(1, 1),
                optimizer=None,
                replay_buffer=None,
                target_net_updater=None,
            )

    def test_trainer_requires_components(self):
        loss = VLearnLoss(make_actor(), make_critic())
        with pytest.raises(ValueError, match="needs optimizer, replay_buffer"):
            VLearnTrainer(
                collector=None,
                total_frames=1,
                loss_module=loss,
                optimizer=None,
                replay_buffer=None,
                target_net_updater=SoftUpdate(loss, tau=0.1),
            )


class TestWarmupHooks:
    def test_uniform_log_prob_of_box(self):
        spec = Bounded(torch.tensor([-1.0, 0.0]), torch.tensor([1.0, 4.0]), shape=(2,))
        assert math.isclose(
            uniform_log_prob(spec), -math.log(2.0) - math.log(4.0), rel_tol=1e-6
        )

    def test_uniform_log_prob_rejects_unbounded(self):
        with pytest.raises(ValueError, match="bounded action spec"):
            uniform_log_prob(Unbounded(shape=(2,)))

    def test_random_action_mask_needs_scale(self):
        with pytest.raises(KeyError, match="no 'scale'"):
            random_action_mask(TensorDict(loc=torch.zeros(3, 1), batch_size=[3]))

    def test_random_action_log_prob_fills_only_random_steps(self):
        scale = torch.ones(2, 3, 2, 2)  # [envs, time, full-covariance factor]
        scale[0, :2] = 0
        batch = TensorDict(
            scale_tril=scale,
            action_log_prob=torch.full((2, 3), -0.5),
            batch_size=[2, 3],
        )
        RandomActionLogProb(-3.0, scale_key="scale_tril")(batch)
        expected = torch.tensor([[-3.0, -3.0, -0.5], [-0.5, -0.5, -0.5]])
        torch.testing.assert_close(batch["action_log_prob"], expected)

    def test_random_action_log_prob_needs_log_prob(self):
        batch = TensorDict(scale=torch.zeros(3, 1), batch_size=[3])
        with pytest.raises(KeyError, match="return_log_prob=True"):
            RandomActionLogProb(-1.0)(batch)


class TestVLearnOptimizationStepper:
    def test_stepper_clips_critic_and_actor_separately(self):
        torch.manual_seed(0)
        actor = make_actor()
        loss = VLearnLoss(actor, make_critic())
        SoftUpdate(loss, tau=5e-3)  # targets are the trainer's job; silences TorchRL
        batch = make_batch(actor)
        optimizer = torch.optim.SGD(loss.parameters(), lr=1.0)
        trainer = SimpleNamespace(
            compute_loss=loss,
            optimizer=optimizer,
            loss_module=loss,
            clip_grad_norm=True,
            clip_norm=1e-3,
        )
        params = loss.parameters
        before = [p.detach().clone() for p in params()]
        out = VLearnOptimizationStepper().step(trainer, batch)
        assert (
            float(out["grad_norm_critic"]) > 1e-3
            and float(out["grad_norm_actor"]) > 1e-3
        )
        # SGD with lr=1 moves each group by its clipped gradient: norm 1e-3 per group.
        steps = {"critic": [], "actor": []}
        for (name, _), p, b in zip(loss.named_parameters(), params(), before):
            steps["critic" if name.startswith("value") else "actor"].append(
                p.detach() - b
            )
        for group, deltas in steps.items():
            norm = torch.linalg.vector_norm(torch.cat([d.flatten() for d in deltas]))
            assert math.isclose(float(norm), 1e-3, rel_tol=1e-4), group
        assert "td_error" in batch.keys()


def test_config_builds_the_old_policys_own_rate(tmp_path):
    """``trainer.target_net_updater`` as a VLearnTargetUpdate partial (preset=fast's rate)."""
    from torchrl_vlearn.objectives import VLearnTargetUpdate

    cfg = _compose(
        tmp_path,
        "trainer.target_net_updater={_target_:torchrl_vlearn.objectives."
        "VLearnTargetUpdate,_partial_:true,tau_pi:0.05}",
    )
    trainer = hydra.utils.instantiate(cfg.trainer)
    try:
        updater = trainer.target_net_updater
        assert isinstance(updater, VLearnTargetUpdate)
        assert (updater.tau, updater.tau_pi) == (5e-3, 0.05)
        assert updater.loss is trainer.loss_module
    finally:
        trainer.shutdown()
